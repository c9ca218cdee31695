"""The batch design search: GA reproducibility, resume, ranking of failures, executors.

The search machinery is tested with fake synthesis functions (module level, so that worker
processes can unpickle them) on a 0.5 s horizon; the real LMI synthesis has its own tests.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time

import numpy as np
import pytest

from jaxsusp.controllers import load_gains
from jaxsusp.errors import InputError
from search.evaluate import EvalSetup, Envelope, evaluate_points
from search.executors import SolvePool
from search.ga import SearchConfig, pareto_set, run_search

K24 = load_gains("paper24")
#: A small scenario set on short horizons: two roads, two masses (written at import, so that
#: module-level configurations can name it).
SCENARIOS = os.path.join(os.path.dirname(__file__), "data", "short_scenarios.json")
#: Loose saturation and validity limits, so that the fake designs are ranked.
LOOSE = Envelope(max_saturation=0.5, min_cert_validity=0.5)
SETUP = EvalSetup(SCENARIOS, envelope=LOOSE)


def _ok(eps, rho, scale):
    return {"outcome": "verified", "gamma": 11.6 + eps, "K": K24 * scale, "reason": "",
            "status": "verified", "guaranteed_road_energy": rho / (11.6 + eps) ** 2}


def fake_synth(eps, rho, **options):
    """Infeasible for ρ_p > 1; otherwise paper24 scaled (one substep group, cheap to compile)."""
    if rho > 1.0:
        return {"outcome": "infeasible", "gamma": math.nan, "K": None,
                "reason": "fake: LMIs infeasible for rho > 1", "status": "infeasible"}
    return _ok(eps, rho, 0.8 + 0.4 * eps + 0.002 * (math.log10(rho) + 8) + 0.1 * options.get("delta", 0.0))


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


class BatchedFake:
    """A synthesis with ``many`` (a batched backend): each design's γ is the size of the task
    it came in; a task holding a point with ε = 0.47 raises, and alone (``__call__``)
    every point solves with γ = 11.6 + ε."""

    def granule(self, options):
        return 8

    def __call__(self, eps, rho, **options):
        return fake_synth(eps, rho, **options)

    def many(self, points, **options):
        if any(abs(e - 0.47) < 1e-12 for e, _, _ in points):
            raise RuntimeError("fake batch failure")
        return [fake_synth(e, r, delta=d) | {"gamma": float(len(points))} for e, r, d in points]


def _key(records):
    return [(r["gen"], r["index"], r["eps"], r["rho"], r["delta"], r["status"], r["rank"],
             None if math.isnan(r["wk_rms_accel"]) else round(r["wk_rms_accel"], 12)) for r in records]


@pytest.fixture(scope="module")
def pool():
    with SolvePool("local", workers=2, time_limit=60) as p:
        yield p


CFG = dict(generations=3, population=6, scenarios=SCENARIOS, validation=SCENARIOS, envelope=LOOSE, seed=7)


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
    assert [(r["eps"], r["rho"], r["delta"]) for r in resumed.pareto] == [(r["eps"], r["rho"], r["delta"]) for r in full.pareto]
    assert (tmp_path / "designs.csv").read_text().count("\n") == len(full.records) + 1
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temporary left


def test_infeasible_ranked_last_with_reason(uninterrupted):
    recs = uninterrupted[0].records
    bad = [r for r in recs if r["status"] != "ok"]
    ok = [r for r in recs if r["status"] == "ok"]
    assert bad and ok, "the default log10 rho range must hold both regions"
    assert all(r["rho"] > 1 and r["status"] == "infeasible" and "rho > 1" in r["reason"] for r in bad)
    assert min(r["rank"] for r in bad) > max(r["rank"] for r in ok)
    front = pareto_set(recs)
    assert front and all(r["status"] == "ok" and r["rank"] == 0 for r in front)
    assert front[0]["wk_rms_accel"] == min(r["wk_rms_accel"] for r in ok)
    # no ranked design dominates a front member in (W_k, tyre ratio)
    for f in front:
        assert not any(r["wk_rms_accel"] < f["wk_rms_accel"] and r["rms_tyre_ratio"] < f["rms_tyre_ratio"] for r in ok)
    # every record carries both rankings' metrics and the certificate's scope
    for r in ok:
        assert all(np.isfinite(r[k]) for k in ("wk_rms_accel", "rms_tyre_ratio", "rms_accel", "saturation_fraction",
                                               "guaranteed_road_energy"))


def test_crash_hang_error_and_nan_stay_in_their_rows(pool):
    pts = np.array([[0.5, 1e-5, 0.1], [0.1, 1e-5, 0.1], [0.25, 1e-5, 0.1], [0.35, 1e-5, 0.1], [0.95, 1e-5, 0.1],
                    [0.7, 1e-5, 0.1]])
    with SolvePool("local", workers=2, time_limit=3) as p:
        recs = evaluate_points(pts, p, SETUP, nasty_synth)
    status = [r["status"] for r in recs]
    assert status == ["ok", "crash", "timeout", "error", "invalid", "ok"]
    assert "died" in recs[1]["reason"] and "time limit" in recs[2]["reason"]
    assert "fake solver bug" in recs[3]["reason"] and "unstable" in recs[4]["reason"]
    assert math.isnan(recs[4]["wk_rms_accel"])
    # the healthy rows equal their own simulation alone
    alone = evaluate_points(pts[[0, 5]], pool, SETUP, nasty_synth)
    assert [recs[0]["wk_rms_accel"], recs[5]["wk_rms_accel"]] == pytest.approx(
        [a["wk_rms_accel"] for a in alone], rel=1e-12)


@pytest.mark.parametrize("n, workers, granule, sizes", [
    (24, 2, 8, [16, 8]), (12, 2, 8, [8, 4]), (5, 2, 8, [3, 2]), (1600, 2, 8, [800, 800]),
    (24, 2, 1, [12, 12]), (3, 4, 8, [1, 1, 1]), (0, 2, 8, [])])
def test_tasks_hold_whole_batches_of_the_backend(n, workers, granule, sizes):
    from search.solving import task_indices

    tasks = task_indices(n, workers, granule)
    assert [len(t) for t in tasks] == sizes
    assert sorted(np.concatenate(tasks).tolist() if tasks else []) == list(range(n))  # each point once
    if n >= workers * granule:  # every task is whole blocks [8k, 8k + 8), one partial at most
        blocks = {int(i) // granule for t in tasks for i in t}
        assert sum(len(t) % granule != 0 for t in tasks) <= 1
        assert all({int(i) // granule for i in t} <= blocks for t in tasks)
        assert all(set(np.asarray(t) // granule).isdisjoint(set(np.asarray(u) // granule))
                   for t in tasks for u in tasks if t is not u)


def test_batched_solves_come_back_in_order_and_a_failing_batch_point_by_point(pool):
    """Through the pool, 24 points go out as two tasks of 16 and 8 (whole batches of the
    backend's 8) and come back in point order; a task that raises is solved again point by
    point, so only its own points lose the batch (none of them fails alone)."""
    eps = np.linspace(0.1, 0.9, 24)
    pts = np.column_stack([eps, np.full(24, 1e-5), np.full(24, 0.1)])
    recs = evaluate_points(pts, pool, SETUP, BatchedFake())
    assert [r["eps"] for r in recs] == pytest.approx(eps.tolist(), rel=0)
    assert all(r["status"] == "ok" for r in recs)
    assert sorted(r["gamma"] for r in recs) == [8.0] * 8 + [16.0] * 16
    assert [recs[i]["gamma"] for i in range(0, 24, 8)] == [16.0, 8.0, 16.0]  # blocks dealt in turn
    eps[10] = 0.47  # in the second block: the task of blocks 0 and 2 is unaffected
    pts[:, 0] = eps
    recs = evaluate_points(pts, pool, SETUP, BatchedFake())
    assert all(r["status"] == "ok" for r in recs)
    assert [r["gamma"] for r in recs[8:16]] == pytest.approx((11.6 + eps[8:16]).tolist(), rel=1e-12)
    assert [r["gamma"] for r in recs[:8] + recs[16:]] == [16.0] * 16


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
    ({"scenarios": "moon"}, "unknown scenario set"),
    ({"generations": -1}, "generations"),
    ({"seed": -1}, "seed"),
    ({"delta_bounds": (0.5, 0.1)}, "delta range"),
    ({"objectives": "speed"}, "unknown objectives"),
    ({"synth_options": {"foo": "1"}}, "unknown synthesis option"),
    ({"synth_options": {"criterion": "nope"}}, "criterion"),
    ({"synth_options": {"backend": "jax", "solver": "scs"}}, "backend jax solves with its own method"),
    ({"time_limit": math.inf}, "time limit"),
])
def test_bad_config_is_input_error(kw, msg):
    with pytest.raises(InputError, match=msg):
        SearchConfig(**kw).check()


def test_cli_input_errors(tmp_path, capsys):
    from jaxsusp.cli import main

    assert main(["search", "--resume", str(tmp_path)]) == 2
    assert "no checkpoint.json" in capsys.readouterr().err
    assert main(["search", "--population", "0"]) == 2
    assert main(["search", "--scenarios", "moon"]) == 2
    assert main(["search", "--eps-range", "0.5", "1.5"]) == 2
    assert main(["grid", "--n-eps", "0"]) == 2
    assert main(["search", "--seed", "-1"]) == 2
    assert main(["search", "--synth", "foo=1"]) == 2
    assert main(["search", "--duration", "inf"]) == 2  # no such option any more: one line too
    f = tmp_path / "a_file"
    f.write_text("keep")
    assert main(["search", "--out", str(f)]) == 2 and f.read_text() == "keep"
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 8


def test_envelope_turns_designs_constrained_with_scenario_named():
    """A force limit of 50 N: paper24-like gains miss the envelope; the record says which
    constraint on which scenario, keeps its metrics (the worst force over the scenarios), and
    is not ranked; without the limit the same design is ranked."""
    env = dict(max_saturation=None, min_cert_validity=None, tyre_contact=False, travel=False)
    strict = EvalSetup(SCENARIOS, envelope=Envelope(max_force=50.0, **env))
    with SolvePool("local", workers=1, time_limit=60) as p:
        r = evaluate_points(np.array([[0.5, 1e-5, 0.1]]), p, strict, fake_synth)[0]
        free = evaluate_points(np.array([[0.5, 1e-5, 0.1]]), p, EvalSetup(SCENARIOS, envelope=Envelope(**env)),
                               fake_synth)[0]
    assert r["status"] == "constrained" and "force on" in r["reason"] and free["status"] == "ok"
    from jaxsusp.scenarios import load_scenarios, simulate_scenarios

    m = simulate_scenarios(load_scenarios(SCENARIOS), r["K"][None], eps=0.5)
    assert r["g_force"] == pytest.approx((m.max_force[:, 0].max() - 50.0) / 50.0, rel=1e-12)
    assert r["g_force"] > 0


def test_cli_search_end_to_end_with_the_real_synthesis(tmp_path, capsys):
    """The wiring: real LMI synthesis, files of the run directory, the JSON contract."""
    import json

    from jaxsusp.cli import main

    out = tmp_path / "run"
    argv = ["search", "--generations", "1", "--population", "4", "--scenarios", SCENARIOS,
            "--validation", SCENARIOS, "--workers", "2", "--out", str(out), "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["evaluations"] == 4 and isinstance(res["pareto"], list)
    keys = {"best", "best_rule", "best_validation", "pareto", "evaluations", "generations", "seconds",
            "out", "baselines"}  # docs/search.md
    assert keys <= set(res), keys - set(res)
    assert res["generations"] == 1 and res["out"] == str(out)
    designs = (out / "designs.csv").read_text().splitlines()
    assert len(designs) == 1 + 4
    for name in ("designs.csv", "checkpoint.json", "metadata.json", "pareto.png", "validation.md",
                 "validation.json"):
        assert (out / name).is_file(), name
    if res["best"] is not None:
        assert res["best"]["certified"] and len(res["best"]["K1"]) == 6
        best = json.loads((out / "best.json").read_text())
        assert load_gains(str(out / "best.json")).shape == (2, 6) and best["eps"] == res["best"]["eps"]
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["seed"] == 0 and meta["versions"]["pymoo"]
    assert main(argv) == 2  # the directory holds a run now
    # A new run solves with the batched JAX backend by default, and the records say who answered.
    assert json.loads((out / "checkpoint.json").read_text())["config"]["synth_options"]["backend"] == "jax"
    rows = list(csv.DictReader(io.StringIO((out / "designs.csv").read_text())))
    solvers = {r["solver"] for r in rows if r["status"] != "infeasible"}
    assert solvers <= {"JAX", "CLARABEL", "SCS", ""} and solvers & {"JAX", "CLARABEL", "SCS"}


def test_a_new_run_defaults_to_the_jax_backend_and_an_old_checkpoint_keeps_cvxpy():
    from dataclasses import asdict

    from search.evaluate import new_run_options

    assert SearchConfig().synth_options == {"backend": "jax"}
    assert new_run_options({"backend": "cvxpy", "delta": 0.2}) == {"backend": "cvxpy", "delta": 0.2}
    saved = asdict(SearchConfig(synth_options={}))  # what a checkpoint of an older version holds
    assert SearchConfig.from_dict(saved).check().synth_options == {}
    del saved["synth_options"]
    assert SearchConfig.from_dict(saved).synth_options == {}


@pytest.mark.parametrize("content", ["{not json", '{"version": 1}', '{"version": 2, "config": {}, "records": [], "generation": "x", "algorithm": {}}',
                                     '{"version": 2, "config": {}, "records": [], "generation": 1, "algorithm": {"pop": 3}}'])
def test_bad_checkpoint_is_refused_and_left_as_it_was(tmp_path, capsys, content):
    from jaxsusp.cli import main

    (tmp_path / "checkpoint.json").write_text(content)
    before = sorted((p.name, p.read_bytes()) for p in tmp_path.iterdir())
    assert main(["search", "--resume", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert sorted((p.name, p.read_bytes()) for p in tmp_path.iterdir()) == before


def test_checkpoint_is_data_and_resume_keeps_the_runs_own_length(pool, uninterrupted, tmp_path):
    """The checkpoint is plain JSON (no code to run when opened); a run resumed without
    --generations stops at its own count."""
    import json

    cfg = {**CFG, "generations": 2}
    run_search(SearchConfig(**cfg), tmp_path, pool=pool, synth=fake_synth, stop_after=1)
    state = json.loads((tmp_path / "checkpoint.json").read_text())
    assert state["version"] == 2 and state["generation"] == 1 and len(state["algorithm"]["pop"]) == 6
    resumed = run_search(SearchConfig(**{**cfg, "generations": 1}), tmp_path, pool=pool, synth=fake_synth, resume=True)
    assert resumed.generations_done == 2
    assert _key(resumed.records) == _key(uninterrupted[0].records[:12])


def stiff_synth(eps, rho, **options):
    """ε > 0.5: paper24 with a spool gain of −4e7 (a closed-loop pole near −1.3e7 s⁻¹, beyond
    RK4 at any practical step); otherwise fake_synth's designs."""
    if eps <= 0.5:
        return fake_synth(eps, rho, **options)
    K = K24.copy()
    K[:, 5] = -4e7
    return {**_ok(eps, rho, 1.0), "K": K}


def test_search_with_stiff_implicit_matches_radau(pool):
    """With stiff="implicit" the stiff designs of a search are simulated, not dropped: their
    recorded mean RMS acceleration over the scenario set equals the mean of scipy's Radau
    runs of the same gains; with stiff="flag" the same designs are invalid, saying why."""
    from jaxsusp.params import plant_params
    from jaxsusp.reference import reference_simulate
    from jaxsusp.scenarios import load_scenarios

    cfg = {**CFG, "generations": 1, "population": 4, "validation": None, "seed": 3}
    implicit = run_search(SearchConfig(**cfg, stiff="implicit"), None, pool=pool, synth=stiff_synth).records
    flagged = run_search(SearchConfig(**cfg, stiff="flag"), None, pool=pool, synth=stiff_synth).records
    stiff = [i for i, r in enumerate(implicit) if r["eps"] > 0.5 and r["rho"] <= 1.0]
    assert stiff and len(stiff) < len(implicit), [(r["eps"], r["rho"]) for r in implicit]
    K = stiff_synth(0.9, 1e-5)["K"]
    refs = []
    for sc in load_scenarios(SCENARIOS).scenarios:
        ref, _ = reference_simulate(plant_params(dict(sc.plant)), "fuzzy", K, sc.road.build(), sc.duration,
                                    method="Radau", rtol=1e-8, atol=1e-10)
        refs.append(ref["rms_accel"])
    for i in stiff:
        assert implicit[i]["status"] in ("ok", "constrained"), implicit[i]["reason"]
        assert implicit[i]["rms_accel"] == pytest.approx(np.mean(refs), rel=5e-3)
        assert flagged[i]["status"] == "invalid" and "stiff" in flagged[i]["reason"]
    for i in set(range(len(implicit))) - set(stiff):  # the others are the same either way
        assert implicit[i]["status"] == flagged[i]["status"]


def wait_then_mark(folder: str, go: str) -> None:
    """A warm-up call: wait (at most 20 s) for the file ``go``, then leave a file named after
    this worker, saying whether ``go`` came."""
    deadline = time.monotonic() + 20
    while not os.path.exists(go) and time.monotonic() < deadline:
        time.sleep(0.02)
    with open(os.path.join(folder, str(os.getpid())), "w") as f:
        f.write("went" if os.path.exists(go) else "gave up")


def fail_warm_call() -> None:
    raise RuntimeError("a warm-up that fails")


def pid_of(_):
    return os.getpid()


def test_pool_start_returns_before_its_warm_up_and_map_waits_for_it(tmp_path):
    """Starting a local pool does not wait for the workers: the warm-up call waits for a file
    this test writes only after the pool has started (a start that waited would see it give
    up).  Each worker then runs the warm-up call once, before any task."""
    go = str(tmp_path / "go")
    marks = tmp_path / "marks"
    marks.mkdir()
    with SolvePool("local", workers=2, time_limit=60, warm_call=(wait_then_mark, (str(marks), go))) as p:
        open(go, "w").close()
        pids = p.map(pid_of, [(i,) for i in range(6)])
    assert {f.read_text() for f in marks.iterdir()} == {"went"}
    assert {int(f.name) for f in marks.iterdir()} >= set(pids)


def test_a_failing_warm_call_is_ignored_and_a_failing_import_raises():
    with SolvePool("local", workers=1, time_limit=60, warm_call=(fail_warm_call, ())) as p:
        assert p.map(square_of, [(3,)]) == [9]
    with SolvePool("local", workers=1, time_limit=60, warm_module="no_such_module_here") as p:
        with pytest.raises(ModuleNotFoundError):
            p.map(square_of, [(3,)])


def square_of(x):
    return x * x


class _Recorder:
    """A synthesis with ``many`` whose batches are 3 points: records what it was asked."""

    def __init__(self):
        self.asked = []

    def granule(self, options):
        return 3

    def many(self, points, **options):
        self.asked.append((np.asarray(points), options))
        return [{"outcome": "verified"} for _ in points]


def test_warm_task_solves_one_batch_at_the_warm_point():
    from search.solving import WARM_POINT, warm_task

    synth = _Recorder()
    warm_task(synth, {"backend": "jax", "delta": 0.3})
    ((points, options),) = synth.asked
    np.testing.assert_array_equal(points, np.tile([*WARM_POINT, 0.3], (3, 1)))
    assert options == {"backend": "jax"}


def device_count_of(_):
    """The JAX device count of the worker this runs in (jaxsusp's configuration applied)."""
    import jaxsusp

    jaxsusp.configure()
    import jax

    return jax.local_device_count()


@pytest.mark.parametrize("devices", [1, 2])
def test_worker_devices_sets_each_workers_host_devices(devices):
    """Each local worker starts its JAX backend with the host device count asked for, whatever
    this process has; the search's pool asks for WORKER_DEVICES (one: one compilation per LMI
    program)."""
    with SolvePool("local", workers=1, time_limit=120, worker_devices=devices) as p:
        assert p.map(device_count_of, [(0,), (1,)]) == [devices, devices]
    from search.solving import WORKER_DEVICES
    from search.ga import search_pool

    assert search_pool(SearchConfig()).worker_devices == WORKER_DEVICES == 1
    with pytest.raises(InputError):
        SolvePool("local", worker_devices=0)


def test_baselines_are_read_back_only_for_the_same_scenarios_step_and_envelope(tmp_path, monkeypatch):
    """The second call on the same set reads the stored baselines: nothing is simulated and the
    values are the same, to the last bit and type; another envelope or a damaged file simulates
    them again, another step is kept apart; with the cache off nothing is read."""
    import dataclasses
    import json

    import search.baselines as B
    from jaxsusp import programs

    store = tmp_path / "store"
    monkeypatch.setenv(programs.ENV, str(store))
    f = tmp_path / "short.json"
    f.write_text(json.dumps({"name": "short", "scenarios": [
        {"road": "paper", "duration": 0.3}, {"road": "iso-B:2@20", "duration": 0.2, "plant": {"ms": 370}}]}))
    setup = EvalSetup(scenarios=str(f))
    runs = []
    real = B.simulate_baselines
    monkeypatch.setattr(B, "simulate_baselines", lambda *a, **k: runs.append(a[0]) or real(*a, **k))

    def exact(x):  # every leaf with its type: 1 and 1.0, True and 1 differ
        if isinstance(x, dict):
            return {k: exact(v) for k, v in x.items()}
        if isinstance(x, list):
            return [exact(v) for v in x]
        return (type(x).__name__, repr(x))

    first = B.baseline_summaries(setup)
    again = B.baseline_summaries(setup)
    assert len(runs) == 1 and exact(again) == exact(first)
    assert set(first) == {"passive", "skyhook", "paper24"} and len(list(store.glob("baselines-*.json"))) == 1

    other = dataclasses.replace(setup, envelope=Envelope(max_saturation=0.5))
    B.baseline_summaries(other)
    assert runs == [setup, other] and len(list(store.glob("baselines-*.json"))) == 2
    # another step is another file (not simulated here: its programs would compile)
    assert B._stored_path(dataclasses.replace(setup, dt=5e-4), ("paper24",)) != B._stored_path(setup, ("paper24",))

    for p in store.glob("baselines-*.json"):
        p.write_text("{not json")
    assert exact(B.baseline_summaries(setup)) == exact(first) and len(runs) == 3
    B._stored_path(setup, ("paper24",)).write_text('{"passive": {}}')  # JSON, but not baselines
    assert exact(B.baseline_summaries(setup)) == exact(first) and len(runs) == 4

    monkeypatch.setenv(programs.ENV, "off")
    B.baseline_summaries(setup)
    assert len(runs) == 5
