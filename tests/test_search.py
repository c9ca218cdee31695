"""The batch design search: GA reproducibility, resume, ranking of failures, executors.

The search machinery is tested with fake synthesis functions (module level, so that worker
processes can unpickle them) on a 0.5 s horizon; the real LMI synthesis has its own tests.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from jaxsusp.controllers import load_gains
from jaxsusp.errors import InputError
from search.evaluate import SimSetup, evaluate_points
from search.executors import SolvePool
from search.ga import SearchConfig, pareto_set, run_search

K24 = load_gains("paper24")
SETUP = SimSetup(duration=0.5)


def _ok(eps, rho, scale):
    return {"feasible": True, "verified": True, "gamma": 11.6 + eps, "K": K24 * scale, "reason": "",
            "status": "optimal"}


def fake_synth(eps, rho, **options):
    """Infeasible for ρ_p > 1; otherwise paper24 scaled (one substep group, cheap to compile)."""
    if rho > 1.0:
        return {"feasible": False, "verified": False, "gamma": math.nan, "K": None,
                "reason": "fake: LMIs infeasible for rho > 1", "status": "infeasible"}
    return _ok(eps, rho, 0.8 + 0.4 * eps + 0.002 * (math.log10(rho) + 8))


def nasty_synth(eps, rho, **options):
    """ε < 0.2 kills the worker, 0.2 ≤ ε < 0.3 hangs, 0.3 ≤ ε < 0.4 raises, 0.9 < ε unstable."""
    if eps < 0.2:
        os._exit(3)
    if eps < 0.3:
        time.sleep(600)
    if eps < 0.4:
        raise RuntimeError("fake solver bug")
    if eps > 0.9:
        return _ok(eps, rho, -1.0)  # positive feedback: the simulation must flag this row
    return _ok(eps, rho, 0.8 + 0.4 * eps)


def _key(records):
    return [(r["gen"], r["index"], r["eps"], r["rho"], r["status"], r["rank"],
             None if math.isnan(r["rms_accel"]) else round(r["rms_accel"], 12)) for r in records]


@pytest.fixture(scope="module")
def pool():
    with SolvePool("local", workers=2, time_limit=60) as p:
        yield p


CFG = dict(generations=3, population=6, duration=0.5, seed=7)


@pytest.fixture(scope="module")
def uninterrupted(pool, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return run_search(SearchConfig(**CFG), out, pool=pool, synth=fake_synth), out


def test_same_seed_same_result(pool, uninterrupted):
    again = run_search(SearchConfig(**CFG), None, pool=pool, synth=fake_synth)
    assert _key(again.records) == _key(uninterrupted[0].records)
    other = run_search(SearchConfig(**{**CFG, "generations": 1, "seed": 8}), None, pool=pool, synth=fake_synth)
    assert [r["eps"] for r in other.records] != [r["eps"] for r in uninterrupted[0].records[:6]]


def test_resume_equals_uninterrupted(pool, uninterrupted, tmp_path):
    part = run_search(SearchConfig(**CFG), tmp_path, pool=pool, synth=fake_synth, stop_after=1)
    assert part.generations_done == 1
    resumed = run_search(SearchConfig(**CFG), tmp_path, pool=pool, synth=fake_synth, resume=True)
    full, full_dir = uninterrupted
    assert resumed.generations_done == 3
    assert _key(resumed.records) == _key(full.records)
    assert [(r["eps"], r["rho"]) for r in resumed.pareto] == [(r["eps"], r["rho"]) for r in full.pareto]
    assert (tmp_path / "designs.csv").read_text().count("\n") == len(full.records) + 1
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temporary left


def test_infeasible_ranked_last_with_reason(uninterrupted):
    recs = uninterrupted[0].records
    bad = [r for r in recs if r["status"] != "ok"]
    ok = [r for r in recs if r["status"] == "ok"]
    assert bad and ok, "the default log10 rho range must hold both regions"
    assert all(r["rho"] > 1 and r["status"] == "infeasible" and "rho > 1" in r["reason"] for r in bad)
    assert min(r["rank"] for r in bad) > max(r["rank"] for r in ok)
    best = uninterrupted[0].best
    assert best["status"] == "ok" and best["rank"] == 0
    assert best["rms_accel"] == min(r["rms_accel"] for r in ok)
    assert all(r["status"] == "ok" for r in pareto_set(recs))


def test_crash_hang_error_and_nan_stay_in_their_rows(pool):
    pts = np.array([[0.5, 1e-5], [0.1, 1e-5], [0.25, 1e-5], [0.35, 1e-5], [0.95, 1e-5], [0.7, 1e-5]])
    with SolvePool("local", workers=2, time_limit=3) as p:
        recs = evaluate_points(pts, p, SETUP, nasty_synth)
    status = [r["status"] for r in recs]
    assert status == ["ok", "crash", "timeout", "error", "invalid", "ok"]
    assert "died" in recs[1]["reason"] and "time limit" in recs[2]["reason"]
    assert "fake solver bug" in recs[3]["reason"] and "unstable" in recs[4]["reason"]
    assert math.isnan(recs[4]["rms_accel"])
    # the healthy rows equal their own simulation alone
    alone = evaluate_points(pts[[0, 5]], pool, SETUP, nasty_synth)
    assert [recs[0]["rms_accel"], recs[5]["rms_accel"]] == pytest.approx(
        [a["rms_accel"] for a in alone], rel=1e-12)


def test_dask_gives_the_local_ranking(uninterrupted):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with SolvePool("dask", scheduler=cluster.scheduler_address, time_limit=60) as p:
            assert p.capacity == 2
            res = run_search(SearchConfig(**CFG), None, pool=p, synth=fake_synth)
    assert _key(res.records) == _key(uninterrupted[0].records)


@pytest.mark.parametrize("kw, msg", [
    ({"population": 0}, "population must be a positive integer"),
    ({"eps_bounds": (0.0, 0.5)}, "eps range"),
    ({"eps_bounds": (0.2, 1.2)}, "eps range"),
    ({"roads": ("moon",)}, "unknown road"),
    ({"generations": -1}, "generations"),
])
def test_bad_config_is_input_error(kw, msg):
    with pytest.raises(InputError, match=msg):
        SearchConfig(**kw).validate()


def test_cli_input_errors(tmp_path, capsys):
    from jaxsusp.cli import main

    assert main(["search", "--resume", str(tmp_path)]) == 2
    assert "no checkpoint.pkl" in capsys.readouterr().err
    assert main(["search", "--population", "0"]) == 2
    assert main(["search", "--road", "moon"]) == 2
    assert main(["search", "--eps-range", "0.5", "1.5"]) == 2
    assert main(["grid", "--n-eps", "0"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 4


def test_limits_turn_designs_constrained():
    from search.evaluate import apply_limits

    recs = [{"status": "ok", "max_force": 900.0}, {"status": "ok", "max_force": 700.0},
            {"status": "infeasible", "max_force": math.nan}]
    apply_limits(recs, {"max_force": 800.0})
    assert [r["status"] for r in recs] == ["constrained", "ok", "infeasible"]
    assert "max_force 900 N > limit 800 N" in recs[0]["reason"]
    with pytest.raises(InputError, match="unknown limit"):
        SearchConfig(limits={"max_speed": 1.0}).validate()


def test_cli_search_end_to_end_with_the_real_synthesis(tmp_path, capsys):
    """The wiring: real LMI synthesis, files of the run directory, the JSON contract."""
    import json

    from jaxsusp.cli import main

    out = tmp_path / "run"
    argv = ["search", "--generations", "1", "--population", "4", "--duration", "0.5",
            "--workers", "2", "--out", str(out), "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["evaluations"] == 4 and isinstance(res["pareto"], list)
    for name in ("designs.csv", "checkpoint.pkl", "metadata.json", "pareto.png"):
        assert (out / name).is_file(), name
    if res["best"] is not None:
        assert res["best"]["certified"] and len(res["best"]["K1"]) == 6
        best = json.loads((out / "best.json").read_text())
        assert load_gains(str(out / "best.json")).shape == (2, 6) and best["eps"] == res["best"]["eps"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["seed"] == 0 and meta["versions"]["pymoo"]
    assert main(argv) == 2  # the directory holds a run now
