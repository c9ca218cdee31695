"""Stage 1's reference starts: strictly inside the LMIs by cvxpy's own evaluation, the same
answers as from phase 1 in fewer Newton steps, and results in the caller's row order."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from jaxsusp import lmi_start
from jaxsusp.lmi import LMIEngine, LMIPoint

# across every band, ρ_p from 1e-8 to 1e-2; the last two have no band or too small a λ
POINTS = [(0.02, 1e-8), (0.04, 1e-6), (0.1, 1e-5), (0.2, 1e-7), (0.35, 1e-4), (0.5, 3e-5),
          (0.7, 1e-6), (0.75, 1e-3), (0.85, 2e-5), (0.95, 1e-7), (0.995, 1e-5), (0.5, 1e2)]


@pytest.fixture(scope="module")
def engine():
    return LMIEngine(backend="jax")


def _min_eigs(E, form, pt, start) -> list[float]:
    """Smallest eigenvalue of every PSD constraint's expression (cvxpy's evaluation, not the
    extracted tensors) at the start's values; μ, γ² and a scalar bound as margins."""
    for par, v in E.assign(form, pt).items():
        par.value = v
    Q, mu, g, Y1, Y2 = start
    for var, val in ((E.Q, Q), (E.mu, mu), (E.g, g), (E.Y[0], Y1), (E.Y[1], Y2)):
        var.value = np.asarray(val, float).reshape(var.shape)
    out = [float(mu), float(g)]  # nonneg variables
    for c in form.problem.constraints:
        if isinstance(c, cp.constraints.PSD):
            out.append(float(np.linalg.eigvalsh(0.5 * (c.args[0].value + c.args[0].value.T))[0]))
        else:  # the ellipsoid bound, args[0] <= args[1]
            assert isinstance(c, cp.constraints.Inequality), c
            out.append(float(np.min(c.args[1].value - c.args[0].value)))
    return out


@pytest.mark.parametrize("ellipsoid", [False, True])
def test_starts_are_strictly_inside_every_stage1_constraint(engine, ellipsoid):
    """Each start the bank gives is strictly inside (19), (23), Q ≻ 0 and (when posed) the
    ellipsoid bound at its own (ε, ρ_p); most points of the bands get one; ε outside the bands
    and a λ below LAMBDA_MIN (ρ_p = 100) get none."""
    E = engine
    form = E.problem("min_gamma", ellipsoid=ellipsoid)
    pts = [LMIPoint(e, r) for e, r in POINTS]
    starts = lmi_start.stage1_starts(E, form, pts, with_central=False)
    assert starts[-2] is None and starts[-1] is None
    given = [(pt, s) for pt, s in zip(pts, starts) if s is not None]
    assert len(given) >= 8, [pt for pt, s in zip(pts, starts) if s is None]
    for pt, s in given:
        eigs = _min_eigs(E, form, pt, s)
        assert min(eigs) > 0, (pt, eigs)


@pytest.fixture(scope="module")
def stage1(engine):
    """Stage 1's batched formulation, p̂ and the starts (solver coordinates) of POINTS[:8]."""
    E = engine
    form = E.problem("min_gamma")
    pts = [LMIPoint(e, r) for e, r in POINTS[:8]]
    S = E.backend.batched(form.problem)
    ph = np.array([S.sdp.phat(E.assign(form, pt)) for pt in pts])
    starts = lmi_start.stage1_starts(E, form, pts, with_central=False)
    assert all(s is not None for s in starts)  # these eight are all inside their bands
    x0 = np.array([S.sdp.coordinates(dict(zip([E.Q, E.mu, E.g, *E.Y], s))) for s in starts])
    return S, ph, x0


def test_stage1_from_a_start_gives_the_same_answers_in_fewer_newton_steps(engine, stage1):
    """The backend's stage 1 with and without the starts: every member optimal, γ*² within
    the stopping gap of the other, every answer verified by the engine's independent check, γ* no
    more than 1e-3 above Clarabel's (cvxpy, the same formulation, where Clarabel's answer
    verifies), and fewer Newton steps in all with them."""
    S, ph, x0 = stage1
    plain, started = S.solve(ph), S.solve(ph, x0)
    assert np.all(plain.status == 1) and np.all(started.status == 1)
    # both stop within m/t ≤ tol·(1 + f₀) above the optimum, so they differ by less
    np.testing.assert_allclose(started.f0, plain.f0, rtol=1.01 * S.opts.tol)
    # the engine's way (starts, then the independent check of every answer) verifies all
    E, pts = engine, [LMIPoint(e, r) for e, r in POINTS[:8]]
    form = E.problem("min_gamma")
    sols = E.solve_many(form, pts, solver="jax",
                        start=lmi_start.stage1_starts(E, form, pts, with_central=False))
    assert all(s.verified for s in sols)
    np.testing.assert_allclose([s.gamma_solver for s in sols], np.sqrt(started.f0), rtol=1e-12)
    # against Clarabel where its answer verifies: never above by more than 1e-3, and below by
    # at most 2e-3 (the box lets the barrier go further on a flat optimum: 1.3e-3 at (0.04, 1e-6))
    C = LMIEngine()
    clarabel = [C.solve(C.problem(), p) for p in pts]
    ok = [j for j, s in enumerate(clarabel) if s.verified]  # Clarabel misses (0.02, 1e-8)
    assert len(ok) >= 7
    ratio = np.sqrt(started.f0[ok]) / np.array([clarabel[j].gamma_solver for j in ok])
    assert np.all(ratio <= 1 + 1e-3) and np.all(ratio >= 1 - 2e-3), ratio
    assert started.iterations.sum() < 0.85 * plain.iterations.sum(), (
        started.iterations, plain.iterations)


def test_rows_with_a_start_are_solved_first_and_returned_in_order(stage1):
    """Reordering the rows (those with a start first) changes no member's answer: each row
    of a mixed batch equals that row solved in a batch of its own, bit for bit."""
    S, ph, x0 = stage1
    x0 = x0.copy()
    x0[::2] = np.nan  # every other row without: the order must be undone
    mixed = S.solve(ph, x0)
    for j in range(len(ph)):
        alone = S.solve(ph[j : j + 1], x0[j : j + 1])
        np.testing.assert_array_equal(mixed.x[j], alone.x[0])
        assert mixed.iterations[j] == alone.iterations[0]


def test_parts_cover_the_order_in_whole_chunks():
    """A batch's parts keep its order, cover it once, and fill no more chunks than it would
    whole; below PIPELINE_MIN it is one part."""
    from jaxsusp.synthesis import PIPELINE_MIN, _parts

    for n in (1, PIPELINE_MIN - 1, PIPELINE_MIN, 40, 100, 361):
        order = np.random.default_rng(n).permutation(n)
        parts = _parts(order, 8)
        np.testing.assert_array_equal(np.concatenate(parts), order)
        assert sum(-(-len(k) // 8) for k in parts) == -(-n // 8)
        assert len(parts) == (1 if n < PIPELINE_MIN else 3)


def test_designs_in_parts_are_the_designs_of_one_batch(monkeypatch):
    """design_many solves a batch in parts taken in the order of ρ_p, each stage submitted
    before the last part is verified: every design is the one the batch solved whole gives,
    bit for bit, at its own (ε, ρ_p), and the one ``design`` gives for that point alone."""
    from jaxsusp import synthesis

    rng = np.random.default_rng(11)
    eps, rho = rng.uniform(0.05, 0.95, 40), 10 ** rng.uniform(-7, -3, 40)
    P = synthesis.DesignProblem(backend="jax")
    parted = P.design_many(eps, rho)
    monkeypatch.setattr(synthesis, "PIPELINE_MIN", 10**9)
    whole = P.design_many(eps, rho)
    assert all(a.verified for a in whole)
    for j, (a, b) in enumerate(zip(parted, whole)):
        assert (a.eps, a.rho) == (b.eps, b.rho) == (eps[j], rho[j])
        assert (a.outcome, a.criterion, a.gamma, a.gamma_star) == (b.outcome, b.criterion, b.gamma, b.gamma_star)
        np.testing.assert_array_equal(a.K, b.K)
    for j in (0, 17, 39):  # alone: one chunk, no parts, no order
        alone = P.design(eps[j], rho[j])
        assert (alone.gamma, alone.gamma_star) == (parted[j].gamma, parted[j].gamma_star)
        np.testing.assert_array_equal(alone.K, parted[j].K)


def test_the_path_is_centred_points_strictly_inside_every_stage1_constraint(engine, stage1):
    """Each solve's path (the centred points of phase 2, most central first) is strictly
    inside every stage-1 constraint by cvxpy's own evaluation, its γ² falls along it and stays
    above the answer's, and the engine hands it on with the verified solution."""
    S, ph, x0 = stage1
    E, pts = engine, [LMIPoint(e, r) for e, r in POINTS[:8]]
    form = E.problem("min_gamma")
    sols = E.solve_many(form, pts, solver="jax", start=lmi_start.stage1_starts(E, form, pts))
    for pt, s in zip(pts, sols):
        assert s.verified and len(s.path) >= 3, (pt, len(s.path))
        f0 = s.path.f0[: len(s.path)]
        assert np.all(np.isnan(s.path.f0[len(s.path):]))
        assert np.all(np.diff(f0) < 0) and f0[-1] > s.gamma_solver**2, (pt, f0)
        got = s.path.first_below(f0[1] * (1 + 1e-12))  # the first below: the second point
        assert all(np.array_equal(a, b) for a, b in zip(got, s.path.point(1)))
        assert s.path.first_below(s.gamma_solver**2) is None
        for k, f in enumerate(f0):
            values = s.path.point(k)
            assert float(values[2]) == pytest.approx(f, rel=1e-12)  # f₀ is γ² there
            eigs = _min_eigs(E, form, pt, values)
            assert min(eigs) > 0, (pt, f, eigs)


def test_stage2_from_the_path_gives_the_same_designs_in_fewer_newton_steps(monkeypatch):
    """design_many's stage 2 from a centred point of stage 1's path, against stage 2 from the
    verified stage-1 point (as before the path): the same verified designs (γ* bit for bit,
    log det Q within the stopping gap, K within 1e-3 of its largest entry), in fewer Newton
    steps summed over the batch."""
    from jaxsusp import lmi_ipm, synthesis

    rng = np.random.default_rng(5)
    eps, rho = rng.uniform(0.05, 0.95, 24), 10 ** rng.uniform(-7, -3, 24)
    steps: list = []
    collect = lmi_ipm.BatchedSDP._collect

    def counted(self, B, out):
        r = collect(self, B, out)
        if self.sdp.G is not None:  # stage 2 (a −log det objective)
            steps.append(int(r.iterations.sum()))
        return r

    monkeypatch.setattr(lmi_ipm.BatchedSDP, "_collect", counted)
    P = synthesis.DesignProblem(backend="jax")
    on_path = P.design_many(eps, rho)
    n_path, steps[:] = sum(steps), []
    monkeypatch.setattr(synthesis, "_stage2_start", lambda s1, cap: s1)
    from_answer = P.design_many(eps, rho)
    n_answer = sum(steps)
    assert all(a.verified and a.criterion == "logdet" for a in on_path + from_answer)
    for a, b in zip(on_path, from_answer):
        assert a.gamma_star == b.gamma_star
        tol = P.engine.backend.opts.tol_logdet
        ld_a, ld_b = np.linalg.slogdet(a.Q)[1], np.linalg.slogdet(b.Q)[1]
        assert abs(ld_a - ld_b) <= tol * (1 + abs(ld_b)), (a.eps, a.rho, ld_a, ld_b)
        assert np.max(np.abs(a.K - b.K)) <= 1e-3 * np.max(np.abs(b.K)), (a.eps, a.rho)
    assert n_path < 0.8 * n_answer, (n_path, n_answer)


def test_stage1_is_swept_only_when_it_is_the_design(monkeypatch):
    """With a stage 2 to follow, stage 1's answers are checked without the frequency sweep
    (their swept H∞ norm is not computed), and the designs carry stage 2's swept check; where
    stage 2 fails, the stage-1 point that becomes the design is solved again with the sweep
    (its norm swept, below its γ)."""
    from jaxsusp import lmi, synthesis

    rng = np.random.default_rng(7)
    eps, rho = rng.uniform(0.05, 0.95, 6), 10 ** rng.uniform(-7, -3, 6)
    P = synthesis.DesignProblem(backend="jax")
    # the central references are solved (or read) once, before anything is recorded
    lmi_start.central_references(P.engine, P.engine.problem("min_gamma"))
    swept: list = []
    verify_many = lmi.LMIEngine.verify_many

    def recorded(self, cands, points, *, check_hinf=True, ellipsoid=False):
        swept.append(check_hinf)
        return verify_many(self, cands, points, check_hinf=check_hinf, ellipsoid=ellipsoid)

    monkeypatch.setattr(lmi.LMIEngine, "verify_many", recorded)
    good = P.design_many(eps, rho)
    assert swept == [False, True]  # stage 1 unswept, stage 2 swept (one part each)
    assert all(d.verified and d.criterion == "logdet" and np.isfinite(d.verification.hinf)
               and d.verification.hinf < d.gamma for d in good)

    submit = lmi.LMIEngine.submit_many

    def stage2_fails(self, form, points, solver="auto", check_hinf=True, start=None):
        wait = submit(self, form, points, solver, check_hinf, start)
        if form.key == "min_gamma":
            return wait
        return lambda: [lmi.Solution(lmi.Status.UNVERIFIED, s.eps, s.rho) for s in wait()]

    monkeypatch.setattr(lmi.LMIEngine, "submit_many", stage2_fails)
    swept.clear()
    kept = P.design_many(eps, rho)
    assert swept == [False, True, True]  # stage 1, stage 2, stage 1 again with the sweep
    for a, b in zip(kept, good):
        assert a.verified and a.criterion == "min_gamma" and "stage-1 point kept" in a.reason
        assert np.isfinite(a.verification.hinf) and a.verification.hinf < a.gamma
        assert a.gamma_star == b.gamma_star


def test_the_first_strictly_feasible_candidate_is_the_start(stage1):
    """Of a row's candidate starts the backend takes the first strictly feasible one: an
    infeasible candidate (x = 0: γ² = 0 violates (19)) before the reference start changes
    nothing, bit for bit; a row with no feasible candidate runs phase 1, as with none."""
    S, ph, x0 = stage1
    alone = S.solve(ph, x0)
    zero = np.zeros_like(x0)
    both = S.solve(ph, np.stack([zero, x0], axis=1))
    np.testing.assert_array_equal(both.x, alone.x)
    np.testing.assert_array_equal(both.iterations, alone.iterations)
    none, plain = S.solve(ph, np.stack([zero, zero], axis=1)), S.solve(ph)
    np.testing.assert_array_equal(none.x, plain.x)
    np.testing.assert_array_equal(none.iterations, plain.iterations)
    with pytest.raises(ValueError, match="starts a row"):
        S.solve(ph, np.repeat(x0[:, None], 5, axis=1))


def test_central_references_give_the_same_answers_in_fewer_newton_steps(engine):
    """Stage 1 from the central references (then the scaled reference point) against the
    scaled reference point alone, on 24 points of the search's range: every answer verified,
    γ* within the stopping gap, and fewer Newton steps summed over chunks of 8 (what a
    batch pays)."""
    from jaxsusp import lmi_ipm

    E = engine
    form = E.problem("min_gamma")
    rng = np.random.default_rng(3)
    pts = [LMIPoint(e, r) for e, r in zip(rng.uniform(0.05, 0.95, 24),
                                          np.sort(10 ** rng.uniform(-7, -3, 24)))]
    steps: list = []
    collect = lmi_ipm.BatchedSDP._collect

    def counted(self, B, out):
        r = collect(self, B, out)
        steps.append(int(r.iterations.max()))
        return r

    lmi_ipm.BatchedSDP._collect = counted
    try:
        refs = lmi_start.central_references(E, form)  # solved (or read) before counting
        assert refs["ok"].sum() >= 0.8 * refs["ok"].size
        steps.clear()
        cands = lmi_start.stage1_starts(E, form, pts)
        central = E.solve_many(form, pts, solver="jax", start=cands)
        n_central, steps[:] = sum(steps), []
        scaled = E.solve_many(form, pts, solver="jax",
                              start=lmi_start.stage1_starts(E, form, pts, with_central=False))
        n_scaled = sum(steps)
    finally:
        lmi_ipm.BatchedSDP._collect = collect
    assert all(c is not None and len(c) >= 2 for c in cands)
    assert all(a.verified and b.verified for a, b in zip(central, scaled))
    tol = E.backend.opts.tol
    for a, b in zip(central, scaled):
        assert abs(a.gamma_solver**2 - b.gamma_solver**2) <= tol * (1 + b.gamma_solver**2)
    assert n_central < 0.8 * n_scaled, (n_central, n_scaled)


def test_stored_arrays_are_read_back_and_a_damaged_file_is_solved_again(tmp_path, monkeypatch):
    """The references' store beside the programs: solved once and written, then read back
    without solving; a damaged or incomplete file is solved again and replaced; with the
    cache off, solved every time and nothing written."""
    from jaxsusp import programs

    calls = []

    def solve():
        calls.append(1)
        return {"ok": np.array([True, False]), "Q": np.arange(4.0).reshape(2, 2)}

    monkeypatch.setattr(programs, "cache_dir", lambda: tmp_path)
    first = lmi_start._cached("central", "k1", ("ok", "Q"), solve)
    again = lmi_start._cached("central", "k1", ("ok", "Q"), solve)
    assert len(calls) == 1 and (tmp_path / "central-k1.npz").is_file()
    for a, b in ((first, again), (again, solve())):
        assert all(np.array_equal(a[k], b[k]) for k in ("ok", "Q"))
    calls.clear()
    (tmp_path / "central-k1.npz").write_bytes(b"not an npz")
    lmi_start._cached("central", "k1", ("ok", "Q"), solve)
    assert len(calls) == 1
    lmi_start._cached("central", "k1", ("ok", "Q", "missing"), solve)  # incomplete: again
    assert len(calls) == 2
    monkeypatch.setattr(programs, "cache_dir", lambda: None)
    lmi_start._cached("central", "k2", ("ok", "Q"), solve)
    assert len(calls) == 3 and not (tmp_path / "central-k2.npz").exists()
