"""A SIGKILLed run leaves no pool behind: its forkserver, workers and resource tracker follow it.

Without the guard (search.orphan_guard) they were measured alive 15 minutes after the kill
(about 470 MB); here they must be gone within 10 s.  Linux only (prctl).
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCEN = str(Path(__file__).parent / "data" / "short_scenarios.json")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(c) for c in out]


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        kids = _children(todo.pop())
        found += kids
        todo += kids
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")
def test_sigkilled_search_takes_its_pool_with_it(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsusp.cli", "search", "--generations", "50", "--population", "4",
                             "--scenarios", SCEN, "--validation", "none", "--workers", "2", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + 300
    while not ((out / "checkpoint.json").exists() and len(_descendants(proc.pid)) >= 3):
        assert proc.poll() is None and time.monotonic() < t_end, "the search ended before its pool was seen"
        time.sleep(0.1)
    pool = _descendants(proc.pid)  # forkserver, its two workers, the resource tracker
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    t_end = time.monotonic() + 10
    while any(os.path.exists(f"/proc/{p}") and not _zombie(p) for p in pool) and time.monotonic() < t_end:
        time.sleep(0.1)
    alive = [p for p in pool if os.path.exists(f"/proc/{p}") and not _zombie(p)]
    for p in alive:  # do not leave them to the next test
        os.kill(p, signal.SIGKILL)
    assert not alive, f"{len(alive)} of {len(pool)} pool processes outlived the killed run"


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return False
