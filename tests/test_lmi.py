"""The LMI engine: fixed- and free-gain modes, the ellipsoid option, the verified-solve policy,
typed statuses, the backend interface and the tuning projection.

Independent checks here assemble their own matrices: (19) in its Schur-complement form (17)
after a diagonal congruence, (23) as Y Q⁻¹ Yᵀ ≤ (u_lim/ε)²/ρ_p, and the H∞ norm of the frozen
closed loops by python-control's frequency response on a dense grid.
"""

import json

import control
import numpy as np
import pytest

from jaxsusp import lmi
from jaxsusp.controllers import load_gains
from jaxsusp.lmi import (GAMMA_MARGIN, LMIEngine, LMIPoint, Status, certificate_scope,
                         plant_data)
from jaxsusp.lmi_backends import Answer, Attempt, TryOutcome
from jaxsusp.projection import Projector
from jaxsusp.synthesis import DesignProblem, certify

D = plant_data()
PAPER = (0.516, 3.98e-5)
F_REGION = 800.0  # [N]


def schur17_max_eig(A, Q, Y, mu, gamma, eps):
    """Largest eigenvalue of S·Σ·S, Σ the Schur complement (17) of (19); S = diag(Σ_ii)^-1/2."""
    a, b = 0.5 * (1 + eps), (2 / (1 - eps)) ** 2
    Sig = (A @ Q + Q @ A.T + a * (Y.T @ D.B2.T + D.B2 @ Y) + mu * D.B2 @ D.B2.T
           + Y.T @ Y / (b * mu) + Q @ D.C.T @ D.C @ Q + D.B1 @ D.B1.T / gamma**2)
    s = 1 / np.sqrt(np.abs(np.diag(Sig)))
    return np.linalg.eigvalsh(s[:, None] * Sig * s[None, :]).max()


def q_min_eig(Q):
    return np.linalg.eigvalsh(Q / np.sqrt(np.outer(np.diag(Q), np.diag(Q)))).min()


def dense_hinf(Acl):
    sys_ = control.ss(Acl, D.B1, D.C, 0)
    return np.abs(sys_(1j * np.logspace(-3, 5, 40000))).ravel().max()


def holds(Q, K, mu, gamma, eps, rho, hinf=True) -> bool:
    """(19), (23), Q ≻ 0 with Y = K·Q, and stable frozen loops with H∞ ≤ γ, by the test's own
    assembly (no jaxsusp.verify)."""
    K = np.asarray(K).reshape(2, 6)
    ok = q_min_eig(Q) > 0 and mu > 0
    for i, A in enumerate(D.A):
        Y = K[i : i + 1] @ Q
        ok &= schur17_max_eig(A, Q, Y, mu, gamma, eps) < 0
        ok &= (Y @ np.linalg.solve(Q, Y.T)).item() <= (D.ulim / eps) ** 2 / rho * (1 + 1e-7)
        for k in (eps, 1.0):
            Acl = A + k * D.B2 @ K[i : i + 1]
            ok &= np.linalg.eigvals(Acl).real.max() < 0
            if hinf and ok:
                ok &= dense_hinf(Acl) <= gamma * (1 + 1e-6)
    return bool(ok)


def test_fixed_gain_engine_certifies_paper24():
    K = load_gains("paper24")
    E = LMIEngine(fixed_gains=True)
    s = E.solve(E.problem(), LMIPoint(*PAPER, K=K))
    assert s.status is Status.VERIFIED and s.verified
    assert 11.6 < s.gamma < 12.2
    assert s.gamma == s.gamma_solver * (1 + GAMMA_MARGIN) == s.verification.gamma
    np.testing.assert_array_equal(s.K, K)
    np.testing.assert_array_equal(s.Y, K @ s.Q)  # the certificate is about the given gains
    assert holds(s.Q, K, s.mu, s.gamma, *PAPER)


def test_ellipsoid_in_region_design_and_scope():
    """At (0.1, 1e-5) the default design's invariant ellipsoid reaches |F_a| ≈ 1.28 kN, outside
    the ±800 N T-S region; the option keeps it inside and still verifies."""
    dp = DesignProblem()
    free = dp.design(0.1, 1e-5)
    inside = dp.design(0.1, 1e-5, ellipsoid_in_region=True)
    for r in (free, inside):
        assert r.verified and holds(r.Q, r.K, r.mu, r.gamma, r.eps, r.rho)
        sc = r.as_dict()
        assert sc["guaranteed_road_energy"] == pytest.approx(r.rho / r.gamma**2, rel=1e-12)
        assert sc["ellipsoid_q55"] == pytest.approx(r.rho * r.Q[4, 4], rel=1e-12)
        assert sc["ellipsoid_in_ts_region"] == (r.rho * r.Q[4, 4] <= F_REGION**2)
    assert free.rho * free.Q[4, 4] > F_REGION**2 and not free.scope["ellipsoid_in_ts_region"]
    assert inside.rho * inside.Q[4, 4] <= F_REGION**2 and inside.ellipsoid_in_region
    assert inside.gamma <= (1 + inside.delta) * inside.gamma_star * (1 + 1e-6)
    # |F_a| ≤ √(ρ_p Q₅₅) on the ellipsoid: the support function of {xᵀQ⁻¹x ≤ ρ_p} along e5.
    e5 = np.eye(6)[4]
    assert np.sqrt(inside.rho * e5 @ inside.Q @ e5) <= F_REGION


def test_scope_of_the_default_design_matches_its_certificate():
    r = DesignProblem().design(*PAPER)
    sc = certificate_scope(r.Q, r.gamma, r.rho, F_REGION)
    assert r.scope == sc
    assert sc["guaranteed_road_energy"] == pytest.approx(2.46e-7, rel=0.02)  # ρ_p/γ² ≈ 2.5e-7
    assert sc["ellipsoid_in_ts_region"] is True  # 338 N at the paper's point


def test_verification_uses_the_shipped_gains(monkeypatch):
    """The engine verifies Y = K·Q from the K it ships: that K perturbed beyond rounding (1e-4
    relative) fails the check; and with the shipped K perturbed inside the engine, the point
    verified before is refused, and whatever is then accepted holds for the perturbed K."""
    pt, E = LMIPoint(*PAPER), LMIEngine()
    seen = []
    real_verify = lmi.verify_gains

    def spy(*args, **kw):
        seen.append(np.array(args[6]))  # the K argument
        return real_verify(*args, **kw)

    monkeypatch.setattr(lmi, "verify_gains", spy)
    good = E.solve(E.problem(), pt)
    assert good.verified and not good.notes and holds(good.Q, good.K, good.mu, good.gamma, *PAPER)
    np.testing.assert_array_equal(seen[-1], good.K)
    np.testing.assert_array_equal(good.Y, good.K @ good.Q)

    K_bad = good.K * (1 + 1e-4)
    assert E.verify(good.Q, good.K, good.mu, good.gamma, *PAPER).ok
    assert not E.verify(good.Q, K_bad, good.mu, good.gamma, *PAPER).ok
    assert not holds(good.Q, K_bad, good.mu, good.gamma, *PAPER, hinf=False)

    real_candidates = LMIEngine._candidates

    def perturbed(self, points, values):
        out = real_candidates(self, points, values)
        for c in out:
            c["K"] = c["K"] * (1 + 1e-4)
        return out

    monkeypatch.setattr(LMIEngine, "_candidates", perturbed)
    bad = E.solve(E.problem(), pt)
    assert len(bad.notes) >= 1  # the first rung's point, verified above, is now refused
    if bad.verified:  # a later rung's point may leave room for the perturbation
        assert holds(bad.Q, bad.K, bad.mu, bad.gamma, *PAPER)
        np.testing.assert_array_equal(seen[-1], bad.K)


def test_status_of_the_papers_infeasible_point():
    """(0.5, 1e8), reported infeasible by the paper: no verified design, a typed status that
    serialises as its value, and the answer SCS did return is no certificate (Q indefinite)."""
    r = DesignProblem().design(0.5, 1e8)
    assert r.outcome is Status.UNVERIFIED and isinstance(r.outcome, str)
    assert not r.feasible and not r.verified and r.K is None
    d = json.loads(json.dumps(r.as_dict()))
    assert d["status"] == "unverified" == r.status and d["feasible"] is False
    assert d["guaranteed_road_energy"] is None and d["ellipsoid_in_ts_region"] is None
    assert r.Q is not None and q_min_eig(r.Q) < 0
    assert {s.value for s in Status} == {"verified", "infeasible", "unverified", "solver_failed"}


class FakeBackend:
    """A backend that answers every assignment with one canned outcome, and records calls."""

    name = "fake"

    def __init__(self, outcome, values=None):
        self.outcome, self.values, self.calls = outcome, values, []

    def attempts(self, solver):
        return [Attempt("A"), Attempt("B")]

    def solve(self, problem, assignments, attempt, read):
        self.calls.append((attempt.solver, len(assignments)))
        vals = None if self.values is None else tuple(self.values(v) for v in read)
        return [Answer(self.outcome, "optimal" if vals else "whatever", vals)
                for _ in assignments]


@pytest.mark.parametrize("outcome,expected", [(TryOutcome.INFEASIBLE, Status.INFEASIBLE),
                                              (TryOutcome.FAILED, Status.SOLVER_FAILED)])
def test_backend_statuses_map_to_typed_results(outcome, expected):
    fake = FakeBackend(outcome)
    E = LMIEngine(backend=fake)
    pts = [LMIPoint(0.3, 1e-5), LMIPoint(0.5, 1e-4), LMIPoint(0.7, 1e-3)]
    sols = E.solve_many(E.problem(), pts)
    assert [s.status for s in sols] == [expected] * 3
    assert fake.calls == [("A", 3), ("B", 3)]  # every open point in one call per rung


def test_a_lying_backend_is_never_trusted():
    """'optimal' with a point that is no certificate (Q = I, Y = 0, γ = 1): never VERIFIED."""
    rng = np.random.default_rng(0)
    fake = FakeBackend(TryOutcome.SOLVED,
                       lambda v: np.eye(6) if v.shape == (6, 6) else
                       (1.0 if v.shape == () else rng.standard_normal(v.shape)))
    E = LMIEngine(backend=fake)
    s = E.solve(E.problem(), LMIPoint(*PAPER))
    assert s.status is Status.UNVERIFIED and s.verification is not None
    assert not holds(s.Q, s.K, s.mu, s.gamma, *PAPER, hinf=False)


def test_projection_is_verified_and_nearest():
    """Projections of two perturbed targets: each certificate holds by the test's own check,
    within the γ budget, and each is at least as near its own target (in the weighted metric)
    as the other feasible point is."""
    K = load_gains("paper24")
    r = certify(K[0], K[1], *PAPER)
    s = np.sqrt(np.diag(r.Q))
    c_y = float(np.sqrt(np.mean((r.Y / s[None, :]) ** 2)))
    rng = np.random.default_rng(3)
    P, budget = Projector(None, s), 12.2
    mq, my = rng.uniform(0.5, 2, (6, 6)), rng.uniform(0.5, 2, (2, 6))
    mq = 0.5 * (mq + mq.T)
    targets, outs = [], []
    for _ in range(2):
        Qh = r.Q / np.outer(s, s) + 0.03 * rng.standard_normal((6, 6))
        targets.append((0.5 * (Qh + Qh.T), r.Y / (c_y * s) + 0.03 * rng.standard_normal((2, 6))))
        out = P(*targets[-1], s, c_y, *PAPER, budget, mq, my)
        assert out is not None
        Q, Y, mu, gamma = out
        K_out = np.linalg.solve(Q, Y.T).T
        assert gamma <= budget * (1 + 2e-6) and holds(Q, K_out, mu, gamma, *PAPER)
        outs.append((Q / np.outer(s, s), Y / (c_y * s)))

    def dist(X, t):
        return (np.sum((np.sqrt(mq) * (X[0] - t[0])) ** 2)
                + np.sum((np.sqrt(my) * (X[1] - t[1])) ** 2))

    for i in range(2):
        assert dist(outs[i], targets[i]) <= dist(outs[1 - i], targets[i]) * (1 + 1e-6)


# ---------------------------------------------------------------------------------------------
# The H∞ sweep in modal form against the direct solves and python-control


@pytest.fixture(scope="module")
def real_designs():
    """Verified designs at four points: stage 1 alone and the default two stages (Clarabel)."""
    dp = DesignProblem()
    pts = [PAPER, (0.9, 1e-5), (0.1, 1e-6), (0.3, 1e-4)]
    out = [dp.design(e, r, c) for e, r in pts for c in ("min_gamma", "logdet")]
    assert all(r.verified for r in out)
    return out


def _loops(rs):
    from jaxsusp.verify import _frozen_stack

    return _frozen_stack(D.A, D.B2, np.array([r.K for r in rs]), np.array([r.eps for r in rs]))


def test_modal_sweep_equals_direct_solves_and_python_control(real_designs):
    """On real designs' frozen loops (κ(V) up to ~1e7) the modal sweep gives the direct
    solves' norms to 1e-12 and python-control's dense-grid peak to 1e-6 (both lower bounds)."""
    from jaxsusp.verify import hinf_norms, hinf_norms_direct

    A = _loops(real_designs)
    fast, direct = hinf_norms(A, D.B1, D.C), hinf_norms_direct(A, D.B1, D.C)
    np.testing.assert_allclose(fast, direct, rtol=1e-12)
    for j in (0, 3, 7):
        for i in (0, 5):
            ref = dense_hinf(A[j, i])
            assert fast[j, i] >= ref * (1 - 1e-6)  # the zoomed sweep is at least as high
            assert fast[j, i] <= ref * (1 + 1e-4)  # and a sample of the same curve
    one = hinf_norms(A[2:3], D.B1, D.C)  # a stack's norms do not depend on the others
    np.testing.assert_array_equal(one[0], fast[2])


def test_modal_sweep_falls_back_where_it_would_be_inaccurate():
    """A nearly defective loop (κ(V) ~ 1e12: modal residues ±1e6 that cancel) and an unstable
    one among well-conditioned ones: the first is swept by direct solves (the same value as
    hinf_norms_direct and python-control), the second is inf, the others are unchanged."""
    from jaxsusp.verify import MODAL_MAX_COND, hinf_norms, hinf_norms_direct

    rng = np.random.default_rng(1)
    good = -np.diag([1.0, 3.0, 10.0, 30.0, 100.0, 300.0]) + 0.1 * rng.standard_normal((6, 6))
    bad = -np.eye(6) * 20.0 + np.diag(np.full(5, 50.0), 1)
    bad[1, 1] -= 1e-8  # distinct eigenvalues, nearly parallel eigenvectors
    assert np.linalg.cond(np.linalg.eig(bad)[1]) > MODAL_MAX_COND
    unstable = good + 400.0 * np.eye(6)
    A = np.stack([good, bad, unstable])[:, None]
    B, C = np.ones((6, 1)), np.ones((1, 6))
    fast, direct = hinf_norms(A, B, C), hinf_norms_direct(A, B, C)
    np.testing.assert_allclose(fast[:2], direct[:2], rtol=1e-12)
    assert np.isinf(fast[2, 0]) and np.isinf(direct[2, 0])
    ref = np.abs(control.ss(bad, B, C, 0)(1j * np.logspace(-3, 5, 40000))).max()
    assert abs(fast[1, 0] - ref) <= 1e-4 * ref
    np.testing.assert_array_equal(hinf_norms(A[:1], B, C)[0], fast[0])


def test_stacked_verification_agrees_with_the_direct_sweep_on_good_and_broken(real_designs,
                                                                              monkeypatch):
    """verify_gains_many with the modal sweep gives the same verdicts and values as with the
    direct sweep (the previous implementation), on real designs and on broken copies of them:
    gains off by 1e-4, γ below the loops' swept norm, a NaN Q, an indefinite Q."""
    from jaxsusp import verify

    rs = real_designs
    Q = np.array([r.Q for r in rs])
    K = np.array([r.K for r in rs])
    mu, g = np.array([r.mu for r in rs]), np.array([r.gamma for r in rs])
    e, rho = np.array([r.eps for r in rs]), np.array([r.rho for r in rs])
    Qb, Kb, gb = Q.copy(), K.copy(), g.copy()
    Kb[0] *= 1 + 1e-4
    gb[1] = 0.99 * verify.hinf_norms(_loops(rs[1:2]), D.B1, D.C).max()
    Qb[2, 0, 0] = np.nan
    Qb[3] = -Qb[3]
    args = (np.concatenate([Q, Qb]), np.concatenate([K, Kb]), np.concatenate([mu, mu]),
            np.concatenate([g, gb]), np.concatenate([e, e]), np.concatenate([rho, rho]))
    fast = verify.verify_gains_many(D.A, D.B1, D.B2, D.C, D.ulim, *args)
    monkeypatch.setattr(verify, "hinf_norms", verify.hinf_norms_direct)
    slow = verify.verify_gains_many(D.A, D.B1, D.B2, D.C, D.ulim, *args)
    assert [v.ok for v in fast] == [v.ok for v in slow] == [True] * 8 + [False] * 4 + [True] * 4
    for a, b in zip(fast, slow):
        assert a.reason == b.reason
        np.testing.assert_allclose([a.hinf, a.margin19, a.max_real_eig],
                                   [b.hinf, b.margin19, b.max_real_eig], rtol=1e-12)
    assert "LMI (19)" in fast[9].reason  # γ below the norm: (19) cannot hold either


def test_modal_sweep_of_a_defective_loop():
    """A Jordan block (singular eigenvector matrix) is swept by direct solves, not refused."""
    from jaxsusp.verify import hinf_norms, hinf_norms_direct

    J = -5.0 * np.eye(6) + np.diag(np.ones(5), 1)
    B, C = np.ones((6, 1)), np.ones((1, 6))
    np.testing.assert_allclose(hinf_norms(J[None, None], B, C),
                               hinf_norms_direct(J[None, None], B, C), rtol=1e-12)


def _two_near_equal_resonances(trial: int = 1890, seed: int = 11):
    """A stable loop with two resonances of almost equal height, one of them a nearly defective
    pair (κ(V) ~ 1e8, near MODAL_MAX_COND), mixed by a random similarity: the case where the
    modal values err at the true peak while agreeing with a direct solve at the lower one."""
    from jaxsusp.verify import hinf_norms_direct

    rng = np.random.default_rng(seed)
    for t in range(trial + 1):
        a1, w1 = 10 ** rng.uniform(-3, -1.5), 10 ** rng.uniform(0, 2)
        dl, c = 10 ** rng.uniform(-8, -5), 10 ** rng.uniform(0, 3)
        a2, f2 = 10 ** rng.uniform(-3, -1.5), 10 ** rng.uniform(0.3, 1)
        B, C = rng.normal(size=(6, 1)), rng.normal(size=(1, 6))
        x, S = 10 ** rng.uniform(-7, -3), np.eye(6) + 0.3 * rng.normal(size=(6, 6))
    blk = lambda a, w: np.array([[-a, w], [-w, -a]])  # noqa: E731
    A = np.zeros((6, 6))
    A[:2, :2], A[2:4, 2:4], A[:2, 2:4], A[4:, 4:] = blk(a1, w1), blk(a1 + dl, w1), c * np.eye(2), blk(a2, w1 * f2)
    B1, B2 = B.copy(), B.copy()
    B1[4:], B2[:4] = 0, 0
    p1, p2 = (hinf_norms_direct(A[None, None], b, C)[0, 0] for b in (B1, B2))
    B2 *= (1 - x) * p1 / p2  # the second resonance just below the first
    Si = np.linalg.inv(S)
    return S @ A @ Si, S @ (B1 + B2), C @ Si


def test_modal_sweep_rechecks_every_zoomed_peak(monkeypatch):
    """Found in review: checked at its own argmax only, the modal sweep returned 4.2e-6 below
    the direct sweep on this loop (more than HINF_RTOL), which could accept a design the
    direct sweep rejects.  Re-checked at each zoom's peak, it agrees to 1e-8.

    κ(V) of the nearly defective pair moves with LAPACK's rounding (9.2e7 when the loop was
    found, 1.7e8 with numpy 2.4.6, above MODAL_MAX_COND, which then swept it directly), so
    the bound is set above this loop's κ(V): the modal path is the one under test."""
    from jaxsusp import verify
    from jaxsusp.verify import HINF_RTOL, hinf_norms, hinf_norms_direct

    A, B, C = _two_near_equal_resonances()
    lam, V = np.linalg.eig(A)
    kappa = np.linalg.cond(V)
    assert lam.real.max() < 0 and 1e7 < kappa < 1e10
    monkeypatch.setattr(verify, "MODAL_MAX_COND", 2.0 * kappa)
    direct = hinf_norms_direct(A[None, None], B, C)[0, 0]
    # the modal sweep alone (its own grid and zooms, no direct re-check) errs here
    w, size = verify._grids(lam[None], 400, 1e-2, 1e5)
    r = (C @ V)[0] * np.linalg.solve(V, B.astype(complex))[:, 0]
    alone = verify._sweep(lambda ww: verify._gain_modal(lam[None], r[None], ww), w, size)[0][0]
    assert abs(alone - direct) > HINF_RTOL * direct
    modal = hinf_norms(A[None, None], B, C)[0, 0]
    assert abs(modal - direct) <= 1e-8 * direct < HINF_RTOL * direct