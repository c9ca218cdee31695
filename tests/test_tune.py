"""Certified gradient tuning: the loss against the simulator's recorded trajectory, gradient vs
finite differences, no uncertified step accepted, the start moved into a γ budget, and the
CLI's gains certified by the test suite's own (19)/(23) and python-control checks.

Short horizons (0.2–0.5 s) keep the whole file near a minute on two cores.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp.cli import main
from jaxsusp.comfort import wk_weighted
from jaxsusp.controllers import FuzzyPDC, load_gains
from jaxsusp.metrics import MetricsObserver
from jaxsusp.params import plant_params
from jaxsusp.roads import Road, iso8608_road, paper_road
from jaxsusp.rollout import rollout
from jaxsusp.scenarios import Scenario, ScenarioSet
from jaxsusp.roads import parse_road_spec
from jaxsusp.solvers import RK4
from jaxsusp.synthesis import certify
from jaxsusp.tune import TuneConfig, accept, tune
from jaxsusp.tune_loss import Coords, LossObserver, Objective, Weights

from test_synthesis import check_independently

EPS, RHO = 0.516, 3.98e-5
#: Limits low enough that every penalty is active on a short horizon.
TIGHT = Weights(sat=3e3, cert=2e3, defl=5.0, tyre=4.0, margin=0.9, max_saturation=1e-4,
                max_cert_violation=1e-4, width=0.3)
TIGHT_PLANT = {"rattle": 0.004}


def _numpy_terms(p, K, road, n, w, objective):
    """The five loss terms from the simulator's recorded trajectory (metrics observer, no
    checkpointing), W_k applied afterwards by the comfort module's own scan."""
    _, tr = rollout(p, FuzzyPDC(jnp.asarray(K), EPS), road, RK4(3), MetricsObserver(1e-3), n, 1e-3, record=True)
    s = tr.sample
    relu = lambda v: np.maximum(v, 0.0)  # noqa: E731
    a = np.asarray(wk_weighted(s.accel, 1e-3)) if objective == "wk" else np.asarray(s.accel)
    keep = 1 - w.margin
    sigmoid = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
    u, F = np.abs(np.asarray(s.voltage)), np.abs(np.asarray(s.force))
    cert = np.maximum(F / p.force_region, u * EPS / p.ulim)
    return np.array([
        np.mean(a**2),
        np.mean(sigmoid((u / p.ulim - 1) / w.width)),
        np.mean(sigmoid((cert - 1) / w.width)),
        np.mean(relu(np.abs(np.asarray(s.deflection)) / p.rattle - keep) ** 2),
        np.mean(relu(np.abs(np.asarray(s.tyre_load)) / ((p.ms + p.mu) * p.gravity) - keep) ** 2),
    ])


def _numpy_loss(terms, w):
    """The loss of one scenario from its mean terms, written out again (not penalised())."""
    keep = 1 - w.share_margin
    relu = lambda v: max(v, 0.0)  # noqa: E731
    return (np.sqrt(terms[0]) + w.sat * relu(terms[1] - keep * w.max_saturation) ** 2
            + w.cert * relu(terms[2] - keep * w.max_cert_violation) ** 2 + w.defl * terms[3] + w.tyre * terms[4])


@pytest.mark.parametrize("objective", ["wk", "rms"])
def test_checkpointed_loss_fold_matches_recorded_trajectory(objective):
    p, K = plant_params(TIGHT_PLANT), load_gains("paper24")
    road = iso8608_road("B", 20.0, 1)
    obs = LossObserver(TIGHT, objective, 1e-3)
    mine, _ = rollout(p, FuzzyPDC(jnp.asarray(K), EPS), road, RK4(3), obs, 400, 1e-3, checkpoint_block=20)
    ref = _numpy_terms(p, K, road, 400, TIGHT, objective)
    assert np.all(ref > 0)  # every term is exercised
    np.testing.assert_allclose(np.asarray(mine), ref, rtol=1e-9)


def _set(roads, duration, **plant):
    return ScenarioSet("t", tuple(Scenario(parse_road_spec(r), duration, tuple(sorted(plant.items()))) for r in roads))


def test_gradient_matches_central_differences():
    """d loss along a random direction of the LMI variables vs central differences of a loss
    assembled from the simulator's recorded trajectories (not the checkpointed fold)."""
    p, K0 = plant_params(TIGHT_PLANT), load_gains("paper24")
    r0 = certify(K0[0], K0[1], EPS, RHO)
    coords = Coords.at(r0.Q, r0.Y)
    X = coords.normalise(r0.Q, r0.Y)
    sset = _set(["paper", "iso-B:1@20"], 0.3, **TIGHT_PLANT)
    obj = Objective(sset, coords, EPS, TIGHT, "wk", block=15)
    (_, _), g = obj.value_and_grad(X, 3)
    rng = np.random.default_rng(0)
    V = {"Q": rng.standard_normal((6, 6)), "Y": rng.standard_normal((2, 6))}
    V["Q"] = 0.5 * (V["Q"] + V["Q"].T)
    directional = sum(float(np.sum(np.asarray(g[k]) * V[k])) for k in X)
    roads = [paper_road(), iso8608_road("B", 20.0, 1)]

    def f(t):
        Xt = {k: np.asarray(X[k]) + t * V[k] for k in X}
        K = np.asarray(coords.gains(Xt))
        return float(np.mean([_numpy_loss(_numpy_terms(p, K, r, 300, TIGHT, "wk"), TIGHT) for r in roads]))

    h = 1e-5
    fd = (f(h) - f(-h)) / (2 * h)
    assert abs(directional) > 1e-3
    assert directional == pytest.approx(fd, rel=1e-5)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in g.values())


def test_accept_rejects_uncertified_gains():
    p, K = plant_params(), load_gains("paper24")
    assert accept(K, p, EPS, RHO, None, 1e-3)[0]
    assert not accept(K, p, EPS, RHO, 11.0, 1e-3)[0]  # certified, but gamma 11.9 > budget 11
    bad = K.copy()
    bad[:, 5] *= -1  # the spool loop turned around: unstable vertex closed loops
    assert not accept(bad, p, EPS, RHO, None, 1e-3)[0]


def _noop_project(X, coords, eps, rho, budget, metric=None):
    """A 'projection' that does nothing: the raw Adam target, as if it were a certificate."""
    Q, Y = coords.original(X)
    return Q, Y, 1.0, 1.0


def test_uncertified_steps_are_never_accepted():
    """Without projection, Adam's raw targets: small ones stay inside the certified set, large
    ones leave it, or leave a γ budget 0.3 % above paper24's (a raw step that stays stable and
    even certifies, but at a larger γ, is then not certified *within the budget*: without the
    budget every raw target that was integrable happened to certify, so a loop that never
    certified would have passed).  The loop must keep some and refuse others, and every point
    it kept must pass the suite's own independent check, within the budget."""
    p = plant_params()
    budget = 1.003 * certify(*load_gains("paper24"), EPS, RHO).gamma
    cfg = TuneConfig(EPS, RHO, steps=6, lr=0.3, roads="paper", duration=0.2, max_halvings=3,
                     gamma_budget=budget)
    res = tune(load_gains("paper24"), cfg, project=_noop_project)
    assert res.rejected > 0 or any(h["halvings"] > 0 for h in res.history)
    assert res.accepted > 0
    kept = {tuple(np.ravel(h["K"])) for h in res.history}
    assert len(kept) > 1  # the loop really moved
    for Kt in kept:
        K = np.reshape(Kt, (2, 6))
        r = certify(K[0], K[1], EPS, RHO, p=p)
        check_independently(r)
        assert r.gamma <= budget * (1 + 1e-6)


def test_start_moved_into_a_gamma_budget_below_its_gamma():
    """paper24 certifies at γ ≈ 11.9; a budget of 11.75 (above γ* ≈ 11.57) forces the start
    to be projected into the budget first, and every kept point respects it."""
    budget = 11.75
    g24 = certify(*load_gains("paper24"), EPS, RHO).gamma
    assert g24 > budget
    cfg = TuneConfig(EPS, RHO, steps=2, roads="paper", duration=0.2, gamma_budget=budget)
    res = tune(load_gains("paper24"), cfg)
    assert res.certified and res.gamma0 == pytest.approx(g24)
    for h in res.history:
        K = np.asarray(h["K"])
        r = certify(K[0], K[1], EPS, RHO)
        check_independently(r)
        assert r.gamma <= budget * (1 + 1e-9)


def test_cli_output_certifies_independently(capsys, tmp_path):
    out = tmp_path / "run"
    rc = main(["tune", "--from", "paper24", "--eps", str(EPS), "--rho", str(RHO), "--steps", "3",
               "--roads", "paper", "--duration", "0.2", "--objective", "rms", "--no-validate",
               "--no-progress", "--out", str(out), "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    keys = {"certified", "gamma", "K1", "K2", "from", "eps", "rho", "gamma_budget", "gamma_start",
            "objective", "scenarios", "steps", "accepted", "rejected", "retracted", "steps_run",
            "start_loss", "best_loss", "grad_time_s", "step_time_s", "reason", "train_scenarios", "out",
            "certificate_scope", "before", "after", "wall_s"}  # docs/cli.md (validation: not with --no-validate)
    assert keys <= set(d), keys - set(d)
    assert d["accepted"] + d["rejected"] + d["retracted"] == d["steps_run"] == 3
    assert d["certified"] is True
    K = load_gains(str(out / "gains.json"))
    np.testing.assert_array_equal(K, np.array([d["K1"], d["K2"]]))
    # Independent of the tuner and of certify's own verifier: Schur form of (19), (23) from
    # the suite's code, and python-control's frequency response for the H∞ bound.
    r = certify(K[0], K[1], EPS, RHO)
    check_independently(r)
    assert r.gamma == pytest.approx(d["gamma"], rel=1e-6)
    assert d["after"]["rms_accel"] < d["before"]["rms_accel"]  # road (25), 5 s
    assert (out / "loss.png").stat().st_size > 0


def test_uncertified_start_is_a_result(capsys, tmp_path):
    K = load_gains("paper24")
    K[:, 5] *= -1
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"K1": K[0].tolist(), "K2": K[1].tolist()}))
    rc = main(["tune", "--from", str(f), "--eps", str(EPS), "--rho", str(RHO), "--steps", "1",
               "--no-validate", "--no-progress", "--out", str(tmp_path / "o"), "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0 and d["certified"] is False and d["K1"] is None and d["reason"]
    assert not (tmp_path / "o" / "gains.json").exists()


@pytest.mark.parametrize("extra", [
    ["--eps", "1.5"], ["--rho", "abc"], ["--steps", "-1"], ["--steps", "2.5"],
    ["--roads", "iso-Z:1"], ["--roads", "paper,iso-B:x"], ["--roads", "iso-C:-1"], ["--gamma-budget", "0"],
    ["--from", "missing.json"], ["--from", "paper99"], ["--w-sat", "-1"], ["--duration", "nan"],
    ["--scenarios", "nope"], ["--objective", "speed"],
])
def test_bad_input_exit_2(capsys, tmp_path, extra):
    argv = {"--from": "paper24", "--eps": str(EPS), "--rho": str(RHO), "--steps": "1",
            "--out": str(tmp_path)}
    for k, v in zip(extra[::2], extra[1::2]):
        argv[k] = v
    assert main(["tune", *[x for kv in argv.items() for x in kv], "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxsusp: error:")


def test_out_that_is_a_file_is_refused_before_work(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("keep me")
    rc = main(["tune", "--from", "paper24", "--eps", str(EPS), "--rho", str(RHO), "--steps", "1",
               "--out", str(f), "--no-progress"])
    assert rc == 2 and f.read_text() == "keep me"


def test_nan_safe_gradient_at_zero_motion():
    """A road that does not move: a = 0 everywhere, sqrt at zero; gradients stay finite."""
    K0 = load_gains("paper24")
    r0 = certify(K0[0], K0[1], EPS, RHO)
    coords = Coords.at(r0.Q, r0.Y)
    flat = Road(amp=jnp.zeros(3), freq=jnp.ones(3), phase=jnp.zeros(3))
    sset = _set(["paper"], 0.05)
    obj = Objective(sset, coords, EPS, Weights())
    obj.groups = ((obj.groups[0][0], jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], flat)),)
    (loss, _), g = obj.value_and_grad(coords.normalise(r0.Q, r0.Y), 3)
    assert float(loss) == pytest.approx(1e-9)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(g))


def test_the_envelope_is_held_on_every_kept_step():
    """Tuning for ride on road (25) raises paper24's peak force (409 N → 655 N in one step
    here).  With a force limit 30 % above the start in the envelope, the loop must refuse the
    candidates that pass it and keep only points within it — checked by simulating every kept
    point again with the package's single-run simulator."""
    from jaxsusp.envelope import Envelope
    from jaxsusp.simulate import simulate

    p, K0 = plant_params(), load_gains("paper24")

    def peak_force(K):
        return float(simulate(p, FuzzyPDC(np.asarray(K), EPS), paper_road(), 0.3)[0].max_force)

    cap = 1.3 * peak_force(K0)
    common = dict(steps=3, lr=0.1, roads="paper", duration=0.3, objective="rms")
    free = tune(K0, TuneConfig(EPS, RHO, envelope=None, **common))
    assert max(peak_force(h["K"]) for h in free.history) > cap  # the limit would bind
    held = tune(K0, TuneConfig(EPS, RHO, envelope=Envelope(None, None, False, False, max_force=cap), **common))
    assert held.envelope_refused > 0
    assert all(peak_force(h["K"]) <= cap for h in held.history)
