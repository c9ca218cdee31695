"""The simulation engine: one pure rollout, whatever the integrator and whatever is observed.

``rollout(plant, controller, road, solver, observer, n_steps, dt)`` integrates the closed loop
from x(0) = 0 over n_steps sample intervals of ``dt`` [s] and folds the sample at each
t_k = k·dt (k = 1…n) into ``observer`` (:class:`jaxsusp.metrics.Observer`): the metrics
accumulator for simulation, a loss for tuning.  The integrator is data
(:mod:`jaxsusp.solvers`): fixed-step RK4, fixed-step Rosenbrock (ROS2, for stiff gain sets)
or a diffrax adaptive solver.  Pure and
vmap-friendly: batching (over gains, roads, plants) is added from outside with ``jax.vmap``,
and the host-side scheduler (:mod:`jaxsusp.simulate`) groups, pads, chunks and shards.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .controllers import Controller
from .dynamics import Sample, nonlinear_rows, observe, plant_matrices, vector_field
from .metrics import FLAG_STEP_FAILURE, Observer
from .params import PlantParams
from .roads import Phasors, Road, half_step_rotation, road_input, velocity_from_phasors
from .solvers import RK4, Adaptive, LowRankJacobian, Rosenbrock, diffrax_solver, rk4_step, ros2_step


class Trajectory(NamedTuple):
    """Time histories on the sample grid (leading axis: time)."""

    t: Float[Array, " T"]
    x: Float[Array, "T 6"]
    sample: Sample


def rollout(plant: PlantParams, controller: Controller, road: Road, solver: RK4 | Rosenbrock | Adaptive,
            observer: Observer, n_steps: int, dt: float, record: bool = False,
            checkpoint_block: int | None = None):
    """(observer result, :class:`Trajectory` or None) of one run from x(0) = 0.

    ``n_steps`` samples at ``dt`` [s].  ``record`` keeps the states and samples.
    ``checkpoint_block`` (fixed-step solvers only, must divide ``n_steps``): integrate in
    ``jax.checkpoint``-ed blocks of that many samples, so that reverse-mode memory grows like
    n/block + block instead of n (tuning uses ~sqrt(n)).  No stability check is made here:
    the caller chooses the solver (:func:`jaxsusp.stepsize.substeps_for`).
    """
    m = plant_matrices(plant)

    def field(x, w):
        return vector_field(m, controller, x, w)

    def sample(x, t):
        return observe(m, controller, road, x, t)

    if isinstance(solver, (RK4, Rosenbrock)):
        rows = nonlinear_rows(controller)
        jac = (LowRankJacobian.build(m.A0, dt / solver.substeps, rows)
               if isinstance(solver, Rosenbrock) and rows is not None else None)
        acc, ys = _fixed_step_scan(field, sample, road, solver, observer, n_steps, dt, record,
                                   checkpoint_block, jac)
        result = observer.finalize(acc, n_steps)
        xs, samples = ys if record else (None, None)
    elif isinstance(solver, Adaptive):
        if checkpoint_block is not None:
            raise ValueError("checkpoint_block applies to the fixed-step solvers only")
        xs, samples, failed = _adaptive_solve(field, sample, road, solver, n_steps, dt)
        acc = jax.lax.scan(lambda a, s: (observer.update(a, s), None), observer.init(), samples)[0]
        result = observer.finalize(acc, n_steps, jnp.where(failed, FLAG_STEP_FAILURE, 0))
    else:
        raise TypeError(f"unknown solver {solver!r}: use jaxsusp.solvers.RK4, Rosenbrock or Adaptive")
    if not record:
        return result, None
    return result, Trajectory(dt * jnp.arange(1, n_steps + 1), xs, samples)


def _fixed_step_scan(field, sample, road, solver, observer, n_steps, dt, record, block, jac=None):
    """Scan over sample intervals, ``solver.substeps`` fixed steps each (RK4 or ROS2).  The
    road velocity at a step's end is carried into the next step (it is the next step's start),
    and within an interval the sinusoids' phasors are rotated by half steps
    (:class:`jaxsusp.roads.Phasors`)."""
    substeps = solver.substeps
    static = isinstance(substeps, int)
    h = dt / substeps
    unroll = {"unroll": min(substeps, 8)} if static else {}
    rot = half_step_rotation(road, h)
    rk4 = isinstance(solver, RK4)

    def interval(carry, _):
        k, x, w, acc = carry
        t0 = k * dt

        def body(j, state):
            x, w, z = state
            t = t0 + j * h
            zm = z.rotate(rot)
            z1 = zm.rotate(rot)
            w1 = velocity_from_phasors(road, z1, t + h)
            if not rk4:
                return ros2_step(field, x, h, w, w1, jac), w1, z1
            wm = velocity_from_phasors(road, zm, t + 0.5 * h)
            return rk4_step(field, x, h, w, wm, w1), w1, z1

        x, w, _ = jax.lax.fori_loop(0, substeps, body, (x, w, Phasors.at(road, t0)), **unroll)
        s = sample(x, t0 + dt)
        return (k + 1, x, w, observer.update(acc, s)), ((x, s) if record else None)

    # The sample index rides in the carry (no length-n array of indices: a long horizon
    # costs time, not memory).
    carry = (jnp.asarray(0), jnp.zeros(6), road_input(road, 0.0)[1], observer.init())
    if block is None:
        (_, _, _, acc), ys = jax.lax.scan(interval, carry, None, length=n_steps)
        return acc, ys
    if record or n_steps % block:
        raise ValueError(f"checkpoint_block {block} must divide n_steps {n_steps}, without record")

    @jax.checkpoint
    def run_block(carry, _):
        return jax.lax.scan(interval, carry, None, length=block)[0], None

    (_, _, _, acc), _ = jax.lax.scan(run_block, carry, None, length=n_steps // block)
    return acc, None


def _adaptive_solve(field, sample, road, solver: Adaptive, n_steps, dt):
    """States and samples on the grid by diffrax, and whether the solve failed."""
    import diffrax

    term = diffrax.ODETerm(lambda t, x, _: field(x, road_input(road, t)[1]))
    ts = dt * jnp.arange(1, n_steps + 1)
    sol = diffrax.diffeqsolve(
        term, diffrax_solver(solver.method), t0=0.0, t1=ts[-1], dt0=dt / 16, y0=jnp.zeros(6),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=solver.rtol, atol=solver.atol),
        max_steps=solver.max_steps, throw=False,
    )
    samples = jax.vmap(sample)(sol.ys, ts)
    return sol.ys, samples, sol.result != diffrax.RESULTS.successful
