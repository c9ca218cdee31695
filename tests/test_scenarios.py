"""Scenario sets, the robust-design metrics (tyre lift-off, certificate validity, road energy)
against the scipy reference or analytic values, and the limits on a run's size."""

import json
import math

import numpy as np
import pytest
from scipy.integrate import quad

import jaxsusp as js
from jaxsusp.metrics import FLAG_TYRE_LIFT, FLAG_UNSTABLE
from jaxsusp.reference import reference_simulate
from jaxsusp.scenarios import PRESET_SETS, load_scenarios, preset, simulate_controller, simulate_scenarios


def test_presets_cover_the_envelope_with_disjoint_seeds():
    train, valid = preset("train"), preset("validation")
    assert not (train.seeds & valid.seeds)
    for s in (train, valid):
        kinds = {sc.road.kind for sc in s}
        classes = {sc.road.road_class for sc in s if sc.road.kind == "iso"}
        speeds = [sc.road.speed for sc in s if sc.road.kind == "iso"]
        masses = {dict(sc.plant).get("ms", 290.0) for sc in s}
        assert kinds == {"paper", "iso", "bump"} and classes == {"A", "B", "C"}
        assert min(speeds) <= 10 and max(speeds) >= 25 and all(8 <= v <= 30 for v in speeds)
        assert len(masses) >= 2 and min(masses) <= 250 and max(masses) >= 350
    assert set(PRESET_SETS) >= {"train", "validation"}


def test_scenario_files_json_and_toml(tmp_path):
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"name": "mine", "scenarios": [
        {"road": "iso-B:3@20", "duration": 2, "plant": {"ms": 370}, "label": "B laden"}, {"road": "paper"}]}))
    t = tmp_path / "s.toml"
    t.write_text('name = "mine"\n[[scenarios]]\nroad = "iso-B:3@20"\nduration = 2\nlabel = "B laden"\n'
                 '[scenarios.plant]\nms = 370\n[[scenarios]]\nroad = "paper"\n')
    a, b = load_scenarios(str(j)), load_scenarios(str(t))
    assert a == b and a.names == ["B laden", "paper"] and a.scenarios[0].params().ms == 370.0


@pytest.mark.parametrize("content, msg", [
    ("{", "not valid JSON"), ('{"scenarios": []}', "non-empty"), ('{"scenarios": [{"duration": 1}]}', "needs a 'road'"),
    ('{"scenarios": [{"road": "iso-Z"}]}', "ISO 8608 class"), ('{"scenarios": [{"road": "paper", "plant": {"mass": 1}}]}', "unknown plant"),
    ('{"scenarios": [{"road": "paper", "duration": -1}]}', "must be > 0"), ('{"scenarios": [{"road": "paper", "speed": 3}]}', "unknown keys"),
    ('{"scenarios": [{"road": "iso-C:-1"}]}', ">= 0"),
    ('{"scenarios": [{"road": "paper", "plant": {"duration": 1}}]}', "unknown plant"),
    ('{"scenarios": [{"road": "paper", "plant": {"road": "x"}}]}', "unknown plant"),
])
def test_bad_scenario_files(tmp_path, content, msg):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(js.InputError, match=msg):
        load_scenarios(str(f))


def test_scenario_batch_pairs_each_plant_with_its_road():
    """(S, N) from one batched call equals each scenario simulated on its own plant and road."""
    sset = load_scenarios_inline([("paper", 1.0, {"ms": 370.0}), ("iso-B:1@20", 1.0, {}), ("bump:0.05:3@6", 0.5, {"ms": 240.0})])
    K = np.stack([js.load_gains("paper24"), 1.1 * js.load_gains("paper24")])
    m = simulate_scenarios(sset, K, eps=np.array([0.516, 0.516]))
    for s, sc in enumerate(sset):
        for j in range(2):
            solo, _ = js.simulate(sc.params(), js.FuzzyPDC(K[j], 0.516), sc.road.build(), sc.duration)
            for name in ("wk_rms_accel", "rms_accel", "cert_violation", "peak_tyre_load"):
                assert m.__getattribute__(name)[s, j] == pytest.approx(float(getattr(solo, name)), rel=1e-12)


@pytest.mark.parametrize("name", ["passive", "skyhook", "pdc", "unstable"])
def test_one_controller_on_a_scenario_set_equals_each_scenario_alone(name):
    """simulate_controller runs the set in one batched call, read off road tables: each
    scenario's metrics and flags are simulate()'s on its own plant and phasor road."""
    K = js.load_gains("paper24")
    unstable = K.copy()
    unstable[:, 4] = 2.0  # positive force feedback: an eigenvalue in the right half plane
    ctrl = {"passive": js.Passive(), "skyhook": js.Skyhook(), "pdc": js.FuzzyPDC(K, 0.516),
            "unstable": js.FuzzyPDC(unstable, 0.516)}[name]
    sset = load_scenarios_inline([("paper", 1.0, {"ms": 370.0}), ("iso-B:1@20", 1.0, {}), ("bump:0.05:3@6", 0.5, {"ms": 240.0})])
    m = simulate_controller(sset, ctrl)
    assert m.rms_accel.shape == (3,)
    for s, sc in enumerate(sset):
        solo, _ = js.simulate(sc.params(), ctrl, sc.road.build(), sc.duration)
        assert int(m.flags[s]) == int(solo.flags) and bool(m.valid[s]) == bool(solo.valid)
        for field in ("wk_rms_accel", "rms_accel", "rms_tyre_ratio", "max_deflection", "peak_tyre_load"):
            want = float(getattr(solo, field))
            if name == "unstable":
                assert math.isnan(want) and math.isnan(m.__getattribute__(field)[s])
            else:
                assert m.__getattribute__(field)[s] == pytest.approx(want, rel=1e-12)
    if name == "unstable":
        assert np.all(m.flags == FLAG_UNSTABLE)
    else:  # and an independent method: scipy's DOP853 on the laden paper-road scenario
        sc = sset.scenarios[0]
        kind = {"passive": "passive", "skyhook": "skyhook", "pdc": "fuzzy"}[name]
        ref, _ = reference_simulate(sc.params(), kind, K if kind == "fuzzy" else None, sc.road.build(), sc.duration)
        assert m.rms_accel[0] == pytest.approx(ref["rms_accel"], rel=1e-6)


def test_paired_simulation_refuses_unstacked_scenarios():
    with pytest.raises(js.InputError, match="stacked along a leading axis"):
        js.simulate_paired(js.plant_params(), js.Passive(), js.paper_road(), 1.0)


def load_scenarios_inline(items):
    from jaxsusp.scenarios import ScenarioSet, scenario

    return ScenarioSet("inline", tuple(scenario(r, d, **pl) for r, d, pl in items))


def test_laden_scenario_matches_scipy_reference():
    sset = load_scenarios_inline([("iso-C:4@8", 2.0, {"ms": 370.0})])
    sc = sset.scenarios[0]
    K = js.load_gains("paper24")
    ref, X = reference_simulate(sc.params(), "fuzzy", K, sc.road.build(), 2.0, rtol=1e-9, atol=1e-11)
    m = simulate_scenarios(sset, K[None], eps=0.516)
    assert m.rms_accel[0, 0] == pytest.approx(ref["rms_accel"], rel=1e-6)
    p = sc.params()
    # certificate validity from the reference's own states: |F_a| > 800 N or |u| > u_lim/ε
    f = np.sqrt(np.maximum(p.Ps - np.sign(X[:, 5]) * X[:, 4] / p.As, 0))
    h1 = np.clip((p.fmax - f) / (p.fmax - p.fmin), 0, 1)
    u = np.einsum("ij,ij->i", h1[:, None] * K[0] + (1 - h1)[:, None] * K[1], X)
    outside = (np.abs(X[:, 4]) > 800) | (np.abs(u) > p.ulim / 0.516)
    assert m.cert_violation[0, 0] == pytest.approx(outside.mean(), abs=1e-3)
    assert m.peak_tyre_load[0, 0] == pytest.approx(np.abs(p.kt * X[:, 1]).max(), rel=1e-5)


def test_tyre_lift_off_on_a_rough_road_is_flagged():
    """Passive on class D at 30 m/s: the scipy reference's states show the dynamic tyre load
    above the static load; the simulator flags the run invalid with the lift-off bit only."""
    p, road = js.plant_params(), js.parse_road("iso-D:0@30")
    ref, X = reference_simulate(p, "passive", None, road, 2.0, rtol=1e-9, atol=1e-11)
    static = (p.ms + p.mu) * p.gravity
    lift = np.abs(p.kt * X[:, 1]) > static
    assert lift.mean() > 0.05
    m, _ = js.simulate(p, js.Passive(), road, 2.0)
    assert not bool(m.valid) and int(m.flags) == FLAG_TYRE_LIFT
    assert float(m.tyre_lift_fraction) == pytest.approx(lift.mean(), abs=1e-3)
    assert float(m.peak_tyre_load) == pytest.approx(np.abs(p.kt * X[:, 1]).max(), rel=1e-6)
    assert float(m.rms_tyre_ratio) == pytest.approx(np.sqrt(np.mean((p.kt * X[:, 1]) ** 2)) / static, rel=1e-6)
    # the same car on a smooth road keeps contact and stays valid
    ok, _ = js.simulate(p, js.Passive(), js.parse_road("iso-A:0@10"), 2.0)
    assert bool(ok.valid) and float(ok.tyre_lift_fraction) == 0.0


def test_road_energy_against_quadrature():
    """‖ż_r‖₂² over 5 s of road (25): sample sum × dt against scipy's adaptive quadrature."""
    m, _ = js.simulate(js.plant_params(), js.Passive(), js.paper_road(), 5.0)
    a, f = np.array([0.0254, 0.005, 0.001]), np.array([1.0, 5.25, 10.75])
    w = lambda t: float(np.sum(a * 2 * math.pi * f * np.cos(2 * math.pi * f * t)))  # noqa: E731
    exact = quad(lambda t: w(t) ** 2, 0, 5, limit=500)[0]
    assert float(m.road_energy) == pytest.approx(exact, rel=1e-3)
    assert 0.14 < exact < 0.15


def test_oversized_horizon_is_refused_with_its_size(capsys):
    from jaxsusp.cli import main

    with pytest.raises(js.InputError, match=r"needs 1e\+09 samples"):
        js.simulate(js.plant_params(), js.Passive(), js.paper_road(), 1e6)
    assert main(["simulate", "--duration", "1e6"]) == 2
    assert main(["simulate", "--duration", "1e9"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(e.startswith("jaxsusp: error:") for e in err)


@pytest.mark.parametrize("target", ["file_parent", "dir", "ext", "proc"])
def test_plot_path_checked_before_work(tmp_path, capsys, target):
    from jaxsusp.cli import main

    f = tmp_path / "f"
    f.write_text("keep")
    path = {"file_parent": f / "x.png", "dir": tmp_path, "ext": tmp_path / "x.jpg", "proc": "/proc/x.png"}[target]
    assert main(["simulate", "--duration", "0.1", "--plot", str(path)]) == 2
    assert f.read_text() == "keep"
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("argv", [
    ["simulate", "--road", "iso-C", "--seed", "-1"], ["simulate", "--road", "iso-C:-1"],
    ["simulate", "--road", "bump:0"], ["simulate", "--road", "iso-C@"], ["simulate", "--duration", "inf"],
    ["design", "--eps", "0.5", "--rho", "1e-5", "--delta", "1e308"], ["design", "--eps", "x", "--rho", "1"],
    ["search", "--seed", "-1"], ["search", "--synth", "foo=1"], ["search", "--population", "100000"],
    ["search", "--workers", "0"], ["search", "--executor", "foo"], ["grid", "--n-eps", "100000"],
    ["tune", "--from", "paper24", "--eps", "0.5", "--rho", "1e-5", "--roads", "iso-C:-1"],
])
def test_bad_input_one_line_exit_2_before_work(argv, capsys, tmp_path):
    """Each answered with exit 2 and one line naming the problem, no traceback, no progress bar."""
    from jaxsusp.cli import main

    assert main([*argv, *(["--out", str(tmp_path / "o")] if argv[0] in ("search", "grid") else [])]) == 2
    cap = capsys.readouterr()
    assert cap.err.count("\n") == 1 and cap.err.startswith("jaxsusp: error:") and "Traceback" not in cap.err
    assert not (tmp_path / "o").exists()


def test_certify_refuses_gains_too_large_to_certify(tmp_path, capsys):
    from jaxsusp.cli import main

    f = tmp_path / "g.json"
    f.write_text(json.dumps({"K1": [1e308] * 6, "K2": [1.0] * 6}))
    assert main(["certify", "--gains", str(f), "--eps", "0.5", "--rho", "1e-5"]) == 2
    assert "beyond what can be certified" in capsys.readouterr().err


def test_result_files_get_the_users_umask(tmp_path):
    """Atomic writes go through a 0600 temporary file; the result must have the umask's mode."""
    import os
    import stat

    from jaxsusp.io import write_json

    old = os.umask(0o022)
    try:
        f = write_json(tmp_path / "r.json", {"a": float("nan")})
    finally:
        os.umask(old)
    assert stat.S_IMODE(f.stat().st_mode) == 0o644 and json.loads(f.read_text()) == {"a": None}
