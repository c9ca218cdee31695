"""Stage-2 criteria of the two-stage design: each returns (objective, extra constraints) over
an :class:`~jaxsusp.lmi.LMIEngine`'s variables (scaled coordinates).

Stage 2 keeps γ ≤ (1 + δ)·γ* of stage 1 and picks the point by one of :data:`CRITERIA`
(:func:`jaxsusp.synthesis.design`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cvxpy as cp
import numpy as np

from .lmi_blocks import blkdiag, phi19_expr, scalar_block, sym

if TYPE_CHECKING:
    from .lmi import LMIEngine



def ride_weight(f_low: float = 1.0, f_high: float = 8.0):
    """Band-pass W(s) = ω_h·s / ((s+ω_l)(s+ω_h)), ≈1 over [f_low, f_high] Hz.

    Returns (A_w (2,2), B_w (2,1), C_w (1,2)), realised with states of similar magnitude.
    """
    wl, wh = 2 * np.pi * f_low, 2 * np.pi * f_high
    w0 = np.sqrt(wl * wh)
    return (np.array([[0.0, w0], [-w0, -(wl + wh)]]), np.array([[0.0], [1.0]]),
            np.array([[0.0, wh]]))


def _crit_h2(E: LMIEngine):
    """min C Q Cᵀ: with x(0)=0, xᵀQ⁻¹x ≤ γ²‖w‖², so γ²·CQCᵀ bounds the H2 norm² and peak z²."""
    return cp.Minimize(E.sc.C @ E.Q @ E.sc.C.T), []


def _crit_effort(E: LMIEngine):
    """min s with K_i Q K_iᵀ ≤ s: bounds the peak voltage |u|² ≤ γ²·s·‖w‖²."""
    s = cp.Variable(nonneg=True)
    return cp.Minimize(s), [sym(cp.bmat([[scalar_block(s), Y], [Y.T, E.Q]])) >> 0 for Y in E.Y]


def _crit_margin(E: LMIEngine):
    """max t with Φ̃_i ⪯ −t·blkdiag(W̃, I): the point deepest inside (19) (scaled coordinates)."""
    t = cp.Variable(nonneg=True)
    W = blkdiag(E.Wt, np.eye(3))
    return cp.Maximize(t), [F << -t * W for F in E.phi] + [t <= 1.0]


def _crit_logdet(E: LMIEngine):
    """max log det Q: a large invariant ellipsoid (room inside (23)).  The supremum is not
    attained (log det grows along Q[0, 0] without bound: :func:`_crit_logdet_travel`), so the
    answer is where the solver stops; it is certified all the same."""
    return cp.Maximize(cp.log_det(E.Q)), []


def _crit_logdet_travel(E: LMIEngine):
    """max log det Q with the ellipsoid's travel inside the rattle space, ρ_p·Q[0, 0] ≤ rattle².

    Plain log det has no maximum: it grows without bound along Q[0, 0] (the suspension-travel
    state x1), about ln 10 per decade of a box on the variables, so its answer is wherever the
    solver stops (ellipsoid travel extents √(ρ_p·Q[0, 0]) of 0.3–250 m at 10 of the demo's
    designs, against a rattle space of 0.08 m).  The bound makes
    the optimum exist and means something: the invariant ellipsoid stays within the travel
    the suspension has.
    """
    return cp.Maximize(cp.log_det(E.Q)), [E.Q[0, 0] <= E.par.x1]


def _crit_weighted(E: LMIEngine, f_low: float = 1.0, f_high: float = 8.0):
    """min γ_w² of (19) for the plant augmented with the ride-band filter W(s) on z.

    Augmented state [x̃; x_w], Q_a = blkdiag(Q̃, Q_w), Y_a = [Ỹ_i, 0], so that the gains
    K_i = Y_i Q⁻¹ are the same as in the unweighted (19) (a common Lyapunov block).
    """
    Aw, Bw, Cw = ride_weight(f_low, f_high)
    sc = E.sc
    Qw = cp.Variable((2, 2), symmetric=True)
    mu_w = cp.Variable(nonneg=True)
    g_w = cp.Variable(nonneg=True)
    Qa = cp.bmat([[E.Q, np.zeros((6, 2))], [np.zeros((2, 6)), Qw]])
    B1a, B2a = np.vstack([sc.B1, np.zeros((2, 1))]), np.vstack([sc.B2, np.zeros((2, 1))])
    Ca = np.hstack([np.zeros((1, 6)), Cw])
    cons = [Qw >> E.eta * np.eye(2)]
    Wa = blkdiag(E.Wt, np.eye(2), np.eye(3))
    for A, Y in zip(sc.A, E.Y):
        Aa = np.block([[A, np.zeros((6, 2))], [Bw @ sc.C, Aw]])
        Ya = cp.hstack([Y, np.zeros((1, 2))])
        F = phi19_expr(Aa, B1a, B2a, Ca, Qa, Ya, E.par.a * Ya, mu_w, g_w, E.par.b)
        cons.append(F << -E.eta * Wa)
    return cp.Minimize(g_w), cons


CRITERIA = {
    "h2": _crit_h2,
    "effort": _crit_effort,
    "margin": _crit_margin,
    "logdet": _crit_logdet,
    "logdet_travel": _crit_logdet_travel,
    "weighted": _crit_weighted,
}

#: Stage-2 default: chosen by the ride comparison on road (25) (see the README's tables).
DEFAULT_CRITERION = "logdet"
#: Stage-2 γ budget: γ ≤ (1 + δ)·γ*.  RMS accel on road (25) at the paper's (0.516, 3.98e-5)
#: with logdet: δ = 0.02 → 0.91, 0.05 → 0.65, 0.1 → 0.48, 0.2 → 0.36, 0.5 → 0.27 m/s².
DEFAULT_DELTA = 0.1
