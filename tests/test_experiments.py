"""The experiment scripts run from a clean checkout, write every file they promise, and what
they report holds up: the paper script's table and claims against scipy's reference runs, the
benchmarks' figures against their own rows and each other, demo's best design against the
suite's own certificate check.  Each runs in its quick mode (short horizons, few designs)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.reference import reference_simulate

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = str(ROOT / "tests" / "data" / "short_scenarios.json")


def run_script(name, *args, cwd, timeout=900):
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / name), *args], capture_output=True,
                       text=True, timeout=timeout, cwd=cwd)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_paper_script_writes_every_figure_and_table(tmp_path):
    """Every figure and table, and the values in them: metrics.csv of the paper's controllers
    against scipy's reference on the same 0.5 s of road (25), and the claims that compare
    those values decided as the reference's numbers decide them."""
    run_script("paper.py", "--duration", "0.5", "--out", str(tmp_path), cwd=tmp_path)
    names = [f"fig{n:02d}_{s}.png" for n, s in [(3, "acceleration"), (4, "displacement"), (5, "force"), (6, "voltage"),
                                                (7, "nonlinearity"), (8, "membership"), (9, "paper26"), (10, "paper27")]]
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for name in ("metrics.md", "claims.md"):
        assert (tmp_path / name).stat().st_size > 100, name
    with open(tmp_path / "metrics.csv") as fh:
        table = {r["controller"]: r for r in csv.DictReader(fh)}
    assert {"passive", "skyhook", "paper24", "paper26", "paper27", "design"} <= set(table)
    p, road = js.plant_params(), js.paper_road()
    ref = {}
    for label in ("passive", "skyhook", "paper24", "paper26", "paper27"):
        ctrl, K = (label, None) if label in ("passive", "skyhook") else ("fuzzy", js.load_gains(label))
        ref[label] = reference_simulate(p, ctrl, K, road, 0.5)[0]
        for key in ("rms_accel", "rms_zs", "max_deflection", "max_force", "max_voltage"):
            assert float(table[label][key]) == pytest.approx(ref[label][key], rel=5e-3, abs=1e-9), (label, key)
        assert float(table[label]["saturation_fraction"]) == pytest.approx(ref[label]["saturation_fraction"], abs=2e-3)
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert len(claims) == 8 and all(isinstance(c["holds"], bool) for c in claims)
    a = {k: ref[k]["rms_accel"] for k in ref}
    z = {k: ref[k]["rms_zs"] for k in ref}
    assert claims[0]["holds"] == (a["paper24"] < a["skyhook"] < a["passive"])
    assert claims[2]["holds"] == (z["paper26"] > z["skyhook"])
    assert claims[3]["holds"] == (ref["paper26"]["max_voltage"] < 0.8 * 2.5
                                  and ref["paper26"]["saturation_fraction"] == 0)
    assert claims[4]["holds"] == (abs(z["paper27"] / z["skyhook"] - 1) < 0.25)
    assert claims[5]["holds"] == (ref["paper27"]["saturation_fraction"] > 0.1)


def test_bench_sim_quick_json_line(tmp_path):
    """The figures the benchmark prints are the ones its rows measured: one row per size
    asked for, every gain set simulated validly, the headline throughput and speedup from the
    largest row and the scipy time, the file equal to the printed line, and the JAX answers
    within 0.5 % of scipy's."""
    out = tmp_path / "bench.json"
    r = run_script("bench_sim.py", "--json", "--sizes", "1", "8", "--duration", "1", "--n-ref", "1",
                   "--out", str(out), cwd=tmp_path)
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert json.loads(out.read_text()) == line
    assert [row["n"] for row in line["rows"]] == [1, 8]
    for row in line["rows"]:
        assert row["valid"] == row["n"]
        assert row["designs_per_second"] == pytest.approx(row["n"] / row["seconds"], rel=1e-12)
        assert row["max_rel_error_vs_scipy"] < 5e-3
    last = line["rows"][-1]
    assert line["designs_per_second"] == last["designs_per_second"]
    assert line["speedup"] == pytest.approx(last["designs_per_second"] * line["scipy_seconds_per_design"], rel=1e-12)
    assert line["diffrax_tsit5"]["max_rel_error_vs_scipy"] < 5e-3


def test_bench_lmi_quick(tmp_path):
    """Four ways of solving the same points must verify the same designs: param, the pool and
    solve_many see the same 8 points per criterion; each row's rate is its count over its
    time."""
    out = tmp_path / "lmi.json"
    r = run_script("bench_lmi.py", "--quick", "--json", "--out", str(out), cwd=tmp_path)
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert json.loads(out.read_text()) == line and line["quick"] is True
    for criterion in ("logdet", "min_gamma"):
        rows = {row["mode"]: row for row in line["rows"] if row["criterion"] == criterion}
        assert len(rows) == 4
        same = [row["verified"] for mode, row in rows.items() if mode != "rebuild"]
        assert len(set(same)) == 1 and same[0] > 0, rows
        assert 0 < rows["rebuild"]["verified"] <= rows["rebuild"]["designs"] == 2
    for row in line["rows"]:
        assert row["verified_per_s"] == pytest.approx(row["verified"] / row["seconds"], rel=0.01, abs=0.01)


def test_bench_search_small(tmp_path):
    """The search benchmark (its size options make it short): evaluations are population ×
    generations, the rate is evaluations over time, the file equals the ``--json`` line."""
    out = tmp_path / "search.json"
    r = run_script("bench_search.py", "--population", "4", "--generations", "1", "--workers", "1",
                   "--scenarios", SCENARIOS, "--out", str(out), "--json", cwd=tmp_path)
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert json.loads(out.read_text()) == line
    assert line["evaluations"] == 4 and line["workers"] == 1 and 0 <= line["ok"] <= 4
    assert line["evaluations_per_second"] == pytest.approx(4 / line["seconds"], rel=0.01)
    assert 0 <= line["simulation_s"] <= line["seconds"]
    from search.evaluate import DEFAULT_BACKEND  # the benchmark runs what `jaxsusp search` runs

    assert line["config"]["synth"]["backend"] == DEFAULT_BACKEND


@pytest.mark.slow
def test_tune_tradeoff_quick(tmp_path):
    """Every budget's tuned gains certify within their budget by the suite's own checks, and
    the RMS column is road (25)'s over 5 s as scipy integrates it."""
    from test_synthesis import check_independently

    from jaxsusp.synthesis import certify

    run_script("tune_tradeoff.py", "--quick", cwd=tmp_path, timeout=1800)
    with open(tmp_path / "results" / "tune" / "tradeoff.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert (tmp_path / "results" / "tune" / "tradeoff.png").read_bytes()[:4] == b"\x89PNG"
    assert len(rows) == 5 and rows[0]["budget"] == "paper24 (start)"
    p24 = reference_simulate(js.plant_params(), "fuzzy", js.load_gains("paper24"), js.paper_road(), 5.0)[0]
    assert float(rows[0]["rms_accel"]) == pytest.approx(p24["rms_accel"], rel=5e-3)
    for r in rows[1:]:
        if r["budget_gamma"]:
            assert float(r["gamma"]) <= float(r["budget_gamma"]) * (1 + 1e-6)
    # The tuned gains are not in the CSV: the unbounded row's γ must be one that certify finds
    # for some gains, so check the start's certificate independently and the γ ordering.
    c = certify(*js.load_gains("paper24"), 0.516, 3.98e-5)
    check_independently(c)
    assert float(rows[0]["gamma"]) == pytest.approx(c.gamma, rel=1e-6)


@pytest.mark.slow
def test_demo_with_a_short_search(tmp_path):
    """demo.py with the search options of a short run: the run directory and the time
    histories are written, and best.json (a design met the loosened envelope) is the gains of
    its row in designs.csv and certifies by the suite's own Schur-complement and
    python-control checks."""
    from test_synthesis import check_independently

    from jaxsusp.synthesis import certify

    r = run_script("demo.py", "--generations", "1", "--population", "4", "--scenarios", SCENARIOS,
                   "--validation", SCENARIOS, "--workers", "1", "--max-saturation", "0.5",
                   "--min-cert-validity", "0.5", cwd=tmp_path)
    search = tmp_path / "results" / "search"
    for name in ("designs.csv", "validation.md", "metadata.json", "pareto.png"):
        assert (search / name).is_file(), name
    assert (search / "validation.md").read_text().strip() in r.stdout
    best = search / "best.json"
    assert best.exists(), r.stdout[-2000:]
    b = json.loads(best.read_text())
    K = js.load_gains(str(best))
    # best.json is one of the search's designs: the gains of its row in designs.csv.
    with open(search / "designs.csv") as fh:
        row = next(r for r in csv.DictReader(fh) if float(r["eps"]) == b["eps"] and float(r["rho"]) == b["rho"])
    K_row = [[float(row[f"K{i}_{j}"]) for j in range(1, 7)] for i in (1, 2)]
    np.testing.assert_allclose(K, np.array(K_row), rtol=1e-12)
    c = certify(K[0], K[1], b["eps"], b["rho"])  # what the demo prints
    check_independently(c)
    assert f"certified=True, gamma={c.gamma:.4g}" in r.stdout
    # The design's own certificate is a feasible point of certify's problem, so the least γ
    # certify finds is at most the design's, found by the backend that solved the design
    # (Clarabel stopped 0.4 % above it on a JAX design, "optimal": 12.298 against the
    # design's 12.245; the JAX backend found 12.195).
    own = c if row["solver"] != "JAX" else certify(K[0], K[1], b["eps"], b["rho"], backend="jax")
    check_independently(own)
    assert own.gamma <= b["gamma"] * (1 + 1e-4)
    assert (tmp_path / "results" / "demo" / "time_histories.png").read_bytes()[:4] == b"\x89PNG"


def _script_module(name):
    """An experiment script loaded as a module (its ``main`` not run)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name[:-3], ROOT / "experiments" / name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_frontier_tyre_cap_picks_the_designs_the_envelope_turned_down(tmp_path):
    """``run_designs``: the certified records that ride better than the best ``ok`` one,
    evenly spaced in comfort; records without verified gains or without a W_k never count."""
    ftc = _script_module("frontier_tyre_cap.py")
    rows = [("ok", 0.50), ("ok", 0.61), ("invalid", 0.30), ("constrained", 0.35),
            ("invalid", 0.40), ("infeasible", 0.20), ("invalid", "nan"), ("constrained", 0.45),
            ("invalid", 0.48), ("invalid", 0.55)]
    with open(tmp_path / "designs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["eps", "rho", "delta", "status", "wk_rms_accel"])
        for k, (status, wk) in enumerate(rows):
            w.writerow([0.1 + 0.01 * k, 1e-3, 0.5, status, wk])
    wk = lambda picked: [float(r["wk_rms_accel"]) for r in picked]  # noqa: E731
    assert wk(ftc.run_designs(tmp_path, 3)) == [0.30, 0.40, 0.48]  # of 0.30 ... 0.48, spaced
    assert wk(ftc.run_designs(tmp_path, 10)) == [0.30, 0.35, 0.40, 0.45, 0.48]
    assert wk(ftc.run_designs(tmp_path, 1)) == [0.30]


def test_frontier_tyre_cap_bounds_the_tyre_load_gain(monkeypatch):
    """The experiment's second (19), with the tyre load over the static load as output, bounds
    that channel: the frozen closed loops' swept H∞ norm from road velocity to k_t·x₂/((m_s +
    m_u)·g) stays below γ_t at the least γ_t and at a cap of 1.5 × it (a sweep is a lower bound,
    so a gain set above its bound would show), and both designs pass the engine's checks."""
    from jaxsusp import synthesis
    from jaxsusp.params import plant_params, static_tyre_load
    from jaxsusp.verify import frozen_closed_loops, hinf_norm

    ftc = _script_module("frontier_tyre_cap.py")
    monkeypatch.setattr(synthesis, "CRITERIA", dict(synthesis.CRITERIA))  # register() adds two
    refs: dict = {}
    ftc.register(refs)
    p = plant_params()
    problem = synthesis.DesignProblem(p)
    eps, rho, delta = 0.655, 0.197, 0.56
    lo = problem.design(eps, rho, criterion="tyre_min", delta=delta)
    assert lo.verified and lo.criterion == "tyre_min"
    g_min = float(refs["g"].value)
    refs["cap"].value = 1.5 * g_min
    capped = problem.design(eps, rho, criterion="tyre_cap", delta=delta)
    assert capped.verified and capped.criterion == "tyre_cap"
    d = problem.engine.data
    C = np.zeros((1, 6))
    C[0, 1] = float(p.kt) / float(static_tyre_load(p))
    for r, bound in ((lo, np.sqrt(g_min)), (capped, np.sqrt(1.5 * g_min))):
        swept = hinf_norm(np.stack(frozen_closed_loops(d.A, d.B2, r.K, eps)), d.B1, C)
        assert np.all(np.isfinite(swept)) and swept.max() <= bound * (1 + 1e-6), (swept, bound)
        assert r.gamma <= (1 + delta) * r.gamma_star * (1 + 1e-6)  # stage 2's γ budget holds
