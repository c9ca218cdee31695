"""jaxsusp grid: a data checkpoint after each chunk; --resume continues to the same cells,
after a real SIGKILL or from a checkpoint cut short by hand."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCEN = str(Path(__file__).parent / "data" / "short_scenarios.json")
ARGS = ["--n-eps", "1", "--n-rho", "3", "--scenarios", SCEN, "--workers", "1", "--json"]


def grid(*args):
    return subprocess.run([sys.executable, "-m", "jaxsusp.cli", "grid", *args], capture_output=True, text=True,
                          timeout=900)


def cells(d: Path):
    state = json.loads((d / "grid_checkpoint.json").read_text())
    return [{k: r[k] for k in ("eps", "rho", "status", "gamma", "wk_rms_accel", "K")} for r in state["records"]]


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    d = tmp_path_factory.mktemp("grid") / "full"
    p = grid(*ARGS, "--out", str(d))
    assert p.returncode == 0, p.stderr[-1500:]
    assert json.loads(p.stdout)["cells"] == 3
    return d, cells(d)


def test_resume_from_a_checkpoint_cut_short_gives_the_uninterrupted_cells(full, tmp_path):
    d, want = full
    part = tmp_path / "part"
    part.mkdir()
    state = json.loads((d / "grid_checkpoint.json").read_text())
    state["records"] = state["records"][:1]
    (part / "grid_checkpoint.json").write_text(json.dumps(state))
    p = grid("--resume", str(part), "--json")
    assert p.returncode == 0, p.stderr[-1500:]
    assert cells(part) == want
    assert json.loads(p.stdout)["cells"] == 3 and (part / "grid.nc").is_file()


@pytest.mark.slow
def test_grid_killed_after_a_checkpoint_resumes_to_the_uninterrupted_cells(full, tmp_path):
    """A real SIGKILL of the grid process once its checkpoint holds some cells, not all."""
    _, want = full
    d = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsusp.cli", "grid", *ARGS, "--chunk", "1", "--out", str(d)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ck, t_end = d / "grid_checkpoint.json", time.monotonic() + 600
    while not (ck.exists() and 1 <= len(json.loads(ck.read_text())["records"]) < 3):
        assert proc.poll() is None and time.monotonic() < t_end, "the grid ended before a partial checkpoint"
        time.sleep(0.01)
    kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.kill()
    proc.wait()
    for pid in kids:  # its solver pool would outlive it
        try:
            os.kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert 1 <= len(cells(d)) < 3
    p = grid("--resume", str(d), "--chunk", "3", "--json")
    assert p.returncode == 0, p.stderr[-1500:]
    assert cells(d) == want


def test_grid_refuses_a_second_fresh_run_options_on_resume_and_a_bad_checkpoint(tmp_path):
    d = tmp_path / "g"
    d.mkdir()
    (d / "grid_checkpoint.json").write_text(json.dumps({"version": 1, "config": {}, "records": []}))
    p = grid(*ARGS, "--out", str(d))
    assert p.returncode == 2 and "already holds a grid" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = grid("--resume", str(d), "--n-eps", "3")
    assert p.returncode == 2 and "--n-eps" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = grid("--resume", str(d))
    assert p.returncode == 2 and "not this version's" in p.stderr
    (d / "grid_checkpoint.json").write_text('{"version": 7')
    before = (d / "grid_checkpoint.json").read_bytes()
    p = grid("--resume", str(d))
    assert p.returncode == 2 and "cannot be read" in p.stderr
    assert (d / "grid_checkpoint.json").read_bytes() == before
