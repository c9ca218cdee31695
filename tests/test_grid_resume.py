"""jaxsusp grid: a data checkpoint after each chunk; --resume continues to the same cells."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCEN = str(Path(__file__).parent / "data" / "short_scenarios.json")
ARGS = ["--n-eps", "2", "--n-rho", "2", "--scenarios", SCEN, "--workers", "1", "--json"]


def grid(*args):
    p = subprocess.run([sys.executable, "-m", "jaxsusp.cli", "grid", *args], capture_output=True, text=True,
                       timeout=900)
    return p


def cells(d: Path):
    state = json.loads((d / "grid_checkpoint.json").read_text())
    return [{k: r[k] for k in ("eps", "rho", "status", "gamma", "wk_rms_accel", "K")} for r in state["records"]]


@pytest.mark.slow
def test_resume_after_a_partial_checkpoint_gives_the_uninterrupted_cells(tmp_path):
    full = tmp_path / "full"
    p = grid(*ARGS, "--out", str(full))
    assert p.returncode == 0, p.stderr[-1500:]
    want = cells(full)
    assert len(want) == 4 and json.loads(p.stdout)["cells"] == 4
    # A run killed after its first chunk leaves a checkpoint with the first cells only.
    part = tmp_path / "part"
    part.mkdir()
    state = json.loads((full / "grid_checkpoint.json").read_text())
    state["records"] = state["records"][:2]
    (part / "grid_checkpoint.json").write_text(json.dumps(state))
    p = grid("--resume", str(part), "--json")
    assert p.returncode == 0, p.stderr[-1500:]
    assert cells(part) == want
    assert json.loads(p.stdout)["cells"] == 4 and (part / "grid.nc").is_file()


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


@pytest.mark.slow
def test_grid_killed_after_a_checkpoint_resumes_to_the_uninterrupted_cells(tmp_path):
    """A real SIGKILL of the grid process once its checkpoint holds some cells, not all."""
    import signal
    import time

    full = tmp_path / "full"
    assert grid(*ARGS, "--out", str(full)).returncode == 0
    want = cells(full)
    d = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsusp.cli", "grid", *ARGS, "--chunk", "1", "--out", str(d)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ck, t_end = d / "grid_checkpoint.json", time.monotonic() + 600
    while not (ck.exists() and 1 <= len(json.loads(ck.read_text())["records"]) < 4):
        assert proc.poll() is None and time.monotonic() < t_end, "the grid ended before a partial checkpoint"
        time.sleep(0.01)
    kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.kill()
    proc.wait()
    for pid in kids:  # its solver pool would outlive it
        try:
            os_kill = __import__("os").kill
            os_kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert 1 <= len(cells(d)) < 4
    p = grid("--resume", str(d), "--chunk", "3", "--json")
    assert p.returncode == 0, p.stderr[-1500:]
    assert cells(d) == want
