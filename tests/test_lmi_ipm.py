"""The batched JAX backend: read-back of the formulations, answers against Clarabel, checks.

Every JAX answer here is judged by an independent computation: the eigenvalues of the
assembled (19) and (23) matrices (numpy, original coordinates, Jacobi-equilibrated as in
:mod:`jaxsusp.verify`), and Clarabel's optimum of the same compiled problem.  One batch size (8) is used
throughout so that each formulation compiles once.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from jaxsusp.lmi import LMIEngine, LMIPoint, Status
from jaxsusp.lmi_affine import Unsupported, extract
from jaxsusp.lmi_ipm import INFEASIBLE, OPTIMAL
from jaxsusp.verify import definiteness_margin, lmi19, lmi23, verify_gains, verify_gains_many

PAPER = (0.516, 3.98e-5)
POINTS = [PAPER, (0.9, 1e-5), (0.1, 1e-5), (0.5, 1e-3), (0.3, 1e-4), (0.7, 3e-5),
          (0.2, 2e-4), (0.6, 1e-5)]


@pytest.fixture(scope="module")
def engines():
    return LMIEngine(backend="jax"), LMIEngine()


@pytest.fixture(scope="module")
def stage1(engines):
    J, C = engines
    f = J.problem()
    S = J.backend.batched(f.problem)
    ph = np.array([S.sdp.phat(J.assign(f, LMIPoint(*p))) for p in POINTS])
    return f, S, ph, S.solve(ph)


def test_extraction_reproduces_cvxpy_at_random_points(engines):
    """The bilinear tensors give each block's value as cvxpy evaluates it, at fresh points."""
    J, _ = engines
    f = J.problem()
    sdp = extract(f.problem)
    rng = np.random.default_rng(3)
    for _ in range(3):
        pt = LMIPoint(rng.uniform(0.1, 0.9), 10 ** rng.uniform(-6, -3))
        a = J.assign(f, pt)
        for par, v in a.items():
            par.value = v
        x = rng.normal(size=sdp.n)
        x[sdp.vars[J.mu].offset] = abs(x[sdp.vars[J.mu].offset])
        x[sdp.vars[J.g].offset] = abs(x[sdp.vars[J.g].offset])
        for v in f.problem.variables():
            v.value = sdp.values(x, [v])[0]
        ph, xh = sdp.phat(a), np.concatenate([[1.0], x])
        psd = [c for c in f.problem.constraints if isinstance(c, cp.constraints.PSD)]
        model = [M for s, C in sdp.groups.items() if s > 1
                 for M in np.einsum("j,i,kjiab->kab", ph, xh, C)]
        direct = sorted((c.args[0].value for c in psd), key=lambda M: M.shape[0])
        model = sorted(model, key=lambda M: M.shape[0])
        for D, M in zip(direct, model):
            np.testing.assert_allclose(M, D, rtol=1e-10, atol=1e-10 * np.abs(D).max())


def _same_tensors(a, b):
    return (a.n == b.n and a.sizes == b.sizes and a.sign == b.sign and sorted(a.groups) == sorted(b.groups)
            and all(np.array_equal(a.groups[s], b.groups[s]) for s in a.groups) and np.array_equal(a.c, b.c)
            and ((a.G is None and b.G is None) or np.array_equal(a.G, b.G)))


def test_a_kept_extraction_is_read_back_for_a_new_problem_and_checked(tmp_path, monkeypatch):
    """With a cache folder the tensors are written once and read back for the same
    formulation built again (no (P+1)(n+1) evaluations), bound to the new problem's
    parameters and variables; another plant's problem gets its own file; a damaged file, or
    another problem's tensors under this one's name, is extracted again."""
    import jaxsusp.lmi_affine as la
    from jaxsusp.params import plant_params

    fresh = extract(LMIEngine().problem().problem)  # no cache: the reference
    first = extract(LMIEngine().problem().problem, cache=tmp_path)
    files = sorted(tmp_path.glob("lmi-*.npz"))
    assert len(files) == 1 and _same_tensors(first, fresh)

    def no_extraction(self):
        raise AssertionError("extracted again")

    f2 = LMIEngine().problem()
    with monkeypatch.context() as m:
        m.setattr(la._Model, "tensors", no_extraction)
        again = extract(f2.problem, cache=tmp_path)
    assert _same_tensors(again, fresh)
    assert again.params == tuple(f2.problem.parameters()) and set(again.vars) == set(f2.problem.variables())
    # read back, it still reproduces cvxpy away from the point it was checked at
    rng = np.random.default_rng(11)
    p, x = rng.uniform(0.5, 2.0, sum(again.sizes)), rng.uniform(0.5, 2.0, again.n)
    for par, v in zip(again.params, np.split(p, np.cumsum(again.sizes)[:-1])):
        par.value = v.reshape(par.shape)
    for v in f2.problem.variables():
        v.value = again.values(x, [v])[0]
    ph, xh = np.concatenate([[1.0], p]), np.concatenate([[1.0], x])
    psd = sorted((c.args[0].value for c in f2.problem.constraints if isinstance(c, cp.constraints.PSD)),
                 key=lambda M: M.shape[0])
    model = sorted((M for s, C in again.groups.items() if s > 1 for M in np.einsum("j,i,kjiab->kab", ph, xh, C)),
                   key=lambda M: M.shape[0])
    for D, M in zip(psd, model):
        np.testing.assert_allclose(M, D, rtol=1e-10, atol=1e-10 * np.abs(D).max())

    laden = extract(LMIEngine(plant_params({"ms": 370.0})).problem().problem, cache=tmp_path)
    assert len(list(tmp_path.glob("lmi-*.npz"))) == 2 and not _same_tensors(laden, fresh)
    other = next(f for f in tmp_path.glob("lmi-*.npz") if f != files[0])
    files[0].write_bytes(other.read_bytes())  # another problem's tensors under this one's name
    assert _same_tensors(extract(LMIEngine().problem().problem, cache=tmp_path), fresh)
    files[0].write_bytes(b"not an npz")
    assert _same_tensors(extract(LMIEngine().problem().problem, cache=tmp_path), fresh)
    with monkeypatch.context() as m:  # ... and rewritten: read back again
        m.setattr(la._Model, "tensors", no_extraction)
        assert _same_tensors(extract(LMIEngine().problem().problem, cache=tmp_path), fresh)


def test_extraction_refuses_an_equality():
    x = cp.Variable(2)
    prob = cp.Problem(cp.Minimize(cp.sum(x)), [x[0] == 1, x >= 0])
    with pytest.raises(Unsupported):
        extract(prob)


def test_stage1_matches_clarabel_and_is_feasible_by_eigenvalues(engines, stage1):
    """γ* within 1e-3 of Clarabel's where both answer, and every JAX answer strictly inside
    (19) and (23) by the eigenvalues of the matrices assembled in original coordinates."""
    J, C = engines
    f, S, _, res = stage1
    ok = res.status == OPTIMAL
    assert ok.sum() >= len(POINTS) // 2, res.status
    for j in np.flatnonzero(ok):
        Qt, mu, g, Y1, Y2 = S.sdp.values(res.x[j], [J.Q, J.mu, J.g] + J.Y)
        T = J.T
        Q = T[:, None] * Qt * T[None, :]
        Y = [Yi * T[None, :] for Yi in (Y1, Y2)]
        e, r = POINTS[j]
        d = J.data
        for A, Yi in zip(d.A, Y):
            # Jacobi-equilibrated (a congruence: same inertia); raw SI entries span 1e-10…1e9
            assert definiteness_margin(lmi19(A, d.B1, d.B2, d.C, Q, Yi, mu, np.sqrt(g), e))[1] < 0
            assert definiteness_margin(lmi23(Q, Yi, e, r, d.ulim))[0] > -1e-9
        ref = C.solve(C.problem(), LMIPoint(e, r))
        assert ref.verified
        assert np.sqrt(g) == pytest.approx(ref.gamma_solver, rel=1e-3)


def test_solve_many_verifies_or_falls_back(engines):
    """Through the engine every point verifies (JAX, or Clarabel behind it), and each verdict
    is the independent check's on the shipped gains."""
    J, _ = engines
    sols = J.solve_many(J.problem(), [LMIPoint(*p) for p in POINTS])
    assert all(s.verified for s in sols)
    d = J.data
    for s in sols:
        v = verify_gains(d.A, d.B1, d.B2, d.C, d.ulim, s.Q, s.K, s.mu, s.gamma, s.eps, s.rho)
        assert v.ok and v.margin19 == s.verification.margin19


def test_stage2_logdet_verifies_and_reaches_at_least_clarabels_value(engines):
    """Stage 2 (max log det Q̃ under γ ≤ 1.1·γ*) by the JAX rung alone, from the stage-1
    points: every answer passes the independent check, and its log det Q̃ is no lower than
    that of Clarabel's answer to the same problem (same caps): a feasible point's value is a
    lower bound on the maximum.  (The maximum itself is not attained: log det Q̃ grows without
    bound along Q̃₀₀, and the JAX box |x_i| < 1e7 is what stops it; Clarabel stops earlier.)"""
    from jaxsusp.synthesis import CRITERIA

    J, C = engines
    s1 = J.solve_many(J.problem(), [LMIPoint(*p) for p in POINTS], solver="jax")
    assert all(s.verified for s in s1)
    pts = [LMIPoint(*p, gamma_cap=1.1 * s.gamma_solver) for p, s in zip(POINTS, s1)]
    s2 = J.solve_many(J.problem("logdet", CRITERIA["logdet"], gamma_cap=True), pts,
                      solver="jax", start=s1)
    ref = C.solve_many(C.problem("logdet", CRITERIA["logdet"], gamma_cap=True), pts)
    T2 = 2.0 * np.sum(np.log(J.T))
    for a, b, pt in zip(s2, ref, pts):
        assert a.verified and a.solver == "JAX", a.notes
        assert a.gamma_solver <= pt.gamma_cap * (1 + 1e-9)
        if b.verified:
            assert np.linalg.slogdet(a.Q)[1] - T2 >= np.linalg.slogdet(b.Q)[1] - T2 - 1e-6


def test_gamma_cap_below_the_optimum_is_not_verified(engines, stage1):
    """A cap under γ* leaves no feasible point: the JAX rung alone must not report one."""
    J, C = engines
    f2 = J.problem("min_gamma", gamma_cap=True)
    ref = C.solve(C.problem(), LMIPoint(*PAPER))
    sols = J.solve_many(f2, [LMIPoint(*PAPER, gamma_cap=0.9 * ref.gamma_solver)] * 8,
                        solver="jax")
    assert not any(s.verified for s in sols)
    res = J.backend.batched(f2.problem).solve(np.array(
        [J.backend.batched(f2.problem).sdp.phat(
            J.assign(f2, LMIPoint(*PAPER, gamma_cap=0.9 * ref.gamma_solver)))] * 8))
    assert not np.any(res.status == OPTIMAL)
    assert np.all((res.status == INFEASIBLE) | (res.status != OPTIMAL))


def test_a_poisoned_member_leaves_the_others_alone(stage1):
    f, S, ph, res = stage1
    bad = ph.copy()
    bad[3] = np.nan
    got = S.solve(bad)
    assert got.status[3] not in (OPTIMAL,)
    keep = [j for j in range(len(POINTS)) if j != 3]
    np.testing.assert_array_equal(got.status[keep], res.status[keep])
    np.testing.assert_array_equal(got.x[keep], res.x[keep])


def test_chunks_run_on_every_device_with_the_answers_of_one(stage1, monkeypatch):
    """A batch of two chunks puts them on two host devices when there are two (on one, both
    go there), and the chunk solved again among others gets the answers it got alone."""
    import jax
    from jaxsusp import lmi_ipm

    f, S, ph, res = stage1
    placed = []
    dispatch = lmi_ipm.BatchedSDP._dispatch
    monkeypatch.setattr(lmi_ipm.BatchedSDP, "_dispatch",
                        lambda self, p, s, d: placed.append(d) or dispatch(self, p, s, d))
    both = S.solve(np.concatenate([ph[::-1], ph]))  # chunk 1: reversed order, chunk 2: as solved before
    assert len(placed) == 2 and len(set(placed)) == min(2, jax.local_device_count())
    np.testing.assert_array_equal(both.status[8:], res.status)
    np.testing.assert_array_equal(both.x[8:], res.x)
    np.testing.assert_allclose(both.x[:8][::-1], res.x, rtol=0, atol=1e-9 * np.max(np.abs(res.x)))


def test_verify_many_equals_one_at_a_time(engines):
    """The stacked check gives each certificate the numbers of the one-point check."""
    _, C = engines
    sols = [C.solve(C.problem(), LMIPoint(*p)) for p in POINTS[:3]]
    d = C.data
    Q = np.array([s.Q for s in sols])
    K = np.array([s.K for s in sols])
    K[1] *= 1.0 + 1e-3  # one that fails
    many = verify_gains_many(d.A, d.B1, d.B2, d.C, d.ulim, Q, K, [s.mu for s in sols],
                             [s.gamma for s in sols], [s.eps for s in sols],
                             [s.rho for s in sols])
    for j, s in enumerate(sols):
        one = verify_gains(d.A, d.B1, d.B2, d.C, d.ulim, Q[j], K[j], s.mu, s.gamma, s.eps, s.rho)
        np.testing.assert_equal(one.as_dict(), many[j].as_dict())  # NaN equal to NaN
    assert many[0].ok and not many[1].ok


def test_certify_paper24_matches_clarabel():
    from jaxsusp.controllers import PRESETS, gains_array

    K = gains_array(PRESETS["paper24"]["K1"], PRESETS["paper24"]["K2"])
    J, C = LMIEngine(fixed_gains=True, backend="jax"), LMIEngine(fixed_gains=True)
    pt = LMIPoint(*PAPER, K=K)
    ref = C.solve(C.problem(), pt)
    got = J.solve_many(J.problem(), [pt] * 8)
    assert ref.verified and all(s.verified for s in got)
    for s in got:
        assert s.gamma == pytest.approx(ref.gamma, rel=1e-3)
    assert got[0].status is Status.VERIFIED


def test_every_formulation_factors_a_chunk_below_the_hang_size():
    """A chunk's Newton systems (CHUNK × (n+1)², float64) stay below MAX_FACTOR_BYTES for
    every formulation the engine solves (each criterion, with and without the ellipsoid
    bound, and certify): larger stacks make jaxlib's LAPACK split them over a thread pool
    that running programs can hold, and the solve hangs (see lmi_ipm.CHUNK).  The line
    search's stacks do not count: lmi_terms.logdet_small factors them without LAPACK."""
    from jaxsusp.lmi_ipm import CHUNK, MAX_FACTOR_BYTES
    from jaxsusp.synthesis import CRITERIA, CertifyProblem, DesignProblem

    E = DesignProblem(backend="cvxpy").engine
    forms = [E.problem("min_gamma", ellipsoid=ell) for ell in (False, True)]
    forms += [E.problem(c, b, gamma_cap=True, ellipsoid=ell) for c, b in CRITERIA.items() for ell in (False, True)]
    forms.append(CertifyProblem(backend="cvxpy").engine.problem("min_gamma"))
    sizes = [(f.key, f.ellipsoid, extract(f.problem).n + 1) for f in forms]
    assert len(sizes) == 2 * len(CRITERIA) + 3 and max(n for *_, n in sizes) > 36  # weighted: 41
    for key, ellipsoid, n in sizes:
        assert CHUNK * n * n * 8 <= MAX_FACTOR_BYTES, (key, ellipsoid, n)


def test_logdet_small_matches_numpy_on_pd_and_indefinite_stacks():
    """The line search's entry-by-entry Cholesky: log det as numpy's slogdet on PD members,
    PD False on indefinite, singular and non-finite ones, for every size the engine factors."""
    import jax
    import jax.numpy as jnp

    from jaxsusp.lmi_terms import logdet_small

    rng = np.random.default_rng(3)
    for s in (1, 2, 4, 6, 7, 9, 11):
        A = rng.standard_normal((40, s, s))
        M = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(s)  # PD, some ill-conditioned
        M[5] -= 1.01 * np.linalg.eigvalsh(M[5]).max() * np.eye(s)  # negative definite
        if s > 1:
            M[6] -= np.linalg.eigvalsh(M[6])[1] * np.eye(s)  # one eigenvalue < 0, one = 0
        M[7] = 0.0  # singular
        M[8, 0, 0] = np.nan
        with jax.enable_x64(True):
            ld, pd = jax.jit(logdet_small)(jnp.asarray(M))
        ld, pd = np.asarray(ld), np.asarray(pd)
        sign, ref = np.linalg.slogdet(np.where(np.isfinite(M), M, 0.0))
        want = np.linalg.eigvalsh(np.where(np.isfinite(M), M, 0.0)).min(axis=1) > 0
        want[8] = False
        assert list(pd) == list(want), s
        np.testing.assert_allclose(ld[pd], ref[pd], rtol=1e-11, atol=1e-11)


def test_elementary_blocks_give_the_barrier_terms_of_numpy_inverses(engines):
    """Blocks whose coordinates each sit at one entry and its mirror (Q ⪰ ηW, the (23)
    blocks, stage 2's log det Q̃) take their gradient, Hessian and line-search change from
    gathers of F⁻¹.  Against numpy, on stage 1 (with phase 1's s·I) and stage 2's G:
    g_i = −tr(F⁻¹F_i), H_ij = tr(F⁻¹F_iF⁻¹F_j) by explicit inverses, and the change by
    slogdet of F(x + αd) − slogdet of F(x); a tensor with three entries or an unequal mirror
    is not taken for elementary."""
    import jax
    import jax.numpy as jnp

    from jaxsusp.lmi_terms import Group, elementary, logdet_terms, phi_change, split_blocks, support
    from jaxsusp.synthesis import CRITERIA

    J, _ = engines
    f1 = J.problem()
    f2 = J.problem("logdet", CRITERIA["logdet"], gamma_cap=True)
    rng = np.random.default_rng(7)
    cases = []
    sdp = extract(f1.problem)
    T, groups = split_blocks(sdp.groups, sdp.n)
    sizes = sorted(F.shape[-1] for F, g in zip(T, groups) if g.rows is not None)
    assert sizes == [6, 7, 7]  # stage 1: Q ⪰ ηW and the two (23); the (19) blocks stay dense
    ph = rng.standard_normal(T[0].shape[1])
    Fs = [np.einsum("j,kjiab->kiab", ph, C) for C in T]
    Fa = [np.concatenate([F, np.broadcast_to(np.eye(F.shape[-1]), (F.shape[0], 1) + F.shape[-2:])], 1)
          for F in Fs]
    cases.append((Fa, tuple(g.with_identity(sdp.n) for g in groups), sdp.n + 1))
    sdp2 = extract(f2.problem)
    iG = support(sdp2.G)
    G_t = np.concatenate([sdp2.G[:, :1], sdp2.G[:, 1:][:, list(iG)]], 1)
    pat = elementary(G_t)
    assert pat is not None
    cases.append(([np.einsum("j,jiab->iab", rng.standard_normal(G_t.shape[0]), G_t)[None]],
                  (Group(iG, *pat),), sdp2.n))
    for Fs, groups, n in cases:
        for F in Fs:  # a point where every block is PD: a large constant part
            F[:, 0] = F[:, 0] + (np.abs(F[:, 1:]).sum(axis=1).max() * 3 + 1) * np.eye(F.shape[-1])
        x, d = rng.uniform(-0.3, 0.3, n), 0.1 * rng.standard_normal(n)
        alphas = np.array([8.0, 1.0, 0.25, 0.05])
        with jax.enable_x64(True):
            _, g, H, ok, terms = logdet_terms([jnp.asarray(F) for F in Fs], groups, jnp.asarray(x))
            dphi = phi_change(terms, groups, jnp.asarray(d), jnp.asarray(alphas))
        g_ref, H_ref, phi_ref = np.zeros(n), np.zeros((n, n)), np.zeros(len(alphas))
        for F, grp in zip(Fs, groups):
            i = np.asarray(grp.coords)
            for k in range(F.shape[0]):
                M = F[k, 0] + np.einsum("i,iab->ab", x[i], F[k, 1:])
                Z = np.linalg.inv(M)
                P = np.einsum("ab,ibc->iac", Z, F[k, 1:])
                g_ref[i] -= np.einsum("iaa->i", P)
                H_ref[np.ix_(i, i)] += np.einsum("iab,jba->ij", P, P)
                D = np.einsum("i,iab->ab", d[i], F[k, 1:])
                phi_ref -= [np.linalg.slogdet(M + a * D)[1] - np.linalg.slogdet(M)[1] for a in alphas]
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(g), g_ref, rtol=1e-10, atol=1e-12 * np.abs(g_ref).max())
        np.testing.assert_allclose(np.asarray(H), H_ref, rtol=1e-9, atol=1e-12 * np.abs(H_ref).max())
        np.testing.assert_allclose(np.asarray(dphi), phi_ref, rtol=1e-9, atol=1e-12)
    C = np.zeros((2, 3, 3, 3))
    C[0, 1, 0, 1] = C[0, 1, 1, 0] = 1.0
    C[1, 2, 2, 2] = 2.0
    assert elementary(C) == ((0, 2), (1, 2))
    three = C.copy()
    three[0, 1, 2, 2] = 1.0
    lopsided = C.copy()
    lopsided[1, 1, 1, 0] = 0.5
    assert elementary(three) is None and elementary(lopsided) is None
