"""The plant (docs/model.md): state-space matrices (3), the nonlinearity (4), the T-S vertices (6).

This module is the single source of the plant matrices: the simulator, the LMI synthesis and
the scipy reference all take them from here.  Functions accept a :class:`PlantParams` whose
leaves are Python floats, numpy or JAX scalars, and return JAX arrays (``np.asarray`` them
for numpy work).  State order: x = [z_s−z_u, z_u−z_r, ż_s, ż_u, F_a, x_v].
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .params import PlantParams

N_STATES = 6


def state_matrix(p: PlantParams, f) -> Float[Array, "6 6"]:
    """A(f) of (3); ``f`` is the value of the nonlinearity (4) [sqrt(Pa)]."""
    aAs2 = p.alpha * p.As**2
    return jnp.array(
        [
            [0.0, 0.0, 1.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [-p.ks / p.ms, 0.0, -p.cs / p.ms, p.cs / p.ms, 1.0 / p.ms, 0.0],
            [p.ks / p.mu, -p.kt / p.mu, p.cs / p.mu, -(p.cs + p.ct) / p.mu, -1.0 / p.mu, 0.0],
            [0.0, 0.0, -aAs2, aAs2, -p.beta, p.gam * p.As * f],
            [0.0, 0.0, 0.0, 0.0, 0.0, -1.0 / p.tau],
        ]
    )


def disturbance_matrix(p: PlantParams) -> Float[Array, "6 1"]:
    """B1 of (3): the road velocity w = ż_r enters the tyre deflection (and tyre damping)."""
    return jnp.array([[0.0], [-1.0], [0.0], [p.ct / p.mu], [0.0], [0.0]])


def input_matrix(p: PlantParams) -> Float[Array, "6 1"]:
    """B2 of (3): the servo-valve voltage drives the spool."""
    return jnp.array([[0.0], [0.0], [0.0], [0.0], [0.0], [p.Kc / p.tau]])


def output_matrix(p: PlantParams) -> Float[Array, "1 6"]:
    """C of (10): sprung-mass acceleration z = C x [m/s²]."""
    return jnp.array([[-p.ks / p.ms, 0.0, -p.cs / p.ms, p.cs / p.ms, 1.0 / p.ms, 0.0]])


def vertex_matrices(p: PlantParams) -> tuple[Float[Array, "6 6"], Float[Array, "6 6"]]:
    """(A1, A2): A(f) at f_min and f_max, the T-S vertices of (6)."""
    return state_matrix(p, p.fmin), state_matrix(p, p.fmax)


def sqrt_argument(p: PlantParams, x5, x6):
    """P_s − sgn(x6)·x5/A_s, the argument of the square root in (4) [Pa].

    The model is valid only while it is positive, i.e. |F_a| < P_s·A_s.  Written with the
    reciprocal 1/A_s (as :func:`membership` and the observed ratios are): a scalar computed
    once instead of a division per member, evaluated four times a step (see
    ``docs/metrics.md``, "Sampling and integration", for the measured gain).
    """
    return p.Ps - jnp.sign(x6) * x5 * (1.0 / p.As)


def nonlinearity(p: PlantParams, x5, x6):
    """f(x5, x6) of (4) [sqrt(Pa)], NaN-free: the argument is floored at zero.

    Where the floor acts the model is invalid; the simulator flags it via :func:`sqrt_argument`.
    The double ``where`` keeps the gradient finite at and below zero.
    """
    arg = sqrt_argument(p, x5, x6)
    positive = arg > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, arg, 1.0)), 0.0)


def membership(p: PlantParams, f):
    """h1 of (5), clipped to [0, 1] outside the T-S region; h2 = 1 − h1."""
    return jnp.clip((p.fmax - f) * (1.0 / (p.fmax - p.fmin)), 0.0, 1.0)
