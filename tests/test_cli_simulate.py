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
    documented = ["controller", "label", "road", "road_spec", "duration", *METRIC_NAMES, "valid", "flags",
                  "reason", "plot"]  # docs/cli.md, in order
    assert list(out) == documented
    assert out["controller"] == "fuzzy" and out["label"] == "paper24" and out["road"] == "paper"
    assert out["duration"] == 1.0 and out["flags"] == 0 and out["reason"] == "" and out["plot"] == str(png)
    assert out["valid"] and 0.1 < out["rms_accel"] < 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_set_takes_effect_against_the_scipy_reference():
    """--set ms=400 --set cs=1500: the CLI's passive metrics equal scipy's reference run on a
    plant with those values, and differ from the default plant's by far more than the
    tolerance."""
    import jaxsusp as js
    from jaxsusp.reference import reference_simulate

    r = run("simulate", "--controller", "passive", "--duration", "1", "--json", "--set", "ms=400", "--set", "cs=1500")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    road = js.paper_road()
    ref, _ = reference_simulate(js.plant_params(ms=400, cs=1500), "passive", None, road, 1.0)
    default, _ = reference_simulate(js.plant_params(), "passive", None, road, 1.0)
    for key in ("rms_accel", "rms_zs", "max_deflection", "rms_tyre_load"):
        assert out[key] == pytest.approx(ref[key], rel=5e-3), key
    for key in ("rms_accel", "rms_zs", "max_deflection"):  # the tyre load moves by only 2 %
        assert abs(default[key] / ref[key] - 1) > 0.03, key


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
