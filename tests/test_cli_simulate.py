"""``jaxsusp simulate`` per docs/cli.md: JSON keys, plots, and exit status 2 on bad input."""

import json
import subprocess
import sys

import pytest

from jaxsusp.metrics import METRIC_NAMES


def run(*args):
    return subprocess.run([sys.executable, "-m", "jaxsusp.cli", *args], capture_output=True, text=True, timeout=300)


def test_simulate_json_has_the_spec_metrics(tmp_path):
    png = tmp_path / "h.png"
    r = run("simulate", "--controller", "fuzzy", "--gains", "paper24", "--duration", "1", "--json", "--plot", str(png), "--set", "ms=300")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in METRIC_NAMES + ("valid",):
        assert key in out
    assert out["valid"] and 0.1 < out["rms_accel"] < 3
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    "args",
    [
        ["--controller", "lqr"],
        ["--gains", "missing.json"],
        ["--set", "ms=-5"],
        ["--set", "mass=300"],
        ["--set", "ms"],
        ["--set", "ms=inf"],
        ["--duration", "0"],
        ["--road", "iso-Z"],
        ["--frobnicate"],
    ],
)
def test_bad_input_exits_2_with_one_line(args):
    r = run("simulate", *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in r.stderr
    assert r.stdout == ""


def test_malformed_gains_file_exits_2(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text('{"K1": [1, 2], "K2": [3]}')
    r = run("simulate", "--gains", str(f))
    assert r.returncode == 2 and "K1" in r.stderr
