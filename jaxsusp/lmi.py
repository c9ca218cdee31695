"""One engine for the LMIs (19), (23) and Q ≻ 0 of Du & Zhang: assembly, solve policy, check.

For a plant, a diagonal state scaling T and a strictness, :class:`LMIEngine` owns the decision
variables (Q, Y1, Y2, μ = 1/ϵ, g = γ²), the (ε, ρ_p) Parameters and the constraints, in one
of two modes of the same assembly:

* free gains (design): Y_i are variables, K_i = Y_i Q⁻¹;
* fixed gains (certification): Y_i = K_i·Q with K_i Parameters, so only (Q, μ, g) are free.

With μ = 1/ϵ (Lemma 1's scalar) every block is linear in the variables, and ε enters only
through (1+ε)/2, (2/(1−ε))² and (u_lim/ε)²/ρ_p, which are Parameters: a new (ε, ρ_p) re-solves
the compiled problem (cvxpy DPP).  Clients supply objectives as ``build(engine) ->
(objective, extra constraints)`` over the engine's variables (:meth:`LMIEngine.problem`).

Scaling (the plant data, the scaling and the block expressions: :mod:`jaxsusp.lmi_blocks`).
In SI units the entries span 1e-3 … 1e9 and Clarabel fails.  The LMIs are posed in
x = T·x̃: Ã = T⁻¹AT, B̃ = T⁻¹B, C̃ = CT, Q = T·Q̃·T, Y = Ỹ·T.  That is a congruence, so the
certificate is the same; it is checked back in original coordinates.

Verified solve (:meth:`LMIEngine.solve_many`): Clarabel with retries, then SCS at tight
tolerance, stopping at the first answer that passes :func:`jaxsusp.verify.verify_gains` with
the gains that are shipped (K = Y Q⁻¹ in float64, then Y re-formed as K·Q) at the reported
γ = γ_solver·(1 + :data:`GAMMA_MARGIN`).  A solver status is never trusted; it only words the
notes and separates "a solver said infeasible" from "no solver produced anything".

Backends (:mod:`jaxsusp.lmi_backends`): the engine hands the compiled problem and the
parameter assignments of every point not yet verified to the backend, one rung of the retry
ladder at a time, so that a batched backend can solve many (ε, ρ_p) in one call.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Callable, Mapping, Sequence

import cvxpy as cp
import numpy as np

from .errors import InputError
from .lmi_backends import BACKENDS, SOLVERS, Backend, Path, TryOutcome  # noqa: F401 (API)
from .lmi_blocks import (DEFAULT_SCALING, PlantLMIData, Scaled, blkdiag,  # noqa: F401 (API)
                         lmi23_expr, phi19_expr, plant_data, scalar_block, scale_plant, sym)
from .params import PlantParams, plant_params
from .verify import Verification, verify_gains, verify_gains_many

#: Strictness of (19) and Q ≻ 0: Φ ⪯ −η·blkdiag(W, I), Q ⪰ η·W, with W = diag(REF_SCALING²)
#: fixed in ORIGINAL coordinates, so that every scaling T poses the same problem (without a
#: margin the min-γ problem has no attained optimum and Clarabel fails).
ETA = 1e-7
REF_SCALING = DEFAULT_SCALING.copy()
#: (23) (and the ellipsoid-in-region bound) is posed with its right-hand side shrunk by this
#: factor, so that rounding cannot break it.
TIGHTEN_23 = 1e-6
#: The reported γ is the solver's √g times (1 + GAMMA_MARGIN), and the certificate is verified
#: at that γ: at the optimum (19) sits at an equilibrated margin of about −1e-8, and this
#: deliberate slack leaves rounding no room to argue.
GAMMA_MARGIN = 1e-6


class Status(StrEnum):
    """Outcome of a verified solve (a str, so it serialises as its value)."""

    VERIFIED = "verified"  #: a certificate passed the independent check
    INFEASIBLE = "infeasible"  #: a solver reported infeasibility, and nothing verified
    UNVERIFIED = "unverified"  #: solvers returned points, none passed the check
    SOLVER_FAILED = "solver_failed"  #: no solver returned a point or an infeasibility claim


# ---------------------------------------------------------------------------------------------
# Points, answers, solutions


@dataclass(frozen=True)
class LMIPoint:
    """One numerical instance of a formulation."""

    eps: float  #: saturation sector ε ∈ (0, 1)
    rho: float  #: ellipsoid level ρ_p > 0
    K: np.ndarray | None = None  #: (2, 6) gains [V per SI state unit]; fixed-gain engines only
    gamma_cap: float | None = None  #: γ ≤ this; formulations built with ``gamma_cap=True``
    values: Mapping = field(default_factory=dict)  #: a client's own Parameters → values


@dataclass(frozen=True)
class Solution:
    """A verified solve's result, in ORIGINAL (SI) coordinates.

    For ``VERIFIED``: Q (6,6), K (2,6) [V per SI state unit], Y = K·Q (2,6), μ = 1/ϵ, and
    ``gamma`` = the certified L2-gain bound from w [m/s] to z [m/s²], = γ_solver·(1+margin).
    For ``UNVERIFIED`` the same fields hold the first answer that failed the check (for
    diagnosis only); otherwise they are None.
    """

    status: Status
    eps: float
    rho: float
    Q: np.ndarray | None = None
    K: np.ndarray | None = None
    Y: np.ndarray | None = None
    mu: float | None = None
    gamma: float | None = None
    gamma_solver: float | None = None  #: √g as solved (no margin): stage-2 caps are built on it
    solver: str = ""  #: the attempt that produced Q
    solver_status: str = ""
    verification: Verification | None = None
    notes: tuple[str, ...] = ()
    solve_time: float = 0.0  #: backend plus verification [s]
    #: the backend's centred points on the way to Q (:class:`~jaxsusp.lmi_backends.Path`,
    #: scaled solver coordinates (Q̃, μ, g, Ỹ...)) or None: starts for a later stage, never
    #: checked
    path: Path | None = field(default=None, repr=False, compare=False)

    @property
    def verified(self) -> bool:
        return self.status is Status.VERIFIED


def certificate_scope(Q, gamma, rho: float, force_region: float) -> dict:
    """What the certificate covers, from x(0) = 0.

    (19), (23) keep xᵀQ⁻¹x ≤ ρ_p only while γ²‖w‖₂² ≤ ρ_p: ``guaranteed_road_energy`` =
    ρ_p/γ² [m²/s] bounds ‖ż_r‖₂².  On that ellipsoid |F_a| ≤ √(ρ_p·Q₅₅): ``ellipsoid_q55`` =
    ρ_p·Q₅₅ [N²], and ``ellipsoid_in_ts_region`` says whether it is ≤ force_region² (the ±800 N
    region, itself a conservative subset of [−877, 838] N where the paper's rounded T-S bounds
    f ∈ [2800, 3600] hold).  All None without a certificate.
    """
    if Q is None or gamma is None:
        return {"guaranteed_road_energy": None, "ellipsoid_q55": None,
                "ellipsoid_in_ts_region": None}
    q55 = float(rho * Q[4, 4])
    return {"guaranteed_road_energy": float(rho / gamma**2), "ellipsoid_q55": q55,
            "ellipsoid_in_ts_region": bool(q55 <= force_region**2)}


# ---------------------------------------------------------------------------------------------
# The engine


class LMIParameters:
    """The (ε, ρ_p)-dependent coefficients, and in fixed-gain mode the scaled gains."""

    def __init__(self, fixed_gains: bool):
        self.a = cp.Parameter(nonneg=True, name="a")  # (1+ε)/2
        self.b = cp.Parameter(nonneg=True, name="b")  # (2/(1−ε))²
        self.c = cp.Parameter(nonneg=True, name="c")  # (u_lim/ε)²/ρ_p, tightened
        self.g_cap = cp.Parameter(nonneg=True, name="g_cap")  # bound on γ²
        self.e = cp.Parameter(nonneg=True, name="e")  # force_region²/(ρ_p·T₅²), tightened
        self.x1 = cp.Parameter(nonneg=True, name="x1")  # rattle²/(ρ_p·T₁²), tightened
        # K̃ = K·T and (1+ε)/2·K̃ as Parameters: a product of two Parameters with Q is not DPP.
        n = 2 if fixed_gains else 0
        self.Kt = [cp.Parameter((1, 6), name=f"K{i + 1}") for i in range(n)]
        self.aKt = [cp.Parameter((1, 6), name=f"aK{i + 1}") for i in range(n)]


@dataclass(frozen=True)
class Formulation:
    """A compiled problem over the engine's variables and what it imposes beyond the base."""

    key: str
    problem: cp.Problem
    gamma_cap: bool
    ellipsoid: bool


class LMIEngine:
    """(19) at both vertices, (23) at both, Q ≻ 0 for one plant, scaling and strictness.

    ``fixed_gains`` selects the mode (module docstring).  ``eta`` is the strictness η of
    Φ ⪯ −η·blkdiag(W, I) and Q ⪰ η·W; ``tighten`` shrinks the right-hand side of (23) and of
    the ellipsoid bound.  Variables (scaled coordinates): ``Q`` (6,6), ``Y`` two (1,6)
    expressions (variables, or K̃_i·Q), ``mu``, ``g``; ``phi`` the two Φ of (19); ``Wt`` the
    margin weight W in scaled coordinates.
    """

    def __init__(self, p: PlantParams | None = None, scaling=None, *, fixed_gains: bool = False,
                 eta: float = ETA, tighten: float = TIGHTEN_23, backend: str | Backend = "cvxpy"):
        self.plant = plant_params() if p is None else p
        self.data = plant_data(self.plant)
        self.sc = sc = scale_plant(self.data, scaling)
        self.T = sc.T
        self.fixed_gains, self.eta, self.tighten = bool(fixed_gains), float(eta), float(tighten)
        self.force_region = float(self.plant.force_region)
        if isinstance(backend, str):
            if backend not in BACKENDS:
                raise InputError(f"unknown backend {backend!r}; known: {', '.join(BACKENDS)}")
            backend = BACKENDS[backend]()
        self.backend = backend
        self.par = par = LMIParameters(self.fixed_gains)
        self.Q = cp.Variable((6, 6), symmetric=True, name="Q")
        if self.fixed_gains:
            self.Y = [K @ self.Q for K in par.Kt]
            aY = [aK @ self.Q for aK in par.aKt]
        else:
            self.Y = [cp.Variable((1, 6), name=f"Y{i + 1}") for i in range(2)]
            aY = [par.a * Y for Y in self.Y]
        self.mu = cp.Variable(nonneg=True, name="mu")
        self.g = cp.Variable(nonneg=True, name="g")
        self.phi = [phi19_expr(A, sc.B1, sc.B2, sc.C, self.Q, Y, aYi, self.mu, self.g, par.b)
                    for A, Y, aYi in zip(sc.A, self.Y, aY)]
        self.Wt = np.diag((REF_SCALING / sc.T) ** 2)  # W = diag(REF²) seen from x̃: T⁻¹WT⁻¹
        lmi19 = [F << -self.eta * blkdiag(self.Wt, np.eye(3)) for F in self.phi]
        lmi23 = [lmi23_expr(self.Q, Y, par.c) >> 0 for Y in self.Y]
        # Order of the blocks: what the separate design and certification problems used to
        # pose (grouped, and per vertex), so that Clarabel's iterates stay the same.
        pairs = zip(lmi19, lmi23)
        self.constraints = [self.Q >> self.eta * self.Wt] + (
            [c for pair in pairs for c in pair] if self.fixed_gains else lmi19 + lmi23)
        # {xᵀQ⁻¹x ≤ ρ_p} inside |x5| ≤ force_region: ρ_p·T₅²·Q̃₅₅ ≤ force_region² (SI).
        self.ellipsoid_constraint = self.Q[4, 4] <= par.e
        self._forms: dict = {}

    # -- problems ---------------------------------------------------------------------------

    def problem(self, key: str = "min_gamma", build: Callable | None = None, *,
                gamma_cap: bool = False, ellipsoid: bool = False) -> Formulation:
        """The base constraints [+ γ² ≤ cap] + build's extras [+ ellipsoid], compiled once.

        ``build(engine) -> (objective, [constraints])``; None means minimise γ².  Cached by
        (key, gamma_cap, ellipsoid): a key names one objective for the engine's lifetime.
        """
        k = (key, bool(gamma_cap), bool(ellipsoid))
        if k not in self._forms:
            objective, extra = (cp.Minimize(self.g), []) if build is None else build(self)
            cons = (self.constraints + ([self.g <= self.par.g_cap] if gamma_cap else [])
                    + list(extra) + ([self.ellipsoid_constraint] if ellipsoid else []))
            self._forms[k] = Formulation(key, cp.Problem(objective, cons), *k[1:])
        return self._forms[k]

    def assign(self, form: Formulation, pt: LMIPoint) -> dict:
        """Parameter → value for ``pt`` (the coefficients of (19), (23) and the options)."""
        par, eps, rho = self.par, float(pt.eps), float(pt.rho)
        a = 0.5 * (1.0 + eps)
        vals = {par.a: a, par.b: (2.0 / (1.0 - eps)) ** 2,
                par.c: (self.data.ulim / eps) ** 2 / rho * (1.0 - self.tighten),
                # used by criteria that bound the ellipsoid's travel (ignored by the others)
                par.x1: float(self.plant.rattle) ** 2 / (rho * self.T[0] ** 2) * (1.0 - self.tighten)}
        if form.gamma_cap:
            if pt.gamma_cap is None:
                raise InputError(f"formulation {form.key!r} needs a gamma cap")
            vals[par.g_cap] = float(pt.gamma_cap) ** 2
        if form.ellipsoid:
            vals[par.e] = self.force_region**2 / (rho * self.T[4] ** 2) * (1.0 - self.tighten)
        if self.fixed_gains:
            if pt.K is None:
                raise InputError("a fixed-gain engine needs gains K")
            K = np.asarray(pt.K, float).reshape(2, 6)
            for i in range(2):
                Kt = K[i : i + 1] * self.T[None, :]
                vals[par.Kt[i]], vals[par.aKt[i]] = Kt, a * Kt
        vals.update(pt.values)
        return vals

    # -- verified solve ---------------------------------------------------------------------

    def verify(self, Q, K, mu, gamma, eps, rho, *, check_hinf: bool = True,
               ellipsoid: bool = False) -> Verification:
        """The independent check (original coordinates) of the shipped K with Y = K·Q."""
        d = self.data
        return verify_gains(d.A, d.B1, d.B2, d.C, d.ulim, Q, K, mu, gamma, eps, rho,
                            check_hinf=check_hinf,
                            force_region=self.force_region if ellipsoid else None)

    def verify_many(self, cands: Sequence[dict], points: Sequence[LMIPoint], *,
                    check_hinf: bool = True, ellipsoid: bool = False) -> list[Verification]:
        """:meth:`verify` of many candidates (:meth:`_candidates` dicts) at once; one alone
        goes through :meth:`verify` itself (the same implementation, unstacked)."""
        if not cands:
            return []
        if len(cands) == 1:
            c, pt = cands[0], points[0]
            return [self.verify(c["Q"], c["K"], c["mu"], c["gamma"], pt.eps, pt.rho,
                                check_hinf=check_hinf, ellipsoid=ellipsoid)]
        d = self.data
        stack = {k: np.array([c[k] for c in cands], float) for k in ("Q", "K", "mu", "gamma")}
        return verify_gains_many(d.A, d.B1, d.B2, d.C, d.ulim, stack["Q"], stack["K"],
                                 stack["mu"], stack["gamma"],
                                 np.array([p.eps for p in points], float),
                                 np.array([p.rho for p in points], float),
                                 check_hinf=check_hinf,
                                 force_region=self.force_region if ellipsoid else None)

    def _candidates(self, pts: Sequence[LMIPoint], values: Sequence[tuple]) -> list[dict]:
        """Scaled solver values → original coordinates, with the gains that will be shipped
        (one stacked solve for the batch: 200 single solves took 9 ms of a 100-design batch)."""
        if not values:
            return []
        T = self.T
        Qt = np.array([v[0] for v in values], float)
        Q = T[None, :, None] * 0.5 * (Qt + np.swapaxes(Qt, 1, 2)) * T[None, None, :]
        if self.fixed_gains:
            K = np.array([np.asarray(pt.K, float).reshape(2, 6) for pt in pts])
        else:  # K_i = Y_i Q⁻¹ (Q symmetric: solve Q·K_iᵀ = Y_iᵀ); Y is then re-formed from K
            Y = np.array([np.vstack([Yi * T[None, :] for Yi in v[3:]]) for v in values], float)
            try:
                K = np.swapaxes(np.linalg.solve(Q, np.swapaxes(Y, 1, 2)), 1, 2)
            except np.linalg.LinAlgError:  # one singular Q: each alone, that one without gains
                K = np.array([self._gains(Qj, Yj) for Qj, Yj in zip(Q, Y)])
        out = []
        for Qj, Kj, v in zip(Q, K, values):
            g_sol = float(np.sqrt(max(float(v[2]), 0.0)))
            out.append(dict(Q=Qj, K=Kj, Y=Kj @ Qj, mu=float(v[1]), gamma_solver=g_sol,
                            gamma=g_sol * (1.0 + GAMMA_MARGIN)))
        return out

    @staticmethod
    def _gains(Q, Y) -> np.ndarray:
        """K = Y Q⁻¹ (2, 6); NaN for a singular Q, which is no certificate: the check says so."""
        try:
            return np.linalg.solve(Q, Y.T).T
        except np.linalg.LinAlgError:
            return np.full((2, 6), np.nan)

    def _scaled(self, s: Solution | tuple | list | None) -> tuple | list | None:
        """A verified solution's (Q̃, μ, g, Ỹ...) in the solver's coordinates (or None); a
        tuple is already that, a list candidates of that (:func:`jaxsusp.lmi_start.stage1_starts`)."""
        if isinstance(s, (tuple, list)):
            return s
        if s is None or not s.verified:
            return None
        T = self.T
        vals = [s.Q / (T[:, None] * T[None, :]), s.mu, s.gamma_solver**2]
        return tuple(vals if self.fixed_gains else vals + [s.Y[i : i + 1] / T[None, :]
                                                           for i in range(2)])

    def solve(self, form: Formulation, pt: LMIPoint, solver: str = "auto",
              check_hinf: bool = True) -> Solution:
        """:meth:`solve_many` for one point."""
        return self.solve_many(form, [pt], solver, check_hinf)[0]

    def solve_many(self, form: Formulation, points: Sequence[LMIPoint], solver: str = "auto",
                   check_hinf: bool = True,
                   start: Sequence[Solution | tuple | None] | None = None) -> list[Solution]:
        """The verified-solve policy: each rung of the ladder for the points still open.

        A point is done at its first answer that passes :meth:`verify`.  Never raises for an
        infeasible or numerically failed point: its :class:`Solution` says so.  ``start``
        (optional, per point): a verified solution of this engine whose (Q, μ, g, Y) the backend
        may begin from, or those values in the solver's coordinates (stage 2 from a point of
        stage 1's path), or a list of such values, candidates of which the backend takes the
        first strictly feasible one (stage 1 from :mod:`jaxsusp.lmi_start`); it changes where
        a solve starts, never what is accepted.
        """
        return self.submit_many(form, points, solver, check_hinf, start)()

    def submit_many(self, form: Formulation, points: Sequence[LMIPoint], solver: str = "auto",
                    check_hinf: bool = True, start: Sequence[Solution | tuple | None] | None = None
                    ) -> Callable[[], list[Solution]]:
        """:meth:`solve_many`, begun: the first rung is handed to the backend now (a batched
        backend's ``submit`` starts it and returns), and the function returned collects its
        answers, verifies them and walks the rest of the ladder.  A caller can so verify one
        batch while the backend solves the next (:meth:`jaxsusp.synthesis.DesignProblem.design_many`)."""
        attempts = self.backend.attempts(solver)
        read = [self.Q, self.mu, self.g] + ([] if self.fixed_gains else self.Y)
        submit = getattr(self.backend, "submit", None)
        first = None
        if attempts and points and submit is not None:
            hint = {} if start is None else {"start": [self._scaled(s) for s in start]}
            first = submit(form.problem, [self.assign(form, p) for p in points], attempts[0],
                           read, **hint)
        return lambda: self._finish(form, points, attempts, read, check_hinf, start, first)

    def _finish(self, form, points, attempts, read, check_hinf, start, first) -> list[Solution]:
        """The ladder of :meth:`submit_many`, from its first rung's pending answers (or None)."""
        st = [dict(done=None, notes=[], first=None, infeasible=False, t=0.0) for _ in points]
        pending = list(range(len(points)))
        for att in attempts:
            if not pending:
                break
            if first is not None:  # the first rung, submitted for every point
                answers, first = first(), None
            else:
                hint = {} if start is None else {"start": [self._scaled(start[i]) for i in pending]}
                answers = self.backend.solve(form.problem, [self.assign(form, points[i])
                                                            for i in pending], att, read, **hint)
            t0 = time.perf_counter()
            solved = [(i, ans) for i, ans in zip(pending, answers)
                      if ans.outcome is TryOutcome.SOLVED]
            cands = self._candidates([points[i] for i, _ in solved], [a.values for _, a in solved])
            checks = self.verify_many(cands, [points[i] for i, _ in solved],
                                      check_hinf=check_hinf, ellipsoid=form.ellipsoid)
            t_check = (time.perf_counter() - t0) / max(len(solved), 1)  # each one's share
            for (i, ans), c, v in zip(solved, cands, checks):
                s = st[i]
                rec = dict(c, solver=att.solver, solver_status=ans.solver_status,
                           verification=v, path=ans.path)
                if v.ok:
                    s["done"] = rec
                else:
                    s["notes"].append(f"{att.solver}: {ans.solver_status} but not verified "
                                      f"({v.reason})")
                    s["first"] = s["first"] or rec
                s["t"] += t_check
            for i, ans in zip(pending, answers):
                s = st[i]
                if ans.outcome is not TryOutcome.SOLVED:
                    s["infeasible"] |= ans.outcome is TryOutcome.INFEASIBLE
                    note = f"{att.solver}: {ans.solver_status}"
                    if note not in s["notes"]:  # the Clarabel retries often fail alike
                        s["notes"].append(note)
                s["t"] += ans.seconds
            pending = [i for i in pending if st[i]["done"] is None]
        out = []
        for pt, s in zip(points, st):
            status = (Status.VERIFIED if s["done"] else Status.INFEASIBLE if s["infeasible"]
                      else Status.UNVERIFIED if s["first"] else Status.SOLVER_FAILED)
            rec = s["done"] or s["first"] or {}
            out.append(Solution(status, float(pt.eps), float(pt.rho), notes=tuple(s["notes"]),
                                solve_time=s["t"], **rec))
        return out
