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
(see :mod:`jaxsusp.criteria`-style builders below, :data:`CRITERIA`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from .errors import InputError, SolverError
from .model import disturbance_matrix, input_matrix, output_matrix, vertex_matrices
from .params import PlantParams, plant_params
from .verify import Verification, verify_certificate

#: Typical magnitudes of x on road (25) [m, m, m/s, m/s, N, m]: the diagonal of T.
DEFAULT_SCALING = np.array([1e-2, 1e-3, 1e-1, 1e-1, 1e2, 1e-5])
#: Strictness of (19) and Q ≻ 0 in scaled coordinates: Φ̃ ⪯ −η·I, Q̃ ⪰ η·I.
ETA = 1e-7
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
        self.base = [self.Q >> ETA * np.eye(6)]
        self.base += [F << -ETA * np.eye(9) for F in self.phi]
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
    return cp.Maximize(t), [F << -t * np.eye(9) for F in P.phi] + [t <= 1.0]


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
    for A, Y in zip(sc.A, P.Y):
        Aa = np.block([[A, np.zeros((6, 2))], [Bw @ sc.C, Aw]])
        Ya = cp.hstack([Y, np.zeros((1, 2))])
        F = phi19_expr(Aa, B1a, B2a, Ca, Qa, Ya, P.par.a * Ya, mu_w, g_w, P.par.b)
        cons.append(F << -ETA * np.eye(11))
    return cp.Minimize(g_w), cons


CRITERIA = {
    "h2": _crit_h2,
    "effort": _crit_effort,
    "margin": _crit_margin,
    "logdet": _crit_logdet,
    "weighted": _crit_weighted,
}
