"""Fan-out of independent tasks (LMI solves) over a process pool or a dask cluster.

One code path serves both: a :class:`concurrent.futures.Executor` — a local
:class:`~concurrent.futures.ProcessPoolExecutor` (``kind="local"``, the default) or the
executor of an existing dask.distributed cluster, ``Client(address).get_executor()``
(``kind="dask"``).  :meth:`SolvePool.map` keeps at most :attr:`SolvePool.capacity` tasks in
flight, so a task's time limit is counted from its submission ≈ its start.

Failures are the task's, never the run's.  A task that raises, exceeds ``time_limit`` [s] or
kills its worker comes back as a :class:`TaskFailure` in its own slot:

* local timeout: the pool's processes are terminated and the pool rebuilt; the other tasks
  then in flight are resubmitted;
* local crash (``BrokenProcessPool``): the tasks then in flight are suspects; each is re-run
  alone, so that a crash is charged to the task that causes it;
* dask: a timed-out future is cancelled (a running thread cannot be stopped: it keeps its
  worker slot until it returns); a task that kills workers ends as ``KilledWorker`` after the
  scheduler's ``allowed-failures`` retries.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Executor, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from jaxsusp.config import HOST_DEVICE_FLAG
from jaxsusp.errors import InputError

from .orphan_guard import GUARD_VARIABLE, die_with_parent

#: Default per-task time limit [s].
DEFAULT_TIME_LIMIT = 120.0
#: Time allowed for a worker to start and import its modules (warm-up task) [s].
WARMUP_LIMIT = 300.0
EXECUTORS = ("local", "dask")


@dataclass(frozen=True)
class TaskFailure:
    """A task that produced no result: ``kind`` is ``error``, ``timeout`` or ``crash``."""

    kind: str
    reason: str


#: Modules the forkserver imports once, so that forked workers start fast.  Only libraries
#: that do not start JAX's backend at import (jaxsusp does: its workers import it after the fork).
#: ``search.orphan_guard`` first: in the forkserver it asks the kernel to kill the server when
#: this process dies, so that a SIGKILLed run leaves no pool behind.
PRELOAD = ("search.orphan_guard", "numpy", "scipy.linalg", "cvxpy", "clarabel", "scs", "jax", "equinox")


def _forkserver():
    """The forkserver context: the server is a fresh interpreter that imports :data:`PRELOAD`
    (JAX's threads in this process are never forked), and a worker is a cheap fork of it."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def _init_worker(host_devices: int | None) -> None:
    """A local worker's start: tie it to this process (:func:`die_with_parent`) and, if
    ``host_devices`` is given, set its XLA host device count before its JAX backend starts
    (the forkserver imports JAX but starts no backend)."""
    die_with_parent()
    if host_devices:
        flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(HOST_DEVICE_FLAG + "=")]
        os.environ["XLA_FLAGS"] = " ".join(flags + [f"{HOST_DEVICE_FLAG}={int(host_devices)}"])
        os.environ["JAXSUSP_HOST_DEVICES"] = str(int(host_devices))


def _warm(module: str | None, call: tuple | None = None) -> int:
    """Warm-up task: import ``module`` in the worker, then run ``call`` = (fn, args) if given
    (its failure is ignored: it only prepares the worker); returns the worker's pid."""
    if module:
        __import__(module)
    if call is not None:
        try:
            call[0](*call[1])
        except Exception:  # noqa: BLE001 - the first real task would meet it and say so
            pass
    return os.getpid()


class SolvePool:
    """A pool of workers; use as a context manager.  See the module docstring.

    ``kind``: ``"local"`` or ``"dask"``; ``workers``: local process count (default: the CPU
    count); ``scheduler``: dask scheduler address (required for dask); ``time_limit``: per-task
    wall-clock limit [s]; ``warm_module``: module each worker imports before the first task;
    ``warm_call``: (fn, args), picklable, that each worker then runs (say, to load the programs
    its tasks will run); ``worker_devices``: XLA host devices in each local worker (None: as
    many as this process has).  Starting returns at once: the warm-up runs while the caller
    goes on, and :meth:`map` waits for it before its first task.
    """

    def __init__(self, kind: str = "local", workers: int | None = None, scheduler: str | None = None,
                 time_limit: float = DEFAULT_TIME_LIMIT, warm_module: str | None = None,
                 warm_call: tuple | None = None, worker_devices: int | None = None):
        if kind not in EXECUTORS:
            raise InputError(f"unknown executor {kind!r}: use local or dask")
        if kind == "dask" and not scheduler:
            raise InputError("--executor dask needs --scheduler ADDRESS (e.g. tcp://127.0.0.1:8786)")
        if workers is not None and int(workers) < 1:
            raise InputError(f"workers must be >= 1, got {workers}")
        if not (time_limit > 0):
            raise InputError(f"time limit must be > 0 s, got {time_limit}")
        self.kind, self.scheduler, self.time_limit = kind, scheduler, float(time_limit)
        self.workers = int(workers) if workers else len(os.sched_getaffinity(0))
        if worker_devices is not None and (isinstance(worker_devices, bool) or int(worker_devices) < 1):
            raise InputError(f"worker_devices must be >= 1, got {worker_devices}")
        self.warm_module, self.warm_call = warm_module, warm_call
        self.worker_devices = None if worker_devices is None else int(worker_devices)
        self._warming: list = []
        self._client = None
        self._executor: Executor | None = None
        self.capacity = self.workers

    # -- life cycle -------------------------------------------------------------------------
    def __enter__(self) -> "SolvePool":
        self._start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> None:
        if self.kind == "local":
            ctx = _forkserver()
            # The forkserver inherits this variable: search.orphan_guard, which it preloads,
            # then ties it to this process.  ensure_running() only launches the server; the
            # first worker's start waits for its preloads (in the warm-up's thread).
            os.environ[GUARD_VARIABLE] = "1"
            try:
                multiprocessing.forkserver.ensure_running()
            finally:
                os.environ.pop(GUARD_VARIABLE, None)
            self._executor = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                                 initargs=(self.worker_devices,))
        else:
            from distributed import Client

            try:
                self._client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as e:
                raise InputError(f"cannot reach dask scheduler {self.scheduler}: {e}") from None
            self._executor = self._client.get_executor(pure=False)
            self.capacity = max(1, sum(self._client.nthreads().values()))
        self._warmup()

    def _warmup(self) -> None:
        """Submit one warm-up task per worker from a thread, and return: starting a local
        worker waits for the forkserver's preloads (1.9 s measured), which this process can
        spend otherwise (the search loads its simulation programs meanwhile)."""
        box: dict = {}

        def submit():
            try:
                box["futures"] = [self._executor.submit(_warm, self.warm_module, self.warm_call)
                                  for _ in range(self.capacity)]
            except BaseException as e:  # noqa: BLE001 - raised by _await_warmup, in the caller
                box["error"] = e

        thread = threading.Thread(target=submit, name="SolvePool-warmup", daemon=True)
        thread.start()
        self._warming = [(thread, box)]

    def _await_warmup(self) -> None:
        """Wait for the warm-up (at most WARMUP_LIMIT); an import that failed raises."""
        warming, self._warming = self._warming, []
        for thread, box in warming:
            thread.join(WARMUP_LIMIT)
            if "error" in box:
                raise box["error"]
            done, _ = wait(box.get("futures", []), timeout=WARMUP_LIMIT)
            for f in done:
                f.result()

    def _kill_local(self) -> None:
        """Terminate the local pool's processes (a hung task cannot be cancelled otherwise)."""
        self._join_warmup()
        ex = self._executor
        procs = list(getattr(ex, "_processes", {}) .values()) if ex is not None else []
        for p in procs:
            if p.is_alive():
                p.terminate()
        if ex is not None:
            ex.shutdown(wait=True, cancel_futures=True)
        self._executor = None

    def _restart_local(self) -> None:
        self._kill_local()
        self._start()
        self._await_warmup()  # the resubmitted tasks' time limits count from their start

    def _join_warmup(self) -> None:
        """Let the warm-up's thread finish submitting (a shut-down pool refuses it)."""
        for thread, _ in self._warming:
            thread.join(WARMUP_LIMIT)
        self._warming = []

    def close(self) -> None:
        self._join_warmup()
        if self.kind == "local":
            if self._executor is not None:
                self._executor.shutdown(wait=True, cancel_futures=True)
                self._executor = None
        elif self._client is not None:
            self._client.close()
            self._client = None

    # -- work ----------------------------------------------------------------------------------
    def map(self, fn: Callable, items: Sequence[tuple], on_done: Callable[[int], None] | None = None) -> list:
        """``[fn(*item) or TaskFailure]`` for each item, in order.  ``fn`` must be picklable."""
        self._await_warmup()
        results: list[Any] = [None] * len(items)
        pending = list(range(len(items)))[::-1]  # stack: pop() takes the lowest index
        isolate: list[int] = []  # suspects of a crash, to be re-run alone
        inflight: dict = {}  # future -> (index, submitted at, alone)
        while pending or isolate or inflight:
            if isolate and not inflight:
                i = isolate.pop()
                inflight[self._executor.submit(fn, *items[i])] = (i, time.monotonic(), True)
            while pending and not isolate and len(inflight) < self.capacity:
                i = pending.pop()
                inflight[self._executor.submit(fn, *items[i])] = (i, time.monotonic(), False)
            done, _ = wait(list(inflight), timeout=0.05, return_when=FIRST_COMPLETED)
            broken = []
            for f in done:
                i, _, alone = inflight.pop(f)
                try:
                    results[i] = f.result()
                except BrokenProcessPool:
                    broken.append((i, alone))
                    continue
                except Exception as e:  # noqa: BLE001 - a task's failure is recorded, not raised
                    results[i] = _failure_of(e)
                if on_done:
                    on_done(i)
            if broken:
                self._on_crash(broken, inflight, isolate, results, on_done)
                continue
            now = time.monotonic()
            late = [f for f, (_, t0, _) in inflight.items() if now - t0 > self.time_limit]
            if late:
                self._on_timeout(late, inflight, pending, results, on_done)
        return results

    def _on_crash(self, broken, inflight, isolate, results, on_done) -> None:
        for f in list(inflight):  # every future of a broken pool fails: collect them
            i, _, alone = inflight.pop(f)
            broken.append((i, alone))
        for i, alone in broken:
            if alone:
                results[i] = TaskFailure("crash", "worker process died during the solve")
                if on_done:
                    on_done(i)
            else:
                isolate.append(i)
        isolate.sort(reverse=True)
        self._restart_local()

    def _on_timeout(self, late, inflight, pending, results, on_done) -> None:
        for f in late:
            i, _, _ = inflight.pop(f)
            f.cancel()
            results[i] = TaskFailure("timeout", f"solve exceeded the time limit of {self.time_limit:g} s")
            if on_done:
                on_done(i)
        if self.kind == "local":
            for f in list(inflight):  # innocent tasks of the pool being killed: run again
                i, _, _ = inflight.pop(f)
                pending.append(i)
            pending.sort(reverse=True)
            self._restart_local()


def _failure_of(e: BaseException) -> TaskFailure:
    name = type(e).__name__
    if name == "KilledWorker":
        return TaskFailure("crash", f"dask worker died during the solve ({e})")
    return TaskFailure("error", f"{name}: {e}".strip())
