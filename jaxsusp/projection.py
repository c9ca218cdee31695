"""Projection onto the certified set of (19), (23), Q ≻ 0, γ ≤ budget: the tuner's step back.

The certified set is convex in (Q, Y1, Y2, μ, γ²) at fixed (ε, ρ_p), not in K, so gradient
tuning moves (Q, Y) and projects each step back (:mod:`jaxsusp.tune`):

    min  Σ (m_Q ⊙ (Q̂ − Q̂_target))² + Σ (m_Y ⊙ (Ŷ − Ŷ_target))²  over the LMI set,

in the caller's normalised coordinates Q̂ = Q/(s sᵀ), Ŷ = Y/(c_y·s) (s (6,) [state units],
c_y [V·state units]), with m = √metric entry by entry (Adam's preconditioner, so that the
projected step stays a descent direction).  It is a client of :class:`jaxsusp.lmi.LMIEngine`
(free gains) and inherits its verified-solve policy, without the swept H∞ check (the tuner
certifies every kept point with :func:`jaxsusp.synthesis.certify`, which sweeps).

Strictness.  A projection lands ON the boundary of the set, where the synthesis' margins
(η = 1e-7, (23) tightened by 1e-6) leave Clarabel's rounding visible: at paper24 it returned
"optimal" points whose (19) margin was +1.6e-8, which the verification rightly rejects.  So
the projection is posed strictly inside: η_p = :data:`ETA_PROJ` and (23) tightened by
:data:`TIGHTEN_PROJ`; with η_p = 1e-3 every trial projection verified.

Scaling.  The SDP is posed in x = diag(scaling)·x̃, normally the caller's s: in the
synthesis' default scaling the weighted objective spanned ~1e9 and Clarabel's "optimal"
projections moved a feasible point by 0.1 (in Q̂ units); in x = diag(s)·x̃ by 1e-5.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from .lmi import LMIEngine, LMIPoint
from .params import PlantParams

ETA_PROJ = 1e-3
TIGHTEN_PROJ = 1e-4
#: The γ cap standing for "no budget" (γ ≤ 1000): keeps the SDP bounded.
GAMMA_UNBOUNDED = 1000.0


class Projector:
    """The projection SDP for one plant and scaling T (6,), compiled once; call it often."""

    def __init__(self, p: PlantParams | None = None, scaling=None, backend="cvxpy"):
        self.engine = E = LMIEngine(p, scaling, eta=ETA_PROJ, tighten=TIGHTEN_PROJ,
                                    backend=backend)
        # Weights and targets on the solver's scaled variables (set per call).
        self.Wq, self.Wy = cp.Parameter((6, 6), nonneg=True), cp.Parameter((2, 6), nonneg=True)
        self.Qt, self.Yt = cp.Parameter((6, 6)), cp.Parameter((2, 6))

        def build(E):
            Y = cp.vstack(E.Y)
            return cp.Minimize(cp.sum_squares(cp.multiply(self.Wq, E.Q) - self.Qt)
                               + cp.sum_squares(cp.multiply(self.Wy, Y) - self.Yt)), []

        self.form = E.problem("projection", build, gamma_cap=True)
        self.solves = 0  #: verified-solve calls made

    @property
    def problem(self) -> cp.Problem:
        return self.form.problem

    def point(self, Qhat_target, Yhat_target, s, c_y, eps, rho, gamma_budget,
              metric_Q=None, metric_Y=None) -> LMIPoint:
        """The :class:`LMIPoint` of one projection (arguments as :meth:`__call__`)."""
        T = self.engine.T
        s = np.asarray(s, float).reshape(6)
        # Q̂ = Q̃·T Tᵀ/(s sᵀ), Ŷ = Ỹ·T/(c_y s): weights on the solver's scaled variables.
        mq = np.ones((6, 6)) if metric_Q is None else np.sqrt(np.asarray(metric_Q, float))
        my = np.ones((2, 6)) if metric_Y is None else np.sqrt(np.asarray(metric_Y, float))
        mq = 0.5 * (mq + mq.T)
        Qt = np.asarray(Qhat_target, float)
        values = {self.Wq: mq * np.outer(T, T) / np.outer(s, s),
                  self.Wy: my * T[None, :] / (c_y * s[None, :]),
                  self.Qt: mq * 0.5 * (Qt + Qt.T),
                  self.Yt: my * np.asarray(Yhat_target, float)}
        cap = GAMMA_UNBOUNDED if gamma_budget is None else float(gamma_budget)
        return LMIPoint(eps, rho, gamma_cap=cap, values=values)

    def __call__(self, Qhat_target, Yhat_target, s, c_y: float, eps: float, rho: float,
                 gamma_budget: float | None, metric_Q=None, metric_Y=None):
        """Verified (Q (6,6), Y (2,6), μ, γ) in original coordinates nearest the target, or None.

        ``Qhat_target`` (6,6) and ``Yhat_target`` (2,6) are in the normalised coordinates
        above; ``metric_Q`` (6,6), ``metric_Y`` (2,6) positive (Adam's sqrt(ν̂) + ε, the square
        root is taken here); ``gamma_budget`` None means γ ≤ 1000.  Y = K·Q with the K that the
        verification checked; γ carries the engine's deliberate margin.
        """
        pt = self.point(Qhat_target, Yhat_target, s, c_y, eps, rho, gamma_budget, metric_Q,
                        metric_Y)
        self.solves += 1
        sol = self.engine.solve(self.form, pt, check_hinf=False)
        return (sol.Q, sol.Y, sol.mu, sol.gamma) if sol.verified else None


_PROJECTORS: dict = {}


def projector_for(p: PlantParams, scaling=None) -> Projector:
    """A cached :class:`Projector` per plant and scaling (rounded in log to 1e-6)."""
    key = (repr(p), None if scaling is None else tuple(np.round(np.log(scaling), 6)))
    if key not in _PROJECTORS:
        _PROJECTORS[key] = Projector(p, scaling)
    return _PROJECTORS[key]
