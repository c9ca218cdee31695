"""The closed-loop vector field and a pure, vmap-friendly RK4 ``step``.

Batching is added from outside with ``jax.vmap``; nothing here knows about batches.
A(f) is affine in f, A(f) = A(0) + γ·A_s·f·e5·e6ᵀ, so the loop uses A(0) from
:func:`jaxsusp.model.state_matrix` and adds the one nonlinear entry.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from .metrics import Sample
from .model import (
    disturbance_matrix, input_matrix, membership, nonlinearity, output_matrix, state_matrix,
)
from .params import PlantParams
from .roads import Road, road_input

#: Ideal-force baselines keep the actuator states still.
_MECHANICAL = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])


class System(NamedTuple):
    """Matrices of one plant, computed once per simulation (not per step)."""

    p: PlantParams
    A0: Float[Array, "6 6"]  #: A(f = 0)
    b1: Float[Array, "6"]
    b2: Float[Array, "6"]
    c: Float[Array, "6"]
    a56: Float[Array, ""]  #: γ·A_s, the coefficient of f·x6 in row 5


def system(p: PlantParams) -> System:
    return System(
        p, state_matrix(p, 0.0), disturbance_matrix(p)[:, 0], input_matrix(p)[:, 0],
        output_matrix(p)[0], p.gam * p.As,
    )


def _ideal_state(sys: System, ctrl, x):
    """For an ideal-force controller, x with x5 replaced by the commanded force."""
    return x.at[4].set(ctrl.force(sys.p, x))


def vector_field(sys: System, ctrl, x: Float[Array, "6"], w) -> Float[Array, "6"]:
    """ẋ of the closed loop at state ``x`` and road velocity ``w`` [m/s]."""
    if not ctrl.hydraulic:
        xe = _ideal_state(sys, ctrl, x)
        return (sys.A0 @ xe + sys.b1 * w) * _MECHANICAL
    f = nonlinearity(sys.p, x[4], x[5])
    u = jnp.clip(ctrl.voltage(sys.p, x), -sys.p.ulim, sys.p.ulim)
    nonlinear = jnp.zeros(6).at[4].set(sys.a56 * f * x[5])
    return sys.A0 @ x + nonlinear + sys.b1 * w + sys.b2 * u


def step(sys: System, ctrl, road: Road, x: Float[Array, "6"], t, h) -> Float[Array, "6"]:
    """One classical RK4 step of size ``h`` [s] from time ``t`` [s]."""
    w0 = road_input(road, t)[1]
    wm = road_input(road, t + 0.5 * h)[1]
    w1 = road_input(road, t + h)[1]
    k1 = vector_field(sys, ctrl, x, w0)
    k2 = vector_field(sys, ctrl, x + 0.5 * h * k1, wm)
    k3 = vector_field(sys, ctrl, x + 0.5 * h * k2, wm)
    k4 = vector_field(sys, ctrl, x + h * k3, w1)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def observe(sys: System, ctrl, road: Road, x: Float[Array, "6"], t) -> Sample:
    """The outputs that metrics and plots use, at state ``x`` and time ``t``."""
    p = sys.p
    zr = road_input(road, t)[0]
    if ctrl.hydraulic:
        force = x[4]
        u = ctrl.voltage(p, x)
        # SPEC §1: the model holds only while |F_a| < P_s·A_s, whatever the sign of x6.
        arg = p.Ps - jnp.abs(x[4]) / p.As
        accel = sys.c @ x
    else:
        xe = _ideal_state(sys, ctrl, x)
        force = xe[4]
        u = 0.0 * force
        arg = p.Ps + 0.0 * force  # an ideal force has no square root to leave
        accel = sys.c @ xe
    f = nonlinearity(p, x[4], x[5])
    return Sample(
        accel=accel,
        zs=x[0] + x[1] + zr,
        deflection=x[0],
        tyre_load=p.kt * x[1],
        force=force,
        voltage=u,
        saturated=jnp.abs(u) > p.ulim,
        outside_ts=jnp.abs(force) > p.force_region,
        sqrt_arg=arg,
        f=f,
        h1=membership(p, f),
        finite=jnp.all(jnp.isfinite(x)),
    )
