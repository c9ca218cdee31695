"""Fuzzy H∞ state-feedback synthesis by LMIs (19) and (23) of Du & Zhang (SPEC §5, issue 3).

For a priori (ε, ρ_p): find Q ≻ 0, Y1, Y2, μ = 1/ϵ > 0 and g = γ² with (19) and (23) at both
T-S vertices; K_i = Y_i Q⁻¹.  With μ = 1/ϵ (Lemma 1's scalar) every block is linear in
(Q, Y_i, μ, g), and ε enters only through the coefficients (1+ε)/2, (2/(1−ε))² and
(u_lim/ε)²/ρ_p, which are cvxpy Parameters: a new (ε, ρ_p) re-solves without re-compiling.

Scaling.  In SI units the entries span 1e-3 … 1e9 and Clarabel fails.  The LMIs are posed in
x = T·x̃ with T = diag(typical magnitudes): Ã = T⁻¹AT, B̃ = T⁻¹B, C̃ = CT, Q = T·Q̃·T, Y = Ỹ·T.
That is a congruence, so the certificate is the same; :mod:`jaxsusp.verify` checks it back in
original coordinates.

Two stages (SPEC §5: γ* is nearly flat in (ε, ρ_p) and the min-γ point rides badly):
stage 1 minimises γ²; stage 2 keeps γ ≤ (1+δ)·γ* and picks the point by a ride criterion
(:data:`CRITERIA`).  Default: max log det Q at δ = 0.1, the only one of five criteria that
beat paper24 on road (25) (RMS 0.48 vs 0.61 m/s² at (0.516, 3.98e-5); h2 1.42, effort 1.70,
margin 1.91, weighted 1.93, min-γ 1.93).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from .errors import InputError, SolverError
from .model import disturbance_matrix, input_matrix, output_matrix, vertex_matrices
from .params import PlantParams, plant_params
from .verify import Verification, verify_certificate

#: Diagonal of T [m, m, m/s, m/s, N, m].  Chosen by trial among magnitudes of x on road (25)
#: (1e-2, 1e-3, 0.1, 0.1, 1e2, 1e-5 and neighbours): this one gave verified points and the
#: lowest γ* across the paper's (ε, ρ_p); larger ones let Clarabel stop on violated points.
DEFAULT_SCALING = np.array([1e-2, 1e-3, 1.0, 1.0, 1e3, 1e-3])
#: Strictness of (19) and Q ≻ 0: Φ ⪯ −η·blkdiag(W, I), Q ⪰ η·W, with W = diag(REF_SCALING²)
#: fixed in ORIGINAL coordinates, so that every scaling T poses the same problem (without a
#: margin the min-γ problem has no attained optimum and Clarabel fails).
ETA = 1e-7
REF_SCALING = DEFAULT_SCALING.copy()
#: (23) is posed with (u_lim/ε)² shrunk by this factor, so rounding cannot break it.
TIGHTEN_23 = 1e-6
SOLVERS = ("CLARABEL", "SCS")


@dataclass(frozen=True)
class PlantLMIData:
    """Plant matrices of SPEC §1 as numpy, taken from :mod:`jaxsusp.model` (never copied)."""

    A: tuple[np.ndarray, np.ndarray]  #: vertices A1, A2 (6, 6) at f_min, f_max
    B1: np.ndarray  #: (6, 1) road velocity w [m/s]
    B2: np.ndarray  #: (6, 1) servo voltage u [V]
    C: np.ndarray  #: (1, 6) sprung acceleration z [m/s²]
    ulim: float  #: voltage limit [V]


def plant_data(p: PlantParams | None = None) -> PlantLMIData:
    p = plant_params() if p is None else p
    A1, A2 = (np.asarray(A, float) for A in vertex_matrices(p))
    return PlantLMIData((A1, A2), np.asarray(disturbance_matrix(p), float),
                        np.asarray(input_matrix(p), float), np.asarray(output_matrix(p), float),
                        float(p.ulim))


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
# cvxpy assembly (scaled coordinates)


def _sym(M):
    """Symmetric part: cvxpy PSD constraints need an expression it knows to be symmetric."""
    return 0.5 * (M + M.T)


def _blkdiag(*blocks):
    n = sum(b.shape[0] for b in blocks)
    out, k = np.zeros((n, n)), 0
    for b in blocks:
        out[k : k + b.shape[0], k : k + b.shape[0]] = b
        k += b.shape[0]
    return out


def _s(x):
    """A cvxpy scalar as a 1×1 block."""
    return cp.reshape(x, (1, 1), order="C")


def phi19_expr(A, B1, B2, C, Q, Y, aY, mu, g, b):
    """Φ of (19) as a cvxpy expression, (6+3)×(6+3) in the coordinates of A.

    ``aY`` is (1+ε)/2·Y (passed separately so that certification, where Y = K·Q, stays DPP);
    ``b`` = (2/(1−ε))² multiplies μ = 1/ϵ; ``g`` = γ².  Works for augmented plants too
    (A n×n, B1 n×1, B2 n×1, C 1×n, Q n×n, Y 1×n).
    """
    z = np.zeros((1, 1))
    M11 = A @ Q + Q @ A.T + aY.T @ B2.T + B2 @ aY + mu * (B2 @ B2.T)
    return _sym(cp.bmat([
        [M11, Y.T, Q @ C.T, B1],
        [Y, -b * _s(mu), z, z],
        [C @ Q, z, -np.eye(1), z],
        [B1.T, z, z, -_s(g)],
    ]))


def lmi23_expr(Q, Y, c):
    """(23) multiplied through by ρ_p: [[c, Y], [Yᵀ, Q]] ⪰ 0 with c = (u_lim/ε)²/ρ_p.

    Equivalent to (23) by the Schur complement (both say Y Q⁻¹ Yᵀ ≤ (u_lim/ε)²/ρ_p), and
    keeps ρ_p (1e-5 … 1e8) out of the matrix, in one scalar Parameter.
    """
    return _sym(cp.bmat([[_s(c), Y], [Y.T, Q]]))


@dataclass(frozen=True)
class Scaled:
    """The plant in x = T·x̃: Ã_i = T⁻¹A_iT, B̃ = T⁻¹B, C̃ = C·T.  ``T`` is the (6,) diagonal."""

    T: np.ndarray
    A: tuple[np.ndarray, np.ndarray]
    B1: np.ndarray
    B2: np.ndarray
    C: np.ndarray


def scale_plant(d: PlantLMIData, T) -> Scaled:
    T = np.asarray(DEFAULT_SCALING if T is None else T, dtype=float).reshape(6)
    if not (np.all(np.isfinite(T)) and np.all(T > 0)):
        raise InputError(f"scaling must be 6 positive finite numbers, got {T}")
    Ti = 1.0 / T
    return Scaled(T, tuple(Ti[:, None] * A * T[None, :] for A in d.A), Ti[:, None] * d.B1,
                  Ti[:, None] * d.B2, d.C * T[None, :])


class _Params:
    """The (ε, ρ_p)-dependent coefficients, shared by every problem built on them."""

    def __init__(self):
        self.a = cp.Parameter(nonneg=True, name="a")  # (1+ε)/2
        self.b = cp.Parameter(nonneg=True, name="b")  # (2/(1−ε))²
        self.c = cp.Parameter(nonneg=True, name="c")  # (u_lim/ε)²/ρ_p, slightly tightened
        self.g_cap = cp.Parameter(nonneg=True, name="g_cap")  # stage-2 bound on γ²

    def set(self, eps: float, rho: float, ulim: float) -> None:
        self.a.value = 0.5 * (1.0 + eps)
        self.b.value = (2.0 / (1.0 - eps)) ** 2
        self.c.value = (ulim / eps) ** 2 / rho * (1.0 - TIGHTEN_23)


def ride_weight(f_low: float = 1.0, f_high: float = 8.0):
    """Band-pass W(s) = ω_h·s / ((s+ω_l)(s+ω_h)), ≈1 over [f_low, f_high] Hz.

    Returns (A_w (2,2), B_w (2,1), C_w (1,2)), realised with states of similar magnitude.
    """
    wl, wh = 2 * np.pi * f_low, 2 * np.pi * f_high
    w0 = np.sqrt(wl * wh)
    return (np.array([[0.0, w0], [-w0, -(wl + wh)]]), np.array([[0.0], [1.0]]),
            np.array([[0.0, wh]]))


class LMIProblem:
    """(19) and (23) for one plant, compiled once; :meth:`solve_stage1` / :meth:`solve_stage2`.

    Decision variables live in scaled coordinates (``Q``, ``Y``, ``mu``, ``g``); read the
    certificate in original coordinates with :meth:`certificate`.
    """

    def __init__(self, p: PlantParams | None = None, scaling=None):
        self.data = plant_data(p)
        self.sc = scale_plant(self.data, scaling)
        self.par = _Params()
        sc, par = self.sc, self.par
        self.Q = cp.Variable((6, 6), symmetric=True, name="Q")
        self.Y = [cp.Variable((1, 6), name=f"Y{i + 1}") for i in range(2)]
        self.mu = cp.Variable(nonneg=True, name="mu")
        self.g = cp.Variable(nonneg=True, name="g")
        self.phi = [phi19_expr(A, sc.B1, sc.B2, sc.C, self.Q, Y, par.a * Y, self.mu, self.g, par.b)
                    for A, Y in zip(sc.A, self.Y)]
        # The margin weight W in scaled coordinates: T⁻¹·W·T⁻¹ (diagonal).
        Wt = np.diag((REF_SCALING / sc.T) ** 2)
        self.Wt = Wt
        self.base = [self.Q >> ETA * Wt]
        self.base += [F << -ETA * _blkdiag(Wt, np.eye(3)) for F in self.phi]
        self.base += [lmi23_expr(self.Q, Y, par.c) >> 0 for Y in self.Y]
        self.stage1 = cp.Problem(cp.Minimize(self.g), self.base)
        self._stage2: dict[str, cp.Problem] = {}

    def stage2(self, criterion: str) -> cp.Problem:
        """The stage-2 problem of ``criterion`` (built on first use, then cached)."""
        if criterion not in self._stage2:
            if criterion not in CRITERIA:
                raise InputError(f"unknown criterion {criterion!r}; known: {', '.join(CRITERIA)}")
            objective, extra = CRITERIA[criterion](self)
            self._stage2[criterion] = cp.Problem(objective, self.base + [self.g <= self.par.g_cap]
                                                 + extra)
        return self._stage2[criterion]

    def certificate(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(Q (6,6), Y (2,6), μ, γ) in original coordinates: Q = T Q̃ T, Y = Ỹ T."""
        T = self.sc.T
        Qt = self.Q.value
        Q = T[:, None] * 0.5 * (Qt + Qt.T) * T[None, :]
        Y = np.vstack([Y.value * T[None, :] for Y in self.Y])
        return Q, Y, float(self.mu.value), float(np.sqrt(max(self.g.value, 0.0)))


# ---------------------------------------------------------------------------------------------
# Stage-2 criteria: each returns (objective, extra constraints) on an LMIProblem's variables.


def _crit_h2(P: LMIProblem):
    """min C Q Cᵀ: with x(0)=0, xᵀQ⁻¹x ≤ γ²‖w‖², so γ²·CQCᵀ bounds the H2 norm² and peak z²."""
    return cp.Minimize(P.sc.C @ P.Q @ P.sc.C.T), []


def _crit_effort(P: LMIProblem):
    """min s with K_i Q K_iᵀ ≤ s: bounds the peak voltage |u|² ≤ γ²·s·‖w‖²."""
    s = cp.Variable(nonneg=True)
    return cp.Minimize(s), [_sym(cp.bmat([[_s(s), Y], [Y.T, P.Q]])) >> 0 for Y in P.Y]


def _crit_margin(P: LMIProblem):
    """max t with Φ̃_i ⪯ −t·I: the point deepest inside (19) (scaled coordinates)."""
    t = cp.Variable(nonneg=True)
    W = _blkdiag(P.Wt, np.eye(3))
    return cp.Maximize(t), [F << -t * W for F in P.phi] + [t <= 1.0]


def _crit_logdet(P: LMIProblem):
    """max log det Q: the largest invariant ellipsoid (the most room inside (23))."""
    return cp.Maximize(cp.log_det(P.Q)), []


def _crit_weighted(P: LMIProblem, f_low: float = 1.0, f_high: float = 8.0):
    """min γ_w² of (19) for the plant augmented with the ride-band filter W(s) on z.

    Augmented state [x̃; x_w], Q_a = blkdiag(Q̃, Q_w), Y_a = [Ỹ_i, 0], so that the gains
    K_i = Y_i Q⁻¹ are the same as in the unweighted (19) (a common Lyapunov block).
    """
    Aw, Bw, Cw = ride_weight(f_low, f_high)
    sc = P.sc
    Qw = cp.Variable((2, 2), symmetric=True)
    mu_w = cp.Variable(nonneg=True)
    g_w = cp.Variable(nonneg=True)
    Qa = cp.bmat([[P.Q, np.zeros((6, 2))], [np.zeros((2, 6)), Qw]])
    B1a, B2a = np.vstack([sc.B1, np.zeros((2, 1))]), np.vstack([sc.B2, np.zeros((2, 1))])
    Ca = np.hstack([np.zeros((1, 6)), Cw])
    cons = [Qw >> ETA * np.eye(2)]
    Wa = _blkdiag(P.Wt, np.eye(2), np.eye(3))
    for A, Y in zip(sc.A, P.Y):
        Aa = np.block([[A, np.zeros((6, 2))], [Bw @ sc.C, Aw]])
        Ya = cp.hstack([Y, np.zeros((1, 2))])
        F = phi19_expr(Aa, B1a, B2a, Ca, Qa, Ya, P.par.a * Ya, mu_w, g_w, P.par.b)
        cons.append(F << -ETA * Wa)
    return cp.Minimize(g_w), cons


CRITERIA = {
    "h2": _crit_h2,
    "effort": _crit_effort,
    "margin": _crit_margin,
    "logdet": _crit_logdet,
    "weighted": _crit_weighted,
}

#: Stage-2 default: chosen by the ride comparison of issue 3 (see README / closing note).
DEFAULT_CRITERION = "logdet"
#: Stage-2 γ budget: γ ≤ (1 + δ)·γ*.  RMS accel on road (25) at the paper's (0.516, 3.98e-5)
#: with logdet: δ = 0.02 → 0.91, 0.05 → 0.65, 0.1 → 0.48, 0.2 → 0.36, 0.5 → 0.27 m/s².
DEFAULT_DELTA = 0.1
_OK = ("optimal", "optimal_inaccurate")
#: Tries per solver name.  Clarabel's exponential cone (logdet) sometimes stops with a
#: NumericalError at default settings and converges with shorter steps, without
#: equilibration or at looser tolerances; every answer is
#: verified anyway.  SCS (first order) rarely verifies here; it is the last resort.
_TRIES = {
    "CLARABEL": [("CLARABEL", {}),
                 ("CLARABEL", {"max_step_fraction": 0.9}),
                 ("CLARABEL", {"equilibrate_enable": False}),
                 ("CLARABEL", {"tol_gap_rel": 1e-4, "tol_gap_abs": 1e-4, "tol_feas": 1e-6})],
    "SCS": [("SCS", {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 10000})],
}


def _try_solve(prob: cp.Problem, solver: str, opts: dict) -> str:
    """Solve; return the cvxpy status, or 'solver_error: …' when the solver gives up."""
    try:
        with warnings.catch_warnings():  # "may be inaccurate": the verification decides
            warnings.simplefilter("ignore")
            prob.solve(solver=solver, **opts)
    except cp.error.SolverError as e:
        return "solver_error" if "failed" in str(e) else f"solver_error: {str(e)[:80]}"
    return str(prob.status)


@dataclass(frozen=True)
class DesignResult:
    """One design (or certification): gains, certificate in original coordinates, checks.

    ``feasible`` is true only when the independent :mod:`jaxsusp.verify` check passed.
    ``K`` (2, 6) [V per SI state unit]; ``Q`` (6, 6); ``Y`` (2, 6); ``gamma`` is the certified
    L2 gain bound from w [m/s] to z [m/s²]; ``gamma_star`` the stage-1 minimum.
    """

    eps: float
    rho: float
    status: str
    feasible: bool
    gamma: float | None = None
    gamma_star: float | None = None
    K: np.ndarray | None = None
    Q: np.ndarray | None = None
    Y: np.ndarray | None = None
    mu: float | None = None
    criterion: str = "min_gamma"
    delta: float = 0.0
    solver: str = ""
    solve_time: float = 0.0
    verification: Verification | None = None
    reason: str = ""
    stage1_K: np.ndarray | None = field(default=None, repr=False)

    @property
    def verified(self) -> bool:
        return bool(self.verification is not None and self.verification.ok)

    def gains_json(self) -> dict:
        """A gains file (SPEC §6) with the design's provenance; raises if there are no gains."""
        from .controllers import gains_json

        if self.K is None:
            raise SolverError(f"no gains: design at eps={self.eps}, rho={self.rho} {self.status}")
        return gains_json(self.K, eps=self.eps, rho=self.rho, gamma=self.gamma,
                          criterion=self.criterion, verified=self.verified)

    def as_dict(self) -> dict:
        """The JSON of ``jaxsusp design`` (SPEC §6 keys plus extras)."""
        v = self.verification
        return {
            "eps": self.eps, "rho": self.rho, "status": self.status, "feasible": self.feasible,
            "gamma": self.gamma, "gamma_star": self.gamma_star,
            "K1": None if self.K is None else self.K[0].tolist(),
            "K2": None if self.K is None else self.K[1].tolist(),
            "verified": self.verified, "criterion": self.criterion, "delta": self.delta,
            "solver": self.solver, "solve_time": self.solve_time, "reason": self.reason,
            "mu": self.mu, "margins": None if v is None else _finite(v.as_dict()),
        }

    def __str__(self) -> str:
        head = (f"design eps={self.eps:g} rho={self.rho:g}: {self.status}, "
                f"feasible={self.feasible}, verified={self.verified}")
        if self.K is None:
            return head + (f"\n  reason: {self.reason}" if self.reason else "")
        v = self.verification
        rows = [head,
                f"  gamma = {self.gamma:.6g} (gamma* = {self.gamma_star or float('nan'):.6g}, "
                f"criterion {self.criterion}, delta {self.delta:g})"]
        rows += [f"  K{i + 1} = [" + ", ".join(f"{k:.6g}" for k in self.K[i]) + "]" for i in range(2)]
        if v is not None:
            rows.append(f"  margins: (19) {v.margin19:.3g}  (23) {v.margin23:.3g}  Q {v.margin_q:.3g}"
                        f"  max Re eig {v.max_real_eig:.3g}  swept Hinf {v.hinf:.6g}")
        rows.append(f"  solver {self.solver}, {self.solve_time * 1e3:.1f} ms")
        if self.reason:
            rows.append(f"  note: {self.reason}")
        return "\n".join(rows)


def _finite(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def _gains(Q: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """K_i = Y_i Q⁻¹ as a (2, 6) array (Q symmetric, so solve Q·K_iᵀ = Y_iᵀ)."""
    return np.linalg.solve(Q, Y.T).T


class _Solves:
    """Solver fallback plus verification, shared by design and certification."""

    data: PlantLMIData

    def _run(self, prob: cp.Problem, eps: float, rho: float, solver: str, check_hinf: bool):
        """(status, solver, Verification | None, certificate | None, notes) of the best try.

        Tries Clarabel, then SCS (or only ``solver``); stops at the first verified answer.
        """
        order = SOLVERS if solver in (None, "auto") else (solver.upper(),)
        if order[0] not in SOLVERS:
            raise InputError(f"unknown solver {solver!r}; use auto, {', '.join(SOLVERS)}")
        d, notes, best = self.data, [], None
        tries = [(s, t) for name in order for s, t in _TRIES[name]]
        for s, opts in tries:
            status = _try_solve(prob, s, opts)
            if status in _OK and self.Q.value is not None:
                cert = self.certificate()
                v = verify_certificate(d.A, d.B1, d.B2, d.C, d.ulim, *cert, eps, rho,
                                       check_hinf=check_hinf)
                if v.ok:
                    return status, s, v, cert, notes
                notes.append(f"{s}: {status} but not verified ({v.reason})")
                best = best or (status, s, v, cert)
            elif f"{s}: {status}" not in notes:
                notes.append(f"{s}: {status}")
                best = best or (status, s, None, None)
        return (*best, notes)


class DesignProblem(LMIProblem, _Solves):
    """The two-stage design of issue 3 on one plant; build once, call :meth:`design` often."""

    def design(self, eps: float, rho: float, criterion: str = DEFAULT_CRITERION,
               delta: float = DEFAULT_DELTA, solver: str = "auto",
               check_hinf: bool = True) -> DesignResult:
        """Stage 1: min γ²; stage 2 (unless ``criterion='min_gamma'``): γ ≤ (1+δ)γ*, min criterion.

        Never raises for an infeasible or numerically failed (ε, ρ_p): the result says so.
        """
        eps, rho = check_eps_rho(eps, rho)
        if criterion != "min_gamma" and criterion not in CRITERIA:
            raise InputError(f"unknown criterion {criterion!r}; use min_gamma, {', '.join(CRITERIA)}")
        if not (np.isfinite(delta) and delta >= 0):
            raise InputError(f"delta must be a finite number >= 0, got {delta}")
        t0 = time.perf_counter()
        self.par.set(eps, rho, self.data.ulim)
        st, s, v, cert, notes = self._run(self.stage1, eps, rho, solver, check_hinf)
        common = dict(eps=eps, rho=rho, criterion=criterion, delta=delta)
        if v is None or not v.ok:
            status = ("infeasible" if any("infeasible" in n for n in notes)
                      else "unverified" if v else "solver_failed")
            return DesignResult(status=status, feasible=False, solver=s, verification=v,
                                solve_time=time.perf_counter() - t0, reason="; ".join(notes),
                                gamma=None if cert is None else cert[3], **common)
        gamma_star, K1 = cert[3], _gains(cert[0], cert[1])
        stage1 = dict(status=st, feasible=True, gamma=gamma_star, gamma_star=gamma_star, K=K1,
                      Q=cert[0], Y=cert[1], mu=cert[2], solver=s, verification=v, stage1_K=K1)
        if criterion == "min_gamma":
            return DesignResult(solve_time=time.perf_counter() - t0, reason="; ".join(notes),
                                **stage1, **{**common, "delta": 0.0})
        self.par.g_cap.value = ((1.0 + delta) * gamma_star) ** 2
        st2, s2, v2, cert2, notes2 = self._run(self.stage2(criterion), eps, rho, solver, check_hinf)
        if v2 is None or not v2.ok:  # keep the verified stage-1 point, and say why
            stage1["status"] = f"{st} (stage 2 failed: {'; '.join(notes2)})"
            return DesignResult(solve_time=time.perf_counter() - t0, **stage1,
                                **{**common, "criterion": "min_gamma"},
                                reason=f"stage 2 {criterion} failed")
        return DesignResult(status=st2, feasible=True, gamma=cert2[3], gamma_star=gamma_star,
                            K=_gains(cert2[0], cert2[1]), Q=cert2[0], Y=cert2[1], mu=cert2[2],
                            solver=s2, verification=v2, solve_time=time.perf_counter() - t0,
                            reason="; ".join(notes + notes2), stage1_K=K1, **common)


class CertifyProblem(_Solves):
    """(19) and (23) with the gains fixed, Y_i = K_i·Q: min γ² over (Q, μ); compiled once."""

    def __init__(self, p: PlantParams | None = None, scaling=None):
        self.data = plant_data(p)
        self.sc = sc = scale_plant(self.data, scaling)
        self.par = par = _Params()
        # K̃ = K·T in scaled coordinates, and (1+ε)/2·K̃, as Parameters (keeps the problem DPP).
        self.Kt = [cp.Parameter((1, 6), name=f"K{i + 1}") for i in range(2)]
        self.aKt = [cp.Parameter((1, 6), name=f"aK{i + 1}") for i in range(2)]
        self.Q = cp.Variable((6, 6), symmetric=True, name="Q")
        self.mu = cp.Variable(nonneg=True, name="mu")
        self.g = cp.Variable(nonneg=True, name="g")
        Wt = np.diag((REF_SCALING / sc.T) ** 2)
        cons = [self.Q >> ETA * Wt]
        for A, K, aK in zip(sc.A, self.Kt, self.aKt):
            F = phi19_expr(A, sc.B1, sc.B2, sc.C, self.Q, K @ self.Q, aK @ self.Q, self.mu,
                           self.g, par.b)
            cons += [F << -ETA * _blkdiag(Wt, np.eye(3)), lmi23_expr(self.Q, K @ self.Q, par.c) >> 0]
        self.problem = cp.Problem(cp.Minimize(self.g), cons)

    def certificate(self):
        T = self.sc.T
        Q = T[:, None] * 0.5 * (self.Q.value + self.Q.value.T) * T[None, :]
        Y = self._K @ Q
        return Q, Y, float(self.mu.value), float(np.sqrt(max(self.g.value, 0.0)))

    def certify(self, K1, K2, eps: float, rho: float, solver: str = "auto") -> DesignResult:
        """Is (K1, K2) certified by (19), (23) at (ε, ρ_p)?  ``feasible`` = certified (verified)."""
        from .controllers import gains_array

        eps, rho = check_eps_rho(eps, rho)
        self._K = gains_array(list(np.ravel(K1)), list(np.ravel(K2)))
        t0 = time.perf_counter()
        self.par.set(eps, rho, self.data.ulim)
        for i in range(2):
            self.Kt[i].value = self._K[i : i + 1] * self.sc.T[None, :]
            self.aKt[i].value = self.par.a.value * self.Kt[i].value
        st, s, v, cert, notes = self._run(self.problem, eps, rho, solver, True)
        ok = v is not None and v.ok
        return DesignResult(eps=eps, rho=rho, status=st, feasible=ok,
                            gamma=None if cert is None else cert[3], K=self._K,
                            Q=None if cert is None else cert[0], Y=None if cert is None else cert[1],
                            mu=None if cert is None else cert[2], criterion="certify", solver=s,
                            verification=v, solve_time=time.perf_counter() - t0,
                            reason="; ".join(notes))


_CACHE: dict = {}


def _cached(cls, p, scaling):
    key = (cls.__name__, repr(p), None if scaling is None else tuple(np.ravel(scaling)))
    if key not in _CACHE:
        _CACHE[key] = cls(p, scaling)
    return _CACHE[key]


def design(eps: float, rho: float, criterion: str = DEFAULT_CRITERION,
           delta: float = DEFAULT_DELTA, p: PlantParams | None = None, scaling=None,
           solver: str = "auto") -> DesignResult:
    """Two-stage fuzzy H∞ design at (ε, ρ_p); the compiled problem is cached per plant/scaling."""
    return _cached(DesignProblem, p, scaling).design(eps, rho, criterion, delta, solver)


def certify(K1, K2, eps: float, rho: float, p: PlantParams | None = None, scaling=None,
            solver: str = "auto") -> DesignResult:
    """Certify fixed gains K1, K2 (6 numbers each) at (ε, ρ_p): ``.feasible`` and ``.gamma``."""
    return _cached(CertifyProblem, p, scaling).certify(K1, K2, eps, rho, solver)
