"""LMI synthesis and certification, cross-checked without trusting the solver.

The independent checks here do not reuse :mod:`jaxsusp.verify`: (19) is checked in its
Schur-complement form (17) after the test's own diagonal congruence, (23) as
Y Q⁻¹ Yᵀ ≤ (u_lim/ε)²/ρ_p, and the H∞ norm by python-control's frequency response on a dense
grid.
"""

import control
import numpy as np
import pytest

from jaxsusp.controllers import PRESETS, load_gains
from jaxsusp.errors import InputError, SolverError
from jaxsusp.params import plant_params
from jaxsusp.lmi import LMIEngine, LMIPoint, Status
from jaxsusp.projection import Projector
from jaxsusp.synthesis import (CRITERIA, DEFAULT_SCALING, CertifyProblem, DesignProblem,
                               plant_data)

D = plant_data()
PAPER = (0.516, 3.98e-5)


@pytest.fixture(scope="module")
def dp():
    return DesignProblem()


@pytest.fixture(scope="module")
def paper_logdet(dp):
    """The default (logdet) design at the paper's point, solved once for the module."""
    return dp.design(*PAPER)


@pytest.fixture(scope="module")
def cp_():
    return CertifyProblem()


def schur17_max_eig(A, Q, Y, mu, gamma, eps):
    """Largest eigenvalue of S·Σ·S, Σ the Schur complement (17) of (19); S = diag(Σ_ii)^-1/2."""
    a, b = 0.5 * (1 + eps), (2 / (1 - eps)) ** 2
    B1, B2, C = D.B1, D.B2, D.C
    Sig = (A @ Q + Q @ A.T + a * (Y.T @ B2.T + B2 @ Y) + mu * B2 @ B2.T
           + Y.T @ Y / (b * mu) + Q @ C.T @ C @ Q + B1 @ B1.T / gamma**2)
    s = 1 / np.sqrt(np.abs(np.diag(Sig)))
    return np.linalg.eigvalsh(s[:, None] * Sig * s[None, :]).max()


def dense_hinf(Acl):
    w = np.logspace(-3, 5, 40000)
    sys = control.ss(Acl, D.B1, D.C, 0)
    return np.abs(sys(1j * w)).ravel().max()


def check_independently(r):
    """Assert r's certificate and gains hold up without the package's own verifier."""
    assert r.feasible and r.verified
    K = np.asarray(r.K)
    np.testing.assert_allclose(K @ r.Q, r.Y, rtol=1e-6, atol=1e-9 * np.abs(r.Y).max())
    assert np.linalg.eigvalsh(r.Q / np.sqrt(np.outer(np.diag(r.Q), np.diag(r.Q)))).min() > 0
    for i, A in enumerate(D.A):
        Y = r.Y[i : i + 1]
        assert schur17_max_eig(A, r.Q, Y, r.mu, r.gamma, r.eps) < 0
        assert (Y @ np.linalg.solve(r.Q, Y.T)).item() <= (D.ulim / r.eps) ** 2 / r.rho * (1 + 1e-7)
        for k in (r.eps, 1.0):  # every saturation slope of the sector [ε, 1]
            Acl = A + k * D.B2 @ K[i : i + 1]
            assert np.linalg.eigvals(Acl).real.max() < 0
            assert dense_hinf(Acl) <= r.gamma * (1 + 1e-6)


def test_paper_infeasible_point_has_no_verified_design(dp):
    r = dp.design(0.5, 1e8)
    assert not r.feasible and not r.verified and r.K is None
    assert r.reason  # the solvers' answers are reported
    with pytest.raises(SolverError):
        r.gains_json()


def test_paper24_is_certified_at_its_design_point(cp_):
    K = load_gains("paper24")
    r = cp_.certify(K[0], K[1], *PAPER)
    check_independently(r)
    assert 11.6 < r.gamma < 12.2  # measured ≈ 11.9 when the project was specified
    np.testing.assert_array_equal(r.K, K)


def test_paper24_not_certified_below_its_gamma():
    """The certified γ is a real bound: with γ capped at 0.99·γ_certified a solver proves the
    fixed-gain LMIs infeasible (not a mere failure), nothing verifies, and the independent
    Schur-complement check of the certificate holds at γ but fails at 0.99·γ."""
    K = load_gains("paper24")
    E = LMIEngine(fixed_gains=True)
    free = E.solve(E.problem(), LMIPoint(*PAPER, K=K))
    assert free.status is Status.VERIFIED
    capped = E.solve(E.problem(gamma_cap=True), LMIPoint(*PAPER, K=K, gamma_cap=0.99 * free.gamma))
    assert capped.status is Status.INFEASIBLE  # a solver said so; SOLVER_FAILED would fail here
    assert not capped.verified and capped.status.value == "infeasible"
    for i, A in enumerate(D.A):
        Y = free.Y[i : i + 1]
        assert schur17_max_eig(A, free.Q, Y, free.mu, free.gamma, PAPER[0]) < 0
    worst = max(schur17_max_eig(A, free.Q, free.Y[i : i + 1], free.mu, 0.99 * free.gamma, PAPER[0])
                for i, A in enumerate(D.A))
    assert worst > 0
    # A huge ρ_p (a tiny voltage allowance in (23)) is not certified either.
    assert not CertifyProblem().certify(K[0], K[1], 0.516, 1.0).feasible


@pytest.mark.parametrize("eps,rho", [PAPER, (0.9, 1e-5), (0.3, 1e-3)])
def test_designs_verified_independently(dp, eps, rho):
    r = dp.design(eps, rho)
    check_independently(r)
    assert r.criterion == "logdet"
    assert r.gamma <= (1 + r.delta) * r.gamma_star * (1 + 1e-6)
    assert 11.4 < r.gamma_star < 12.0


def test_min_gamma_point_verified(dp):
    r = dp.design(0.1, 1e-5, criterion="min_gamma")
    check_independently(r)
    assert r.gamma == r.gamma_star


def test_scaling_invariance():
    """The same γ* from two state scalings (the margins are fixed in original coordinates)."""
    other = DEFAULT_SCALING * np.array([3, 3, 0.3, 3, 0.3, 3])
    g1 = DesignProblem().design(*PAPER, criterion="min_gamma").gamma_star
    g2 = DesignProblem(scaling=other).design(*PAPER, criterion="min_gamma").gamma_star
    assert g1 == pytest.approx(g2, rel=1e-3)


def test_problems_are_dpp(dp, cp_):
    assert dp.stage1.is_dcp(dpp=True)
    assert all(dp.stage2(c).is_dcp(dpp=True) for c in CRITERIA)
    assert all(dp.stage2(c, ellipsoid=True).is_dcp(dpp=True) for c in CRITERIA)
    assert dp.engine.problem("min_gamma", ellipsoid=True).problem.is_dcp(dpp=True)
    assert cp_.problem.is_dcp(dpp=True)
    assert Projector().problem.is_dcp(dpp=True)


def parse_printout(text):
    """(γ, K (2, 6)) as printed by a DesignResult (6 significant digits)."""
    import re

    gamma = float(re.search(r"gamma = ([0-9.eE+-]+)", text).group(1))
    K = [[float(v) for v in re.search(rf"K{i} = \[([^\]]*)\]", text).group(1).split(",")] for i in (1, 2)]
    return gamma, np.array(K)


def test_result_prints_and_serialises(paper_logdet, tmp_path):
    """The printout's γ and gains are the design's (to the 6 digits printed), and they hold up:
    python-control's H∞ norm of every printed vertex closed loop is below the printed γ; the
    gains file round-trips to the same gains."""
    r = paper_logdet
    gamma, K = parse_printout(str(r))
    assert "margins" in str(r)
    np.testing.assert_allclose(K, r.K, rtol=5e-6)
    assert gamma == pytest.approx(r.gamma, rel=5e-6)
    for i, A in enumerate(D.A):
        for k in (r.eps, 1.0):
            assert dense_hinf(A + k * D.B2 @ K[i : i + 1]) <= gamma * (1 + 1e-5)
    f = tmp_path / "g.json"
    import json

    f.write_text(json.dumps(r.gains_json()))
    np.testing.assert_allclose(load_gains(str(f)), r.K, rtol=0, atol=0)


@pytest.mark.parametrize("criterion", ["h2", "effort", "margin", "weighted"])
def test_stage2_criteria_verified_independently(dp, paper_logdet, criterion):
    """Each non-default stage-2 criterion gives a design that the suite's own checks certify,
    within the budget γ ≤ (1+δ)γ*.  h2 and effort minimise C·Q·Cᵀ and max_i K_i·Q·K_iᵀ over the
    same feasible set as logdet, so their values (numpy, from the returned Q and K) are no
    larger than the logdet design's."""
    r = dp.design(*PAPER, criterion=criterion)
    check_independently(r)
    assert r.criterion == criterion
    assert r.gamma <= (1 + r.delta) * r.gamma_star * (1 + 1e-6)
    ref = paper_logdet
    if criterion == "h2":
        assert (D.C @ r.Q @ D.C.T).item() <= (D.C @ ref.Q @ D.C.T).item() * (1 + 1e-4)
    if criterion == "effort":
        def effort(x):
            return max((x.K[i] @ x.Q @ x.K[i]).item() for i in range(2))
        assert effort(r) <= effort(ref) * (1 + 1e-4)


def test_logdet_grows_along_travel_and_the_travel_bound_caps_it(dp):
    """Plain log det has no maximum: its answer's ellipsoid reaches metres of suspension
    travel.  logdet_travel caps the travel at the rattle space (ρ_p·Q₁₁ ≤ rattle², SI, checked
    on the returned Q) and is certified by the suite's own checks within the same γ budget."""
    eps, rho, delta = 0.13, 0.0908, 0.64
    plain = dp.design(eps, rho, delta=delta)
    capped = dp.design(eps, rho, criterion="logdet_travel", delta=delta)
    rattle = plant_params().rattle
    assert np.sqrt(rho * plain.Q[0, 0]) > 10 * rattle
    check_independently(capped)
    assert capped.criterion == "logdet_travel"
    assert capped.gamma <= (1 + delta) * capped.gamma_star * (1 + 1e-6)
    assert rho * capped.Q[0, 0] <= rattle**2 * (1 + 1e-6)
    assert rho * capped.Q[0, 0] >= 0.99 * rattle**2  # the bound is what stops log det


@pytest.mark.parametrize("eps,rho", [(0.0, 1e-5), (1.0, 1e-5), (-0.1, 1), (0.5, 0.0), (0.5, -1),
                                     (float("nan"), 1), (0.5, float("inf")), ("x", 1)])
def test_bad_eps_rho(dp, cp_, eps, rho):
    with pytest.raises(InputError):
        dp.design(eps, rho)
    with pytest.raises(InputError):
        cp_.certify(np.ones(6), np.ones(6), eps, rho)


def test_bad_options(dp, cp_):
    with pytest.raises(InputError):
        dp.design(*PAPER, criterion="nope")
    with pytest.raises(InputError):
        dp.design(*PAPER, delta=-1)
    with pytest.raises(InputError):
        dp.design(*PAPER, solver="mosek")
    with pytest.raises(InputError):
        cp_.certify(np.ones(5), np.ones(6), *PAPER)
    with pytest.raises(InputError):
        DesignProblem(scaling=[1, 1, 1, 1, 1, 0])


def test_default_design_rides_at_least_as_well_as_paper24(dp):
    """The design target on road (25) over 5 s: RMS ≤ paper24's 0.615 m/s²."""
    from jaxsusp.params import plant_params
    from jaxsusp.roads import paper_road
    from jaxsusp.simulate import simulate_batch

    r = dp.design(*PAPER)
    K = np.stack([r.K, load_gains("paper24")])
    m = simulate_batch(plant_params(), K, paper_road(), 5.0)
    assert bool(np.all(m.valid))
    assert m.rms_accel[0] <= m.rms_accel[1] <= 0.616
    assert PRESETS["paper24"]["eps"] == PAPER[0]
