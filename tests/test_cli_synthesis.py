"""``jaxsusp design`` and ``jaxsusp certify``: JSON keys, exit codes, one-line errors."""

import json
import subprocess
import sys

import pytest

from jaxsusp.cli import main


#: The keys docs/cli.md promises for design --json (and, for certify, its own list).
DESIGN_KEYS = {"eps", "rho", "status", "feasible", "gamma", "gamma_star", "K1", "K2", "verified",
               "criterion", "delta", "solver", "solver_status", "solve_time", "reason", "mu", "margins",
               "ellipsoid_in_region", "guaranteed_road_energy", "ellipsoid_q55", "ellipsoid_in_ts_region"}
MARGIN_KEYS = {"ok", "margin19", "margin23", "margin_q", "max_real_eig", "hinf", "gamma", "reason",
               "ellipsoid_q55"}
CERTIFY_KEYS = {"certified", "gamma", "gains", "eps", "rho", "status", "solver", "solver_status",
                "solve_time", "reason", "margins", "guaranteed_road_energy", "ellipsoid_q55",
                "ellipsoid_in_ts_region"}


def run_json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, json.loads(out.out), out.err


def test_design_json_keys_and_gains_file(capsys, tmp_path):
    rc, d, _ = run_json(capsys, ["design", "--eps", "0.516", "--rho", "3.98e-5", "--json"])
    assert rc == 0
    assert DESIGN_KEYS <= set(d), DESIGN_KEYS - set(d)
    assert MARGIN_KEYS <= set(d["margins"]), MARGIN_KEYS - set(d["margins"])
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
    assert CERTIFY_KEYS <= set(c), CERTIFY_KEYS - set(c)
    assert c["gains"] == "paper24" and c["eps"] == 0.516 and c["rho"] == 3.98e-5
    assert c["guaranteed_road_energy"] == pytest.approx(3.98e-5 / c["gamma"] ** 2, rel=1e-12)
    assert c["ellipsoid_in_ts_region"] is True and 0 < c["ellipsoid_q55"] <= 800.0**2


def test_the_jax_backend_certifies_paper24_at_clarabels_gamma(capsys):
    """certify --backend jax: the batched barrier method's answer, verified independently,
    against the cvxpy/Clarabel one of the same problem (stage 1 is bounded: they must agree)."""
    argv = ["certify", "--gains", "paper24", "--eps", "0.516", "--rho", "3.98e-5", "--json"]
    rc, ref, _ = run_json(capsys, argv)
    rc_jax, c, _ = run_json(capsys, [*argv, "--backend", "jax"])
    assert rc == rc_jax == 0 and c["certified"] is True and c["margins"]["ok"] is True
    assert c["solver"] == "JAX" and ref["solver"] != "JAX"
    assert c["gamma"] == pytest.approx(ref["gamma"], rel=1e-3)


def test_design_ellipsoid_in_region_flag(capsys):
    """At (0.1, 1e-5) the default design's ellipsoid reaches |F_a| ≈ 1.28 kN; with the flag it
    stays inside the ±800 N region, and the design still verifies."""
    argv = ["design", "--eps", "0.1", "--rho", "1e-5", "--json"]
    rc, free, _ = run_json(capsys, argv)
    assert rc == 0 and free["verified"] and free["ellipsoid_in_ts_region"] is False
    rc, inside, _ = run_json(capsys, argv + ["--ellipsoid-in-region"])
    assert rc == 0 and inside["verified"] and inside["ellipsoid_in_region"] is True
    assert inside["ellipsoid_in_ts_region"] is True and inside["ellipsoid_q55"] <= 800.0**2


def test_certify_text_output(capsys, tmp_path):
    """The text verdict carries a γ that python-control confirms as a bound on paper24's vertex
    loops (and within 5 % of their largest H∞ norm, 11.58 against γ ≈ 11.90 when measured, so
    it is paper24's γ, not any large number), and the road-energy bound ρ/γ²; gains that make a vertex loop unstable
    print certified=False."""
    import re

    import control
    import numpy as np

    from jaxsusp.controllers import load_gains
    from jaxsusp.synthesis import plant_data

    assert main(["certify", "--gains", "paper24", "--eps", "0.516", "--rho", "3.98e-5"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"certified=True, gamma = ([0-9.]+), road energy <= ([0-9.e+-]+) m\^2/s", out)
    assert m, out
    gamma, energy = float(m.group(1)), float(m.group(2))
    D, K = plant_data(), load_gains("paper24")
    w = np.logspace(-3, 5, 40000)
    hinf = max(np.abs(control.ss(A + k * D.B2 @ K[i : i + 1], D.B1, D.C, 0)(1j * w)).max()
               for i, A in enumerate(D.A) for k in (0.516, 1.0))
    assert hinf <= gamma * (1 + 1e-5) and gamma < 1.05 * hinf
    assert energy == pytest.approx(3.98e-5 / gamma**2, rel=2e-3)
    bad = K.copy()
    bad[:, 5] *= -1
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"K1": bad[0].tolist(), "K2": bad[1].tolist()}))
    assert main(["certify", "--gains", str(f), "--eps", "0.516", "--rho", "3.98e-5"]) == 0
    assert "certified=False" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [
    ["design", "--eps", "1.5", "--rho", "1e-5"],
    ["design", "--eps", "0", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "-1"],
    ["design", "--eps", "nan", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "inf"],
    ["design", "--eps", "abc", "--rho", "1e-5"],
    ["design", "--eps", "0.5", "--rho", "1e-5", "--delta", "-0.1"],
    ["design", "--eps", "0.5"],
    ["design", "--eps", "0.5", "--rho", "1e-5", "--backend", "julia"],
    ["design", "--eps", "0.5", "--rho", "1e-5", "--backend", "jax", "--solver", "clarabel"],
    ["certify", "--gains", "paper24", "--eps", "0.5", "--rho", "1e-5", "--backend", "jax", "--solver", "scs"],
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
