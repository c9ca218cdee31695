"""The closed-loop vector field and the outputs observed along a run; pure and vmap-friendly.

Batching is added from outside with ``jax.vmap``; nothing here knows about batches or about
the integrator (:mod:`jaxsusp.solvers`).  A(f) is affine in f,
A(f) = A(0) + γ·A_s·f·e5·e6ᵀ, so the loop uses A(0) from :func:`jaxsusp.model.state_matrix`
and adds the one nonlinear entry.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .controllers import Controller, IdealForce
from .model import (
    disturbance_matrix, input_matrix, membership, nonlinearity, output_matrix, state_matrix,
)
from .params import PlantParams, static_tyre_load
from .roads import Road, road_input

#: Ideal-force baselines keep the actuator states still (numpy: nothing is created on a
#: JAX device at import).
_MECHANICAL = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])


class PlantMatrices(NamedTuple):
    """Matrices of one plant, computed once per simulation (not per step)."""

    p: PlantParams
    A0: Float[Array, "6 6"]  #: A(f = 0)
    b1: Float[Array, "6"]
    b2: Float[Array, "6"]
    c: Float[Array, "6"]
    a56: Float[Array, ""]  #: γ·A_s, the coefficient of f·x6 in row 5


def plant_matrices(p: PlantParams) -> PlantMatrices:
    return PlantMatrices(
        p, state_matrix(p, 0.0), disturbance_matrix(p)[:, 0], input_matrix(p)[:, 0],
        output_matrix(p)[0], p.gam * p.As,
    )


def _ideal_state(m: PlantMatrices, ctrl: IdealForce, x):
    """For an ideal-force controller, x with x5 replaced by the commanded force."""
    return x.at[4].set(ctrl.force(m.p, x))


def vector_field(m: PlantMatrices, ctrl: Controller, x: Float[Array, "6"], w) -> Float[Array, "6"]:
    """ẋ of the closed loop at state ``x`` and road velocity ``w`` [m/s]."""
    if isinstance(ctrl, IdealForce):
        xe = _ideal_state(m, ctrl, x)
        return (m.A0 @ xe + m.b1 * w) * _MECHANICAL
    f = nonlinearity(m.p, x[4], x[5])
    u = jnp.clip(ctrl.voltage(m.p, x), -m.p.ulim, m.p.ulim)
    nonlinear = jnp.zeros(6).at[4].set(m.a56 * f * x[5])
    return m.A0 @ x + nonlinear + m.b1 * w + m.b2 * u


def nonlinear_rows(ctrl: Controller) -> tuple[int, ...] | None:
    """Rows of ẋ that are not A(0)·x + B1·w for a valve controller: the f·x6 term (row 5)
    and the valve voltage (row 6), so ∂ẋ/∂x = A(0) plus those rows (an implicit step then
    solves a low-rank update, :class:`jaxsusp.solvers.LowRankJacobian`).  None for the
    ideal-force baselines, whose force replaces x5 in every row."""
    return None if isinstance(ctrl, IdealForce) else (4, 5)


class Sample(NamedTuple):
    """Outputs at one sample instant (scalars, or arrays of any shape under vmap)."""

    accel: jnp.ndarray  #: sprung-mass acceleration C x [m/s²]
    zs: jnp.ndarray  #: sprung displacement x1 + x2 + z_r [m]
    deflection: jnp.ndarray  #: suspension travel x1 = z_s − z_u [m]
    tyre_load: jnp.ndarray  #: dynamic tyre load k_t·x2 [N]
    force: jnp.ndarray  #: actuator force [N]
    voltage: jnp.ndarray  #: commanded voltage before saturation [V]
    saturated: jnp.ndarray  #: |u| > u_lim
    outside_ts: jnp.ndarray  #: |F_a| > force_region
    outside_cert: jnp.ndarray  #: |F_a| > force_region or |u| > u_lim/ε: the certificate's premises fail
    tyre_ratio: jnp.ndarray  #: k_t·x2 / ((m_s + m_u)·g): dynamic over static tyre load
    tyre_lift: jnp.ndarray  #: k_t·|x2| > (m_s + m_u)·g: the wheel would leave the road
    voltage_ratio: jnp.ndarray  #: |u| / u_lim (before saturation)
    travel_ratio: jnp.ndarray  #: |z_s − z_u| / rattle
    cert_ratio: jnp.ndarray  #: max(|F_a|/force_region, ε|u|/u_lim): > 1 outside the certificate's premises
    road_velocity: jnp.ndarray  #: w = ż_r [m/s]
    sqrt_arg: jnp.ndarray  #: P_s − |F_a|/A_s: the model is valid while it is positive [Pa]
    f: jnp.ndarray  #: nonlinearity (4)
    h1: jnp.ndarray  #: membership h1
    finite: jnp.ndarray  #: all states finite


def observe(m: PlantMatrices, ctrl: Controller, road: Road, x: Float[Array, "6"], t) -> Sample:
    """The outputs that metrics and plots use, at state ``x`` and time ``t`` [s]."""
    p = m.p
    zr, w = road_input(road, t)
    if isinstance(ctrl, IdealForce):
        xe = _ideal_state(m, ctrl, x)
        force = xe[4]
        u = 0.0 * force
        arg = p.Ps + 0.0 * force  # an ideal force has no square root to leave
        accel = m.c @ xe
        cert_ratio = jnp.abs(force) / p.force_region
    else:
        force = x[4]
        u = ctrl.voltage(p, x)
        # The model holds only while |F_a| < P_s·A_s, whatever the sign of x6.
        arg = p.Ps - jnp.abs(x[4]) / p.As
        accel = m.c @ x
        cert_ratio = jnp.maximum(jnp.abs(force) / p.force_region, jnp.abs(u) * ctrl.eps / p.ulim)
    f = nonlinearity(p, x[4], x[5])
    tyre = p.kt * x[1]
    static = static_tyre_load(p)
    return Sample(
        accel=accel,
        zs=x[0] + x[1] + zr,
        deflection=x[0],
        tyre_load=tyre,
        force=force,
        voltage=u,
        saturated=jnp.abs(u) > p.ulim,
        outside_ts=jnp.abs(force) > p.force_region,
        outside_cert=cert_ratio > 1.0,
        tyre_ratio=tyre / static,
        tyre_lift=jnp.abs(tyre) > static,
        road_velocity=w,
        voltage_ratio=jnp.abs(u) / p.ulim,
        travel_ratio=jnp.abs(x[0]) / p.rattle,
        cert_ratio=cert_ratio,
        sqrt_arg=arg,
        f=f,
        h1=membership(p, f),
        finite=jnp.all(jnp.isfinite(x)),
    )
