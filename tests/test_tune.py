"""Certified gradient tuning (issue 6): loss vs the simulator, gradient vs finite differences,
no uncertified step accepted, the output certified by the synthesis module, CLI contract.

Short horizons (0.2–0.5 s) keep the whole file near a minute on two cores.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp.cli import main
from jaxsusp.controllers import FuzzyPDC, load_gains
from jaxsusp.params import plant_params
from jaxsusp.roads import iso8608_road, paper_road, stack_roads
from jaxsusp.simulate import run_fixed_step
from jaxsusp.synthesis import certify, plant_data
from jaxsusp.verify import verify_certificate
from search.tune import Coords, Objective, TuneConfig, Weights, accept, rollout_terms, tune

EPS, RHO = 0.516, 3.98e-5
#: Tight limits so that every penalty is active on a short horizon.
TIGHT = Weights(sat=3.0, force=2.0, defl=5.0, rattle=0.004, margin=0.9)


def _numpy_terms(p, K, road, n, w):
    """The four loss terms from the core simulator's recorded trajectory (independent path)."""
    _, tr = run_fixed_step(p, FuzzyPDC(jnp.asarray(K)), road, 1e-3, n, 3, True)
    s = tr.sample
    relu = lambda v: np.maximum(v, 0.0)  # noqa: E731
    return np.array([
        np.mean(np.asarray(s.accel) ** 2),
        np.mean((relu(np.abs(s.voltage) - (1 - w.margin) * p.ulim) / p.ulim) ** 2),
        np.mean((relu(np.abs(s.force) - (1 - w.margin) * p.force_region) / p.force_region) ** 2),
        np.mean((relu(np.abs(s.deflection) - (1 - w.margin) * w.rattle) / w.rattle) ** 2),
    ])


def test_checkpointed_rollout_matches_simulator():
    p, K = plant_params(), load_gains("paper24")
    road = iso8608_road("B", 20.0, 1)
    mine = rollout_terms(p, jnp.asarray(K), road, 1e-3, 400, 3, TIGHT, chunk=20)
    ref = _numpy_terms(p, K, road, 400, TIGHT)
    assert np.all(ref > 0)  # every term is exercised
    np.testing.assert_allclose(np.asarray(mine), ref, rtol=1e-10)


def test_gradient_matches_central_differences():
    """d loss along a random direction of the LMI variables vs central differences of a loss
    assembled from the core simulator (not the checkpointed rollout)."""
    p, K0 = plant_params(), load_gains("paper24")
    r0 = certify(K0[0], K0[1], EPS, RHO)
    coords = Coords.at(r0.Q, r0.Y)
    X = coords.normalise(r0.Q, r0.Y)
    roads = [paper_road(), iso8608_road("B", 20.0, 1)]
    obj = Objective(p, stack_roads(roads), coords, 0.3, 1e-3, TIGHT, chunk=15)
    (_, _), g = obj.value_and_grad(X, 3)
    rng = np.random.default_rng(0)
    V = {"Q": rng.standard_normal((6, 6)), "Y": rng.standard_normal((2, 6))}
    V["Q"] = 0.5 * (V["Q"] + V["Q"].T)
    directional = sum(float(np.sum(np.asarray(g[k]) * V[k])) for k in X)

    def f(t):
        Xt = {k: np.asarray(X[k]) + t * V[k] for k in X}
        K = np.asarray(coords.gains(Xt))
        terms = np.array([_numpy_terms(p, K, r, 300, TIGHT) for r in roads])
        w = np.array([TIGHT.sat, TIGHT.force, TIGHT.defl])
        return float(np.mean(np.sqrt(terms[:, 0]) + terms[:, 1:] @ w))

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
    """A 'projection' that does nothing: the raw Adam target, as a certificate."""
    Q = np.asarray(X["Q"]) * np.outer(coords.s, coords.s)
    Y = np.asarray(X["Y"]) * coords.c_y * coords.s[None, :]
    return 0.5 * (Q + Q.T), Y, 1.0, 1.0


def test_uncertified_steps_are_never_accepted():
    """Without projection and with a huge step most targets do not certify: every point the
    loop kept must still pass the synthesis' certify, and some steps must have been refused."""
    p = plant_params()
    cfg = TuneConfig(EPS, RHO, steps=4, lr=3.0, roads="paper", duration=0.2, max_halvings=1)
    res = tune(load_gains("paper24"), cfg, project=_noop_project)
    assert res.rejected > 0
    for h in res.history:
        K = np.asarray(h["K"])
        r = certify(K[0], K[1], EPS, RHO, p=p)
        assert r.feasible and r.gamma == pytest.approx(h["gamma"], rel=1e-6)


def test_gamma_budget_respected_and_output_certified():
    budget = 12.2
    cfg = TuneConfig(EPS, RHO, steps=3, roads="paper", duration=0.2, gamma_budget=budget)
    res = tune(load_gains("paper24"), cfg)
    assert res.certified and res.accepted > 0
    assert res.best_loss < res.start_loss
    for h in res.history:
        K = np.asarray(h["K"])
        r = certify(K[0], K[1], EPS, RHO)
        assert r.feasible and r.gamma <= budget * (1 + 1e-9)


def test_cli_output_certifies_independently(capsys, tmp_path):
    out = tmp_path / "run"
    rc = main(["tune", "--from", "paper24", "--eps", str(EPS), "--rho", str(RHO), "--steps", "3",
               "--roads", "paper", "--duration", "0.2", "--no-validate", "--no-progress",
               "--out", str(out), "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"K1", "K2", "certified", "gamma", "before", "after"} <= set(d)
    assert d["certified"] is True
    K = load_gains(str(out / "gains.json"))
    np.testing.assert_array_equal(K, np.array([d["K1"], d["K2"]]))
    r = certify(K[0], K[1], EPS, RHO)  # the synthesis module, not the tuner
    assert r.feasible and r.gamma == pytest.approx(d["gamma"], rel=1e-6)
    dd = plant_data()
    v = verify_certificate(dd.A, dd.B1, dd.B2, dd.C, dd.ulim, r.Q, r.Y, r.mu, r.gamma, EPS, RHO)
    assert v.ok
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
    ["--roads", "iso-Z:1"], ["--roads", "paper,iso-B:x"], ["--gamma-budget", "0"],
    ["--from", "missing.json"], ["--from", "paper99"], ["--w-sat", "-1"], ["--duration", "nan"],
])
def test_bad_input_exit_2(capsys, tmp_path, extra):
    argv = {"--from": "paper24", "--eps": str(EPS), "--rho": str(RHO), "--steps": "1",
            "--out": str(tmp_path)}
    for k, v in zip(extra[::2], extra[1::2]):
        argv[k] = v
    assert main(["tune", *[x for kv in argv.items() for x in kv], "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxsusp: error:")


def test_nan_safe_gradient_at_zero_motion():
    """A road that does not move: a = 0 everywhere, sqrt at zero; gradients stay finite."""
    p, K0 = plant_params(), load_gains("paper24")
    r0 = certify(K0[0], K0[1], EPS, RHO)
    coords = Coords.at(r0.Q, r0.Y)
    flat = stack_roads([paper_road().__class__(amp=jnp.zeros(3), freq=jnp.ones(3),
                                               phase=jnp.zeros(3))])
    obj = Objective(p, flat, coords, 0.05, 1e-3, Weights())
    (loss, _), g = obj.value_and_grad(coords.normalise(r0.Q, r0.Y), 3)
    assert float(loss) == pytest.approx(1e-9)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(g))
