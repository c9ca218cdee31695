"""``jaxsusp design`` and ``jaxsusp certify``: JSON keys, exit codes, one-line errors."""

import json
import subprocess
import sys

import pytest

from jaxsusp.cli import main


def run_json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, json.loads(out.out), out.err


def test_design_json_keys_and_gains_file(capsys, tmp_path):
    rc, d, _ = run_json(capsys, ["design", "--eps", "0.516", "--rho", "3.98e-5", "--json"])
    assert rc == 0
    assert {"eps", "rho", "status", "feasible", "gamma", "K1", "K2", "verified"} <= set(d)
    assert d["feasible"] and d["verified"] and len(d["K1"]) == len(d["K2"]) == 6
    assert d["status"] == "verified" and d["ellipsoid_in_region"] is False
    assert d["guaranteed_road_energy"] == pytest.approx(d["rho"] / d["gamma"] ** 2, rel=1e-12)
    assert d["ellipsoid_in_ts_region"] == (d["ellipsoid_q55"] <= 800.0**2)
    assert d["gamma"] <= (1 + d["delta"]) * d["gamma_star"] * (1 + 1e-6)
    # What design prints is a gains file that certify accepts, and it certifies.
    f = tmp_path / "design.json"
    f.write_text(json.dumps(d))
    rc, c, _ = run_json(capsys, ["certify", "--gains", str(f), "--eps", "0.516",
                                 "--rho", "3.98e-5", "--json"])
    assert rc == 0 and c["certified"] and c["gamma"] <= d["gamma"] * (1 + 1e-4)


def test_design_infeasible_is_a_result(capsys):
    rc, d, _ = run_json(capsys, ["design", "--eps", "0.5", "--rho", "1e8", "--json"])
    assert rc == 0 and d["feasible"] is False and d["verified"] is False
    assert d["K1"] is None and d["reason"]


def test_certify_paper24(capsys):
    rc, c, _ = run_json(capsys, ["certify", "--gains", "paper24", "--eps", "0.516",
                                 "--rho", "3.98e-5", "--json"])
    assert rc == 0 and c["certified"] is True and 11.6 < c["gamma"] < 12.2
    assert c["guaranteed_road_energy"] == pytest.approx(3.98e-5 / c["gamma"] ** 2, rel=1e-12)
    assert c["ellipsoid_in_ts_region"] is True and 0 < c["ellipsoid_q55"] <= 800.0**2


def test_design_ellipsoid_in_region_flag(capsys):
    """At (0.1, 1e-5) the default design's ellipsoid reaches |F_a| ≈ 1.28 kN; with the flag it
    stays inside the ±800 N region, and the design still verifies."""
    argv = ["design", "--eps", "0.1", "--rho", "1e-5", "--json"]
    rc, free, _ = run_json(capsys, argv)
    assert rc == 0 and free["verified"] and free["ellipsoid_in_ts_region"] is False
    rc, inside, _ = run_json(capsys, argv + ["--ellipsoid-in-region"])
    assert rc == 0 and inside["verified"] and inside["ellipsoid_in_region"] is True
    assert inside["ellipsoid_in_ts_region"] is True and inside["ellipsoid_q55"] <= 800.0**2


def test_certify_text_output(capsys):
    assert main(["certify", "--gains", "paper24", "--eps", "0.516", "--rho", "3.98e-5"]) == 0
    assert "certified=True" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [
    ["design", "--eps", "1.5", "--rho", "1e-5"],
    ["design", "--eps", "0", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "-1"],
    ["design", "--eps", "nan", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "inf"],
    ["design", "--eps", "abc", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "1e-5", "--delta", "-0.1"],
    ["design", "--eps", "0.5"],
    ["certify", "--gains", "paper99", "--eps", "0.5", "--rho", "1e-5"],
    ["certify", "--gains", "paper24", "--eps", "0.5", "--rho", "0"],
])
def test_bad_input_exit_2_one_line(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxsusp: error:")


def test_console_script_exit_2_no_traceback():
    p = subprocess.run([sys.executable, "-m", "jaxsusp.cli", "certify", "--gains", "paper24",
                        "--eps", "1", "--rho", "1"], capture_output=True, text=True)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1
