"""Fuzzy H∞ state-feedback design and certification by LMIs (19) and (23) of Du & Zhang.

For a priori (ε, ρ_p): find Q ≻ 0, Y1, Y2, μ = 1/ϵ > 0 and g = γ² with (19) and (23) at both
T-S vertices; K_i = Y_i Q⁻¹.  The LMIs, the scaling, the strictness and the verified-solve
policy live in :mod:`jaxsusp.lmi`, the stage-2 criteria in :mod:`jaxsusp.criteria`; this
module is the engine's client for

* :func:`design`, two stages (γ* is nearly flat in (ε, ρ_p) and the min-γ point rides badly):
  stage 1 minimises γ²; stage 2 keeps γ ≤ (1+δ)·γ* and picks the point by a ride criterion
  (:data:`CRITERIA`).  Default: max log det Q at δ = 0.1, the only one of five criteria that
  beat paper24 on road (25) (RMS 0.48 vs 0.61 m/s² at (0.516, 3.98e-5); h2 1.42, effort 1.70,
  margin 1.91, weighted 1.93, min-γ 1.93);
* :func:`certify`: the gains fixed, min γ² over (Q, μ).

Every result carries the certificate's scope (:func:`jaxsusp.lmi.certificate_scope`): the road
energy ‖ż_r‖₂² ≤ ρ_p/γ² up to which the invariance claim holds from x(0) = 0, and whether the
invariant ellipsoid lies in the ±800 N T-S region (``ellipsoid_in_region=True`` imposes it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from . import lmi_start
from .lmi_backends import batch_rows
from .criteria import CRITERIA, DEFAULT_CRITERION, DEFAULT_DELTA, ride_weight  # noqa: F401 (API)
from .errors import InputError, SolverError
from .lmi import (DEFAULT_SCALING, ETA, GAMMA_MARGIN, REF_SCALING, SOLVERS,  # noqa: F401 (API)
                  TIGHTEN_23, LMIEngine, LMIPoint, PlantLMIData, Scaled, Solution, Status,
                  blkdiag, certificate_scope, lmi23_expr, phi19_expr, plant_data, scale_plant,
                  scalar_block, sym)
from .params import PlantParams
from .verify import Verification


def check_eps_rho(eps, rho) -> tuple[float, float]:
    """Validate ε ∈ (0, 1) and ρ_p > 0, finite; raise :class:`InputError`."""
    try:
        e, r = float(eps), float(rho)
    except (TypeError, ValueError):
        raise InputError(f"eps and rho must be numbers, got {eps!r}, {rho!r}") from None
    if not (np.isfinite(e) and 0.0 < e < 1.0):
        raise InputError(f"eps must be in (0, 1), got {eps}")
    if not (np.isfinite(r) and r > 0.0):
        raise InputError(f"rho must be a finite number > 0, got {rho}")
    return e, r


# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class DesignResult:
    """One design (or certification): gains, certificate in original coordinates, checks.

    ``outcome`` is the typed verdict; ``feasible`` and ``verified`` are true only when the
    independent :mod:`jaxsusp.verify` check passed.  ``K`` (2, 6) [V per SI state unit];
    ``Q`` (6, 6); ``Y`` = K·Q (2, 6); ``gamma`` the certified L2-gain bound from w [m/s] to
    z [m/s²], reported with the deliberate margin γ_solver·(1 + GAMMA_MARGIN) at which it was
    verified; ``gamma_star`` the stage-1 minimum (same margin).
    """

    eps: float
    rho: float
    outcome: Status
    gamma: float | None = None
    gamma_star: float | None = None
    K: np.ndarray | None = None
    Q: np.ndarray | None = None
    Y: np.ndarray | None = None
    mu: float | None = None
    criterion: str = "min_gamma"
    delta: float = 0.0
    solver: str = ""
    solver_status: str = ""  #: the solver's own word for the answer kept (informational)
    solve_time: float = 0.0
    verification: Verification | None = None
    reason: str = ""
    stage1_K: np.ndarray | None = field(default=None, repr=False)
    force_region: float = 800.0  #: |F_a| bound of the T-S region [N]
    ellipsoid_in_region: bool = False  #: whether ρ_p·Q₅₅ ≤ force_region² was imposed

    @property
    def status(self) -> str:
        return self.outcome.value

    @property
    def feasible(self) -> bool:
        return self.outcome is Status.VERIFIED

    @property
    def verified(self) -> bool:
        return bool(self.feasible and self.verification is not None and self.verification.ok)

    @property
    def scope(self) -> dict:
        """guaranteed_road_energy [m²/s], ellipsoid_q55 [N²], ellipsoid_in_ts_region."""
        ok = self.verified
        return certificate_scope(self.Q if ok else None, self.gamma if ok else None, self.rho,
                                 self.force_region)

    def gains_json(self) -> dict:
        """A gains file with the design's provenance; raises if there are no gains."""
        from .controllers import gains_json

        if self.K is None:
            raise SolverError(f"no gains: design at eps={self.eps}, rho={self.rho} {self.status}")
        return gains_json(self.K, eps=self.eps, rho=self.rho, gamma=self.gamma,
                          criterion=self.criterion, verified=self.verified)

    def as_dict(self) -> dict:
        """The JSON of ``jaxsusp design`` (keys of the command-line contract plus extras)."""
        v = self.verification
        return {
            "eps": self.eps, "rho": self.rho, "status": self.status, "feasible": self.feasible,
            "gamma": self.gamma, "gamma_star": self.gamma_star,
            "K1": None if self.K is None else self.K[0].tolist(),
            "K2": None if self.K is None else self.K[1].tolist(),
            "verified": self.verified, "criterion": self.criterion, "delta": self.delta,
            "solver": self.solver, "solver_status": self.solver_status,
            "solve_time": self.solve_time, "reason": self.reason, "mu": self.mu,
            "margins": None if v is None else _finite(v.as_dict()),
            "ellipsoid_in_region": self.ellipsoid_in_region, **self.scope,
        }

    def __str__(self) -> str:
        head = (f"design eps={self.eps:g} rho={self.rho:g}: {self.status}, "
                f"feasible={self.feasible}, verified={self.verified}")
        if self.K is None:
            return head + (f"\n  reason: {self.reason}" if self.reason else "")
        v, sc = self.verification, self.scope
        rows = [head,
                f"  gamma = {self.gamma:.6g} (gamma* = {self.gamma_star or float('nan'):.6g}, "
                f"criterion {self.criterion}, delta {self.delta:g})"]
        rows += [f"  K{i + 1} = [" + ", ".join(f"{k:.6g}" for k in self.K[i]) + "]"
                 for i in range(2)]
        if v is not None:
            rows.append(f"  margins: (19) {v.margin19:.3g}  (23) {v.margin23:.3g}  "
                        f"Q {v.margin_q:.3g}  max Re eig {v.max_real_eig:.3g}  "
                        f"swept Hinf (a lower bound) {v.hinf:.6g}")
        if sc["ellipsoid_q55"] is not None:
            rows.append(f"  scope: road energy <= {sc['guaranteed_road_energy']:.3g} m^2/s; "
                        f"ellipsoid |F_a| <= {np.sqrt(sc['ellipsoid_q55']):.4g} N "
                        f"({'inside' if sc['ellipsoid_in_ts_region'] else 'outside'} the "
                        f"{self.force_region:g} N T-S region)")
        rows.append(f"  solver {self.solver}, {self.solve_time * 1e3:.1f} ms")
        if self.reason:
            rows.append(f"  note: {self.reason}")
        return "\n".join(rows)


def _finite(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def _certificate(s: Solution) -> dict:
    """The DesignResult fields of a Solution's certificate (or of its unverified answer)."""
    return dict(gamma=s.gamma, Q=s.Q, Y=s.Y, mu=s.mu, solver=s.solver,
                solver_status=s.solver_status, verification=s.verification)


# ---------------------------------------------------------------------------------------------
# Clients of the engine


#: Batches of at least PIPELINE_MIN points are solved in PIPELINE_PARTS parts
#: (:meth:`DesignProblem.design_many`).  bench_lmi's search range, 100 two-stage designs, two
#: interleaved rounds, best of 3: 509.6 and 510.5 verified designs/s in three parts, 494.3 and
#: 486.2 in two, 508.7 and 504.4 in four
PIPELINE_MIN = 32
PIPELINE_PARTS = 3


def _parts(order: np.ndarray, rows: int) -> list[np.ndarray]:
    """``order`` cut into PIPELINE_PARTS runs of whole multiples of ``rows`` (the last takes
    the rest), or one run below PIPELINE_MIN points."""
    if len(order) < PIPELINE_MIN:
        return [order]
    per = rows * max(1, round(len(order) / (PIPELINE_PARTS * rows)))
    cuts = [min(k * per, len(order)) for k in range(PIPELINE_PARTS)] + [len(order)]
    return [order[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


class DesignProblem:
    """The two-stage design on one plant and scaling; build once, call :meth:`design` often."""

    def __init__(self, p: PlantParams | None = None, scaling=None, backend="cvxpy"):
        self.engine = LMIEngine(p, scaling, backend=backend)

    @property
    def stage1(self) -> cp.Problem:
        return self.engine.problem("min_gamma").problem

    def stage2(self, criterion: str, ellipsoid: bool = False) -> cp.Problem:
        """The stage-2 problem of ``criterion`` (built on first use, then cached)."""
        return self._stage2(criterion, ellipsoid).problem

    def _stage2(self, criterion: str, ellipsoid: bool):
        if criterion not in CRITERIA:
            raise InputError(f"unknown criterion {criterion!r}; known: {', '.join(CRITERIA)}")
        return self.engine.problem(criterion, CRITERIA[criterion], gamma_cap=True,
                                   ellipsoid=ellipsoid)

    def design(self, eps: float, rho: float, criterion: str = DEFAULT_CRITERION,
               delta: float = DEFAULT_DELTA, solver: str = "auto", check_hinf: bool = True,
               ellipsoid_in_region: bool = False) -> DesignResult:
        """Stage 1: min γ²; stage 2 (unless ``criterion='min_gamma'``): γ ≤ (1+δ)γ*, criterion.

        ``ellipsoid_in_region`` adds ρ_p·Q₅₅ ≤ force_region² to both stages.  Never raises for
        an infeasible or numerically failed (ε, ρ_p): the result says so.  One point of
        :meth:`design_many`.
        """
        return self.design_many([eps], [rho], criterion, delta, solver, check_hinf,
                                ellipsoid_in_region)[0]

    def design_many(self, eps, rho, criterion: str = DEFAULT_CRITERION,
                    delta=DEFAULT_DELTA, solver: str = "auto",
                    check_hinf: bool = True,
                    ellipsoid_in_region: bool = False) -> list[DesignResult]:
        """:meth:`design` at every (eps[j], rho[j]) (two sequences of equal length), batched.

        Stage 1 for all points, then stage 2 for those verified, each through
        :meth:`~jaxsusp.lmi.LMIEngine.submit_many` in parts of the batch taken in the order of
        ρ_p (a part's stage 2 is submitted as soon as its stage 1 is verified), with the same
        fallbacks as one design (a failed stage 2 keeps the verified stage-1 point); each
        design is the one it would be alone.  Where a stage 2 follows, stage 1's answers are
        checked without the frequency sweep (``check_hinf``): only γ* is taken from them, and
        a stage-1 point kept as the design is solved again with the whole check.
        ``delta`` is one budget for all, or one per point
        (a GA's third coordinate).  A bad (ε, ρ_p, δ) raises :class:`InputError` before
        anything is solved; ``solve_time`` is each design's share of the batch.
        """
        eps, rho = np.atleast_1d(eps), np.atleast_1d(rho)
        if eps.shape != rho.shape or eps.ndim != 1:
            raise InputError(f"eps and rho must be two sequences of one length, got shapes "
                             f"{eps.shape} and {rho.shape}")
        pts = [check_eps_rho(e, r) for e, r in zip(eps, rho)]
        if criterion != "min_gamma" and criterion not in CRITERIA:
            raise InputError(f"unknown criterion {criterion!r}; "
                             f"use min_gamma, {', '.join(CRITERIA)}")
        try:
            deltas = np.broadcast_to(np.asarray(delta, dtype=float), eps.shape)
        except (TypeError, ValueError):
            raise InputError(f"delta must be one number or one per point, got {delta!r}") from None
        if not np.all(np.isfinite(deltas) & (deltas >= 0)):
            raise InputError(f"delta must be a finite number >= 0, got {delta}")
        E, ell = self.engine, bool(ellipsoid_in_region)
        f1, p1 = E.problem("min_gamma", ellipsoid=ell), [LMIPoint(e, r) for e, r in pts]
        f2 = self._stage2(criterion, ell) if criterion != "min_gamma" else None
        # the barrier method can skip phase 1 from a reference point (cvxpy would ignore it)
        first = (lmi_start.stage1_starts(E, f1, p1) if E.backend.attempts(solver)[0].solver
                 == "JAX" else [None] * len(p1))
        # In parts, each stage submitted before the last one's answers are verified, so that
        # a batched backend solves one part while another is checked (the answers are each
        # point's own either way); cut at multiples of the backend's batch rows, so that the
        # parts fill as many chunks as the whole batch would (100: 32 + 32 + 36, 13 chunks).
        # In the order of ρ_p: a chunk runs as long as its slowest member, and points of like
        # ρ_p took like numbers of Newton steps (stage 1 from the starts, 192 points, summed
        # over chunks: 1001 against 1043 on the search's range, 1277 against 1375 on the GA's)
        order = np.argsort([r for _, r in pts], kind="stable")
        parts = _parts(order, batch_rows(E.backend.name))
        # Stage 1's answers are checked without the frequency sweep when a stage 2 follows:
        # only γ* is taken from them.  One that becomes the design (its stage 2 failed) is
        # solved again with the whole check below, as before.  The sweep was four fifths of a
        # certificate's check (bench_lmi's verify_ms_per_certificate, 2026-12-24: 0.35–0.95 ms
        # with it against 0.08–0.10 without)
        sweep1 = check_hinf and f2 is None
        stage1 = [E.submit_many(f1, [p1[j] for j in k], solver, sweep1,
                                start=[first[j] for j in k]) for k in parts]
        s1s, s2s, stage2 = [None] * len(pts), {}, []
        for k, wait in zip(parts, stage1):
            s1s_k = wait()
            for j, s in zip(k, s1s_k):
                s1s[j] = s
            # The cap is built on the solver's γ*, not the reported one: the margin is a report.
            todo = [j for j, s in zip(k, s1s_k) if s.verified] if f2 is not None else []
            if todo:
                caps = {j: (1.0 + deltas[j]) * s1s[j].gamma_solver for j in todo}
                stage2.append((todo, E.submit_many(
                    f2, [LMIPoint(*pts[j], gamma_cap=caps[j]) for j in todo], solver,
                    check_hinf, start=[_stage2_start(s1s[j], caps[j]) for j in todo])))
        for todo, wait in stage2:
            s2s.update(zip(todo, wait()))
        kept = ([j for j, s in enumerate(s1s) if s.verified and not s2s[j].verified]
                if f2 is not None and check_hinf else [])
        if kept:  # stage-1 points that become designs: the whole check, the whole ladder
            for j, s in zip(kept, E.solve_many(f1, [p1[j] for j in kept], solver, True,
                                               start=[first[j] for j in kept])):
                s1s[j] = s
        return [self._result(pts[j][0], pts[j][1], s1s[j], s2s.get(j), criterion,
                             float(deltas[j]), ell) for j in range(len(pts))]

    def _result(self, eps, rho, s1: Solution, s2: Solution | None, criterion, delta,
                ell) -> DesignResult:
        """One design's result from its stage-1 and (if any) stage-2 solutions."""
        t = s1.solve_time + (0.0 if s2 is None else s2.solve_time)
        common = dict(eps=eps, rho=rho, criterion=criterion, delta=delta,
                      force_region=self.engine.force_region, ellipsoid_in_region=ell,
                      solve_time=t)
        if not s1.verified:
            return DesignResult(outcome=s1.status, reason="; ".join(s1.notes),
                                **_certificate(s1), **common)
        stage1 = dict(outcome=Status.VERIFIED, gamma_star=s1.gamma, K=s1.K, stage1_K=s1.K,
                      **_certificate(s1))
        if criterion == "min_gamma":
            return DesignResult(reason="; ".join(s1.notes), **stage1,
                                **{**common, "delta": 0.0})
        if not s2.verified:  # keep the verified stage-1 point, and say why
            return DesignResult(**stage1, **{**common, "criterion": "min_gamma"},
                                reason=f"stage 2 {criterion} failed, stage-1 point kept "
                                       f"({'; '.join(s2.notes)})")
        return DesignResult(outcome=Status.VERIFIED, gamma_star=s1.gamma, K=s2.K,
                            stage1_K=s1.K, reason="; ".join(s1.notes + s2.notes),
                            **_certificate(s2), **common)


class CertifyProblem:
    """(19) and (23) with the gains fixed, Y_i = K_i·Q: min γ² over (Q, μ); compiled once."""

    def __init__(self, p: PlantParams | None = None, scaling=None, backend="cvxpy"):
        self.engine = LMIEngine(p, scaling, fixed_gains=True, backend=backend)

    @property
    def problem(self) -> cp.Problem:
        return self.engine.problem("min_gamma").problem

    def certify(self, K1, K2, eps: float, rho: float, solver: str = "auto") -> DesignResult:
        """Is (K1, K2) certified by (19), (23) at (ε, ρ_p)?  ``feasible`` = certified (verified)."""
        from .controllers import gains_array

        eps, rho = check_eps_rho(eps, rho)
        K = gains_array(list(np.ravel(K1)), list(np.ravel(K2)))
        if np.max(np.abs(K)) > MAX_GAIN:  # cvxpy fails with "NaN or Inf" on its scaled data
            raise InputError(f"gains up to {np.max(np.abs(K)):.3g} are beyond what can be certified "
                             f"(|K| <= {MAX_GAIN:g} in SI units)")
        E, t0 = self.engine, time.perf_counter()
        s = E.solve(E.problem("min_gamma"), LMIPoint(eps, rho, K=K), solver, check_hinf=True)
        return DesignResult(eps=eps, rho=rho, outcome=s.status, K=K, criterion="certify",
                            solve_time=time.perf_counter() - t0, reason="; ".join(s.notes),
                            force_region=E.force_region, **_certificate(s))


#: Largest gain entry certify accepts [V per SI state unit]; paper27's largest is 1.7e5.
MAX_GAIN = 1e12

_CACHE: dict = {}


def _cached(cls, p, scaling, backend: str = "cvxpy"):
    key = (cls.__name__, repr(p), None if scaling is None else tuple(np.ravel(scaling)),
           backend)
    if key not in _CACHE:
        _CACHE[key] = cls(p, scaling, backend=backend)
    return _CACHE[key]


def design(eps: float, rho: float, criterion: str = DEFAULT_CRITERION,
           delta: float = DEFAULT_DELTA, p: PlantParams | None = None, scaling=None,
           solver: str = "auto", ellipsoid_in_region: bool = False,
           backend: str = "cvxpy") -> DesignResult:
    """Two-stage fuzzy H∞ design at (ε, ρ_p); the compiled problem is cached per plant/scaling."""
    return design_many([eps], [rho], criterion, delta, p, scaling, solver,
                       ellipsoid_in_region, backend)[0]


#: Stage 2 starts from the most central point of stage 1's path whose γ is below
#: γ* + STAGE2_START_SHARE·(cap − γ*) (the verified stage-1 point where none is).  Stage 2's
#: Newton steps summed over chunks of 8, 96 points (search's range | GA's): from the stage-1
#: point 353 | 357; from the path ¼: 227, ½: 215 | 237, ¾: 213 | 227 (stage 1 from the
#: scaled reference points); with the central references (lmi_start) ½: 223 | 242, ¾: 216 | 226
STAGE2_START_SHARE = 0.75


def _stage2_start(s1: Solution, cap: float):
    """Where stage 2 may begin: a centred point of stage 1's path, well inside γ ≤ cap, or
    the stage-1 solution itself."""
    limit = (s1.gamma_solver + STAGE2_START_SHARE * (cap - s1.gamma_solver)) ** 2
    central = None if s1.path is None else s1.path.first_below(limit)
    return s1 if central is None else central


def design_many(eps, rho, criterion: str = DEFAULT_CRITERION, delta=DEFAULT_DELTA,
                p: PlantParams | None = None, scaling=None, solver: str = "auto",
                ellipsoid_in_region: bool = False, backend: str = "cvxpy") -> list[DesignResult]:
    """Two-stage designs at every (eps[j], rho[j]) in one batch (see :meth:`DesignProblem.
    design_many`); cached per plant, scaling and backend like :func:`design`.

    ``backend="jax"`` solves each stage of the whole batch with the batched barrier method
    (:mod:`jaxsusp.lmi_ipm`), then cvxpy/Clarabel for the points it did not verify.
    """
    check_backend_solver(backend, solver)
    return _cached(DesignProblem, p, scaling, backend).design_many(
        eps, rho, criterion, delta, solver, ellipsoid_in_region=ellipsoid_in_region)


def check_backend_solver(backend: str, solver: str) -> None:
    """:class:`InputError` for a named cvxpy solver with ``backend="jax"``: the JAX backend's
    ladder starts with its own method only under ``solver="auto"``, so the pair would silently
    skip the backend asked for."""
    if backend == "jax" and str(solver).lower() not in ("auto", "none"):
        raise InputError(f"backend jax solves with its own method, then cvxpy's ladder: use solver auto "
                         f"(or backend cvxpy with solver {str(solver).lower()})")


def certify(K1, K2, eps: float, rho: float, p: PlantParams | None = None, scaling=None,
            solver: str = "auto", backend: str = "cvxpy") -> DesignResult:
    """Certify fixed gains K1, K2 (6 numbers each) at (ε, ρ_p): ``.feasible`` and ``.gamma``."""
    check_backend_solver(backend, solver)
    return _cached(CertifyProblem, p, scaling, backend).certify(K1, K2, eps, rho, solver)
