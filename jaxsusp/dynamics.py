"""The closed-loop vector field and the outputs observed along a run; pure and vmap-friendly.

Batching is added from outside with ``jax.vmap``; nothing here knows about batches or about
the integrator (:mod:`jaxsusp.solvers`).  A(f) is affine in f,
A(f) = A(0) + γ·A_s·f·e5·e6ᵀ, so the loop uses A(0) from :func:`jaxsusp.model.state_matrix`
and adds the one nonlinear entry.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import fields
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .controllers import Controller, FuzzyPDC, IdealForce
from .model import (
    N_STATES, disturbance_matrix, input_matrix, membership, nonlinearity, output_matrix, state_matrix,
)
from .params import PlantParams, static_tyre_load
from .roads import Road, road_input
from .terms import scalar_dot, term_sum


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


def components(x) -> tuple:
    """The state as a tuple of its 6 components: from an array ``(6,)`` (its entries) or a
    tuple of 6 (itself).  The fixed-step loop carries the tuple: under ``jax.vmap`` that is 6
    contiguous ``(N,)`` arrays (structure of arrays) instead of one ``(N, 6)``."""
    return x if isinstance(x, tuple) else tuple(x[j] for j in range(N_STATES))


@functools.lru_cache(maxsize=1)
def _structure() -> tuple[tuple[tuple[int, ...], ...], tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """Structural nonzeros of the plant: for each row of A(0) the columns that can be
    nonzero, the rows of B1 and B2 that can, and the columns of C: the entries that are not
    a literal 0 of :mod:`jaxsusp.model`, found by evaluating it at generic parameters
    (distinct positive values, so that no entry vanishes by accident; the defaults would
    not do: c_t = 0)."""
    generic = PlantParams(*(1.0 + 0.137 * i for i in range(len(fields(PlantParams)))))
    with jax.ensure_compile_time_eval():
        A = np.asarray(state_matrix(generic, 0.0))
        b1 = np.asarray(disturbance_matrix(generic))[:, 0]
        b2 = np.asarray(input_matrix(generic))[:, 0]
        c = np.asarray(output_matrix(generic))[0]

    def nonzero(v):
        return tuple(int(i) for i in np.flatnonzero(v))

    return tuple(nonzero(row) for row in A), nonzero(b1), nonzero(b2), nonzero(c)


def _affine(m: PlantMatrices, x: tuple, w, u=None) -> list:
    """Rows of A(0)·x + B1·w (+ B2·u) as a list of 6, from the components ``x`` (a tuple of 6).

    Written as sums of scalar products over the structural nonzeros (:func:`_structure`)
    instead of ``A0 @ x``: under ``jax.vmap`` a matrix product is a batched dot, which XLA
    on a CPU runs as a kernel of its own (YNNPACK) that fuses with nothing; two per stage
    cost more than the rest of the field.  As sums, each component of a stage is one
    elementwise kernel (the stage loop of :func:`jaxsusp.solvers.rk4_step` keeps XLA from
    fusing the stages into each other).
    """
    cols, w_rows, u_rows, _ = _structure()
    rows = []
    for i in range(N_STATES):
        terms = [m.A0[i, j] * x[j] for j in cols[i]] or [0.0 * x[0]]
        if i in w_rows:
            terms.append(m.b1[i] * w)
        if u is not None and i in u_rows:
            terms.append(m.b2[i] * u)
        rows.append(term_sum(terms))
    return rows


def split_gains(ctrl: Controller) -> Controller:
    """``ctrl`` with a :class:`FuzzyPDC`'s gains ``K`` (2, 6) as nested tuples of 12 scalars,
    taken once before the loop; other controllers unchanged.  Under ``jax.vmap`` K is
    ``(N, 2, 6)``, and each K[i, j] read inside the loop is a stride-12 gather per stage;
    split outside it, each is a contiguous ``(N,)`` operand of the loop (measured at N = 1024,
    one core: 15 % less time per step).  ``FuzzyPDC.voltage`` reads ``K[i][j]``: either form."""
    if not isinstance(ctrl, FuzzyPDC) or isinstance(ctrl.K, tuple):
        return ctrl
    K = ctrl.K
    return dataclasses.replace(ctrl, K=tuple(tuple(K[i, j] for j in range(N_STATES)) for i in range(2)))


def field_components(m: PlantMatrices, ctrl: Controller, x, w) -> tuple:
    """ẋ of the closed loop as a tuple of 6, at state ``x`` (a tuple of 6 or an array ``(6,)``)
    and road velocity ``w`` [m/s]; the same arithmetic as :func:`vector_field`."""
    x = components(x)
    if isinstance(ctrl, IdealForce):
        xe = x[:4] + (ctrl.force(m.p, x), x[5])
        d = _affine(m, xe, w)
        return tuple(d[:4]) + (d[4] * 0.0, d[5] * 0.0)  # the actuator states stay still
    f = nonlinearity(m.p, x[4], x[5])
    u = jnp.clip(ctrl.voltage(m.p, x), -m.p.ulim, m.p.ulim)
    d = _affine(m, x, w, u)
    d[4] = d[4] + m.a56 * f * x[5]  # the one entry of A(f) − A(0)
    return tuple(d)


def vector_field(m: PlantMatrices, ctrl: Controller, x: Float[Array, "6"], w) -> Float[Array, "6"]:
    """ẋ of the closed loop at state ``x`` and road velocity ``w`` [m/s]:
    A(f)·x + B1·w + B2·sat(u) (ideal force: the mechanical rows with x5 the force)."""
    return jnp.stack(field_components(m, ctrl, x, w))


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


def observe(m: PlantMatrices, ctrl: Controller, road: Road, x, t) -> Sample:
    """The outputs that metrics and plots use, at state ``x`` (an array ``(6,)`` or a tuple of
    its 6 components) and time ``t`` [s]."""
    p = m.p
    x = components(x)
    zr, w = road_input(road, t)
    if isinstance(ctrl, IdealForce):
        force = ctrl.force(p, x)
        xe = x[:4] + (force, x[5])
        u = 0.0 * force
        arg = p.Ps + 0.0 * force  # an ideal force has no square root to leave
        accel = _output(m, xe)
        cert_ratio = jnp.abs(force) * (1.0 / p.force_region)
    else:
        force = x[4]
        u = ctrl.voltage(p, x)
        # The model holds only while |F_a| < P_s·A_s, whatever the sign of x6.
        arg = p.Ps - jnp.abs(x[4]) * (1.0 / p.As)
        accel = _output(m, x)
        # reciprocals, not divisions per member and sample (see jaxsusp.model.sqrt_argument)
        cert_ratio = jnp.maximum(jnp.abs(force) * (1.0 / p.force_region), jnp.abs(u) * (ctrl.eps / p.ulim))
    f = nonlinearity(p, x[4], x[5])
    tyre = p.kt * x[1]
    static = static_tyre_load(p)
    finite = jnp.isfinite(x[0])
    for xi in x[1:]:
        finite = finite & jnp.isfinite(xi)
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
        tyre_ratio=tyre * (1.0 / static),
        tyre_lift=jnp.abs(tyre) > static,
        road_velocity=w,
        voltage_ratio=jnp.abs(u) / p.ulim,
        travel_ratio=jnp.abs(x[0]) / p.rattle,
        cert_ratio=cert_ratio,
        sqrt_arg=arg,
        f=f,
        h1=membership(p, f),
        finite=finite,
    )


def _output(m: PlantMatrices, x: tuple):
    """C·x [m/s²] as a sum over the structurally nonzero entries of C: no batched dot (see
    :func:`_affine`)."""
    cols = _structure()[3]
    return scalar_dot([m.c[j] for j in cols], [x[j] for j in cols])
