"""The differentiable tuning loss: a fold over the rollout, in normalised LMI coordinates.

Coordinates: s = sqrt(diag Q₀) [state units] at the start certificate, Q̂ = Q/(s sᵀ) (unit
diagonal), Ŷ = Y/(c_y·s), c_y = rms(Y₀/s); K = c_y·Ŷ Q̂⁻¹/s.  Adam moves (Q̂, Ŷ); the loss sees
K (the certified set is convex in (Q, Y), not in K).

Loss, a mean over the scenarios of a set: the ride objective — W_k-weighted RMS acceleration
(ISO 2631-1, ``objective="wk"``) or plain RMS acceleration (``"rms"``) [m/s²] — plus smooth
penalties on what the search's envelope constrains, in the envelope's own terms:

* the share of time saturated (|u| > u_lim) and the share outside the certificate's premises
  (|F_a| > 800 N or |u| > u_lim/ε), each smoothed by a logistic step of relative width
  ``width`` and penalised ``w·relu(share − (1 − share_margin)·limit)²``: the envelope allows
  1 % of the time, and a quadratic penalty on every overshoot's size (measured: it pulled a
  design that saturated 0.9 % of the time to +30–90 % W_k) is a different, stricter goal;
* peaks: ``w·mean(relu(|v|/limit − (1 − margin))²)`` for travel beyond the rattle space and
  the dynamic tyre load beyond the static load.  The rollout is the simulator's own
(:func:`jaxsusp.rollout.rollout`) with :class:`LossObserver`, in ``jax.checkpoint``-ed blocks
of ~sqrt(n) samples: reverse-mode memory grows like sqrt(n) (XLA temp 0.44 MB at 5 s, 1.0 MB
at 20 s; 38 and 151 MB without).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .comfort import WkFilter, wk_step
from .controllers import FuzzyPDC
from .dynamics import Sample
from .errors import InputError
from .metrics import DEFAULT_DT, Observer, wk_filter_for, check_horizon
from .rollout import rollout
from .solvers import RK4

OBJECTIVES = ("wk", "rms")
#: Loss terms per scenario, in this order: objective², then the four penalties.
TERMS = ("objective", "saturation", "certificate", "travel", "tyre")


@dataclass(frozen=True)
class Weights:
    """Penalty weights (dimensionless) and where the penalties start."""

    sat: float = 1e4  #: on (saturated share beyond its threshold)²
    cert: float = 1e4  #: on (share outside the certificate's premises beyond its threshold)²
    defl: float = 100.0  #: on (|x1| beyond the travel threshold / rattle)²
    tyre: float = 100.0  #: on (k_t·|x2| beyond the tyre threshold / static load)²
    margin: float = 0.05  #: peak penalties start at (1 − margin) × each limit
    max_saturation: float = 0.01  #: the envelope's share of time saturated
    max_cert_violation: float = 0.01  #: the envelope's share of time outside the premises
    share_margin: float = 0.5  #: share penalties start at (1 − share_margin) × each limit
    width: float = 0.02  #: relative width of the logistic step that smooths a share


@dataclass(frozen=True)
class Coords:
    """Normalisation of the LMI variables; ``s`` (6,) [state units], ``c_y`` [V·state units]."""

    s: np.ndarray
    c_y: float

    @staticmethod
    def at(Q: np.ndarray, Y: np.ndarray) -> "Coords":
        s = np.sqrt(np.diag(Q))
        return Coords(s, float(np.sqrt(np.mean((Y / s[None, :]) ** 2))))

    def normalise(self, Q: np.ndarray, Y: np.ndarray) -> dict:
        """Original-coordinate (Q (6,6), Y (2,6)) → optimiser params {"Q", "Y"}."""
        return {"Q": jnp.asarray(Q / np.outer(self.s, self.s)),
                "Y": jnp.asarray(Y / (self.c_y * self.s[None, :]))}

    def original(self, X: dict) -> tuple[np.ndarray, np.ndarray]:
        """Optimiser params → original-coordinate (Q (6,6), Y (2,6))."""
        Q = np.asarray(X["Q"]) * np.outer(self.s, self.s)
        return 0.5 * (Q + Q.T), np.asarray(X["Y"]) * self.c_y * self.s[None, :]

    def gains(self, X: dict):
        """Gains K (2, 6) [V per SI state unit] from params (jnp, differentiable)."""
        return _gains(X, jnp.asarray(self.s), self.c_y)


def _gains(X, s, c_y):
    """K = c_y·Ŷ Q̂⁻¹ / s, Q̂ symmetrised (the gradient w.r.t. Q̂ is then symmetric)."""
    return c_y * jnp.linalg.solve(0.5 * (X["Q"] + X["Q"].T), X["Y"].T).T / s[None, :]


class LossObserver(Observer):
    """Mean-square loss terms over a run (see :data:`TERMS`): objective² in (m/s²)², the
    penalties dimensionless.  The W_k filter state rides along for ``objective="wk"``."""

    weights: Weights = eqx.field(static=True)
    objective: str = eqx.field(static=True)
    wk: WkFilter

    def __init__(self, weights: Weights, objective: str = "wk", dt: float = DEFAULT_DT):
        self.weights, self.objective, self.wk = weights, objective, wk_filter_for(float(dt))

    def init(self):
        return jnp.zeros(np.shape(self.wk.Ad)[0]), jnp.zeros(len(TERMS))

    def update(self, acc, s: Sample):
        state, terms = acc
        state, wk = wk_step(state, s.accel, self.wk)
        a = wk if self.objective == "wk" else s.accel
        w = self.weights
        keep = 1.0 - w.margin
        return state, terms + jnp.stack([
            a**2,
            jax.nn.sigmoid((s.voltage_ratio - 1.0) / w.width),
            jax.nn.sigmoid((s.cert_ratio - 1.0) / w.width),
            jax.nn.relu(s.travel_ratio - keep) ** 2,
            jax.nn.relu(jnp.abs(s.tyre_ratio) - keep) ** 2,
        ])

    def finalize(self, acc, n: int, solver_flags=0):
        return acc[1] / n


def checkpoint_block(n: int) -> int:
    """The divisor of n closest to sqrt(n): the length of a checkpointed block."""
    divs = [d for d in range(1, int(math.isqrt(n)) + 1) if n % d == 0]
    cands = divs + [n // d for d in divs]
    return min(cands, key=lambda d: abs(d - math.sqrt(n)))


def _loss(X, s, c_y, eps, groups, observer, n_steps, blocks, substeps, dt, w: Weights):
    """(mean loss over scenarios, objective per scenario (S,) in group order)."""
    K = _gains(X, s, c_y)
    terms = []
    for (plants, roads), n, b in zip(groups, n_steps, blocks):
        def one(p, r, n=n, b=b):
            return rollout(p, FuzzyPDC(K, eps), r, RK4(substeps), observer, n, dt,
                           checkpoint_block=b)[0]
        terms.append(jax.vmap(one)(plants, roads))
    terms = jnp.concatenate(terms)  # (S, len(TERMS))
    return penalised(terms, w)


def penalised(terms, w: Weights):
    """(mean loss, ride per scenario) from the mean terms (S, len(TERMS)) of each scenario."""
    ride = jnp.sqrt(terms[:, 0] + 1e-18)  # the floor keeps d sqrt finite at a = 0
    keep = 1.0 - w.share_margin
    per = (ride + w.sat * jax.nn.relu(terms[:, 1] - keep * w.max_saturation) ** 2
           + w.cert * jax.nn.relu(terms[:, 2] - keep * w.max_cert_violation) ** 2
           + w.defl * terms[:, 3] + w.tyre * terms[:, 4])
    return jnp.mean(per), ride


_value_and_grad = jax.jit(jax.value_and_grad(_loss, has_aux=True),
                          static_argnames=("n_steps", "blocks", "substeps", "dt", "w"))


class Objective:
    """The tuning loss over a scenario set; :meth:`value_and_grad` w.r.t. the params.

    Scenarios with the same horizon are one vmapped rollout (plant and road paired).
    ``block`` overrides the checkpointed block length (it must divide every horizon's n).
    """

    def __init__(self, scenarios, coords: Coords, eps: float, w: Weights = Weights(),
                 objective: str = "wk", dt: float = DEFAULT_DT, block: int | None = None):
        if objective not in OBJECTIVES:
            raise InputError(f"unknown objective {objective!r}: use {', '.join(OBJECTIVES)}")
        self.coords, self.eps, self.w, self.dt = coords, float(eps), w, float(dt)
        self.observer = LossObserver(w, objective, dt)
        self.labels = [sc.name for sc in scenarios]
        groups, order, n_steps, blocks = [], [], [], []
        for d, idx, plants, roads in scenarios.by_duration():
            n = check_horizon(d, dt)
            b = checkpoint_block(n) if block is None else int(block)
            if n % b:
                raise InputError(f"block {b} must divide the {n} samples of a {d:g} s scenario")
            groups.append((plants, roads))
            order += idx
            n_steps.append(n)
            blocks.append(b)
        self.groups, self.n_steps, self.blocks = tuple(groups), tuple(n_steps), tuple(blocks)
        self._inverse = np.argsort(order)  # group order → the set's order

    def value_and_grad(self, X, substeps: int):
        """((loss, objective per scenario (S,) [m/s²]), grads like X)."""
        (loss, ride), g = _value_and_grad(
            X, jnp.asarray(self.coords.s), self.coords.c_y, self.eps, self.groups, self.observer,
            n_steps=self.n_steps, blocks=self.blocks, substeps=int(substeps), dt=self.dt, w=self.w)
        return (loss, ride[self._inverse]), g
