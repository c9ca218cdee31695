"""The dask executor of the search's solve pool on a loopback LocalCluster: a task past its
time limit, a task that kills its worker, and a scheduler that cannot be reached.

The task functions are module level, so that dask's worker processes can unpickle them.  Each
failure must come back as a TaskFailure in its own slot while the healthy tasks around it
return their own values (computed here again, in this process, to compare).
"""

from __future__ import annotations

import os
import socket
import time

import pytest

from search.executors import SolvePool, TaskFailure

distributed = pytest.importorskip("distributed")


def square(x):
    return x * x


def hang_or_square(x):
    """x < 0 sleeps far past any time limit of these tests; otherwise x²."""
    if x < 0:
        time.sleep(60)
    return x * x


def die_or_square(x):
    """x < 0 kills the worker process (as a segfaulting solver would); otherwise x²."""
    if x < 0:
        os._exit(3)
    return x * x


def raise_or_square(x):
    if x < 0:
        raise ValueError("fake solver bug")
    return x * x


@pytest.fixture(scope="module")
def cluster():
    import dask

    # No retries of a task that kills its worker: KilledWorker on the first death (the
    # default 3 retries only multiply the worker restarts, ~5 s each on this machine).
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=None, host="127.0.0.1") as c:
            yield c


def test_dask_timeout_is_the_tasks_own(cluster):
    """A task past the time limit is a ``timeout`` in its slot, and map returns without
    waiting for it (it sleeps 60 s); the healthy tasks give x²."""
    items = [(3,), (-1,), (4,), (5,)]
    with SolvePool("dask", scheduler=cluster.scheduler_address, time_limit=3) as pool:
        assert pool.capacity == 2
        t0 = time.monotonic()
        res = pool.map(hang_or_square, items)
        elapsed = time.monotonic() - t0
    assert isinstance(res[1], TaskFailure) and res[1].kind == "timeout"
    assert "time limit of 3 s" in res[1].reason
    assert [res[i] for i in (0, 2, 3)] == [square(x) for x in (3, 4, 5)]
    assert elapsed < 45  # not the hung task's 60 s


def test_dask_killed_worker_is_a_crash_in_its_row(cluster):
    """A task that kills its worker ends as ``crash`` (KilledWorker), the others give x²,
    and a task raising is an ``error`` with its message."""
    with SolvePool("dask", scheduler=cluster.scheduler_address, time_limit=60) as pool:
        res = pool.map(die_or_square, [(2,), (-1,), (6,)])
        err = pool.map(raise_or_square, [(-1,), (7,)])
    assert isinstance(res[1], TaskFailure) and res[1].kind == "crash"
    assert "dask worker died" in res[1].reason
    assert [res[0], res[2]] == [square(2), square(6)]
    assert isinstance(err[0], TaskFailure) and err[0].kind == "error" and "fake solver bug" in err[0].reason
    assert err[1] == square(7)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_one_line_exit_2(capsys, tmp_path):
    """No scheduler listens on the port: the CLI says so in one line and exits 2 (the API
    raises InputError), and writes no run directory."""
    from jaxsusp.cli import main

    addr = f"tcp://127.0.0.1:{_free_port()}"
    scenarios = os.path.join(os.path.dirname(__file__), "data", "short_scenarios.json")
    out = tmp_path / "run"
    rc = main(["search", "--executor", "dask", "--scheduler", addr, "--generations", "1",
               "--population", "4", "--scenarios", scenarios, "--validation", "none", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "cannot reach dask scheduler" in err and addr in err
    assert "Traceback" not in err
    assert not (out / "checkpoint.json").exists()
