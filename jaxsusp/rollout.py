"""The simulation engine: one pure rollout, whatever the integrator and whatever is observed.

``rollout(plant, controller, road, solver, observer, n_steps, dt)`` integrates the closed loop
from x(0) = 0 over n_steps sample intervals of ``dt`` [s] and folds the sample at each
t_k = k·dt (k = 1…n) into ``observer`` (:class:`jaxsusp.metrics.Observer`): the metrics
accumulator for simulation, a loss for tuning.  The integrator is data
(:mod:`jaxsusp.solvers`): fixed-step RK4, fixed-step Rosenbrock (ROS2, for stiff gain sets)
or a diffrax adaptive solver.  Pure and
vmap-friendly: batching (over gains, roads, plants) is added from outside with ``jax.vmap``,
and the host-side scheduler (:mod:`jaxsusp.simulate`) groups, pads, chunks and shards.

The road is the same for every gain set of a batch, so a batch may be given it tabulated
(:func:`road_table`): the road velocity at every node of the fixed-step schedule and the
road at every sample, computed once, outside the loop over gain sets and across calls.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .controllers import Controller, ValveController
from .dynamics import (
    Sample, components, field_components, nonlinear_rows, observe, plant_matrices, split_gains, vector_field,
)
from .metrics import FLAG_STEP_FAILURE, FLAG_STIFF_STEP, Observer
from .params import PlantParams
from .roads import Phasors, Road, bump_velocity, half_step_rotation, road_input, velocity_from_phasors
from .solvers import RK4, Adaptive, LowRankJacobian, Rosenbrock, diffrax_solver, compensated_add, rk4_step, ros2_step


class RoadTable(eqx.Module):
    """A road sampled for fixed steps: at t_k + i·dt/(2L), i = 0…2L, in each of n sample
    intervals of ``dt``, L = ``substeps``.  A solver at s substeps, s dividing L, reads its
    step's start, middle and end every L/s columns: one table serves every step count.

    Why: on the search's scenario sets (200-component ISO roads) the road's phasors cost
    5–10× the closed loop of a small batch (measured, 6 paired scenarios, 2 gain sets, 5 s:
    1.16 s per call against 0.11 s on a 3-component road); the table is the same for every
    gain set and every generation, so it is computed once.  Its values are the phasor path's
    to rounding (rotations accumulate none here: each node is computed from t_k directly).
    """

    w: Float[Array, "n W"]  #: w [m/s] at the nodes, per interval ``(n, 2L + 1)``
    zr: Float[Array, " n"]  #: z_r [m] at the sample times t_{k+1}
    w_sample: Float[Array, " n"]  #: w [m/s] at the sample times t_{k+1} (exact, as road_input)
    substeps: int = eqx.field(static=True, default=1)  #: L


#: A road without sinusoids or bump: observe() on it gives the road-free outputs.
_NO_ROAD = Road(np.zeros(0), np.zeros(0), np.zeros(0))  # numpy: importing starts no JAX backend


def road_table(road: Road, n_steps: int, dt: float, substeps: int) -> RoadTable:
    """:class:`RoadTable` of ``road`` for ``n_steps`` intervals of ``dt`` [s], its nodes the
    half steps of ``substeps`` (static int) steps per interval.

    The sinusoids' velocity at node i of interval k is Σ_m A_m cos(θ_m(t_k) + i·π f_m h)
    with A_m = 2π f_m a_m, h = dt / substeps: the angle-sum formula makes the whole table two
    matrix products ``(n, M) @ (M, 2L)`` (measured: rotating phasors over 6 × 5000
    intervals, 200 sinusoids, 12 substeps took 3.6 s; the products take a few tens of ms).
    The bump's part is added at the node times t_k + j·h (+ h/2), as the phasor path does.
    """
    h = dt / substeps
    k = jnp.arange(n_steps)
    t0 = k * dt
    theta = 2.0 * jnp.pi * road.freq * t0[:, None] + road.phase  # (n, M)
    i = jnp.arange(1, 2 * substeps + 1)
    alpha = jnp.pi * road.freq * h * i[:, None]  # (2L, M): node i is i half steps on
    amp = road.amp * 2.0 * jnp.pi * road.freq
    nodes = jnp.cos(theta) @ (amp * jnp.cos(alpha)).T - jnp.sin(theta) @ (amp * jnp.sin(alpha)).T
    j = (i - 1) // 2  # the step of node i; odd i: its middle, even i: its end
    nodes = nodes + bump_velocity(road, t0[:, None] + j * h + jnp.where(i % 2 == 1, 0.5 * h, h))
    # Column 0 is the previous interval's end, carried as the phasor path carries it.
    first = jnp.concatenate([road_input(road, 0.0)[1][None], nodes[:-1, -1]])
    zr, ws = jax.vmap(lambda t: road_input(road, t))(t0 + dt)  # at the scan's t0 + dt
    return RoadTable(jnp.concatenate([first[:, None], nodes], axis=1), zr, ws, substeps)


class Trajectory(NamedTuple):
    """Time histories on the sample grid (leading axis: time)."""

    t: Float[Array, " T"]
    x: Float[Array, "T 6"]
    sample: Sample


def rollout(plant: PlantParams, controller: Controller, road: Road | RoadTable, solver: RK4 | Rosenbrock | Adaptive,
            observer: Observer, n_steps: int, dt: float, record: bool = False,
            checkpoint_block: int | None = None, n_observed=None):
    """(observer result, :class:`Trajectory` or None) of one run from x(0) = 0.

    ``n_steps`` samples at ``dt`` [s].  ``record`` keeps the states and samples.
    ``checkpoint_block`` (fixed-step solvers only, must divide ``n_steps``): integrate in
    ``jax.checkpoint``-ed blocks of that many samples, so that reverse-mode memory grows like
    n/block + block instead of n (tuning uses ~sqrt(n)).  ``n_observed`` (may be traced,
    ≤ ``n_steps``): only the first n_observed samples are observed and the result is over
    them, so that scenarios of several horizons share one batch (run to the longest).  No stability check is made here:
    the caller chooses the solver (:func:`jaxsusp.stepsize.substeps_for`).  ``road`` may be a
    :class:`RoadTable` (fixed-step solvers whose substep count divides the table's).
    """
    m = plant_matrices(plant)
    controller = split_gains(controller)

    field = _field_of(m, controller)

    def sample(x, t, at=None):
        if at is None:
            return observe(m, controller, road, x, t)
        zr, w = at  # tabulated: the road-free outputs, then the road's terms added as observe adds them
        s = observe(m, controller, _NO_ROAD, x, t)
        return s._replace(zs=s.zs + zr, road_velocity=w)

    if isinstance(solver, (RK4, Rosenbrock)):
        rows = nonlinear_rows(controller)
        jac = (LowRankJacobian.build(m.A0, dt / solver.substeps, rows)
               if isinstance(solver, Rosenbrock) and rows is not None else None)
        acc, ys, solver_flags = _fixed_step_scan(sample, road, solver, observer, n_steps, dt, record,
                                                 checkpoint_block, jac, n_observed, (m, controller))
        result = observer.finalize(acc, n_steps if n_observed is None else n_observed, solver_flags)
        xs, samples = ys if record else (None, None)
    elif isinstance(road, RoadTable):
        raise TypeError("a RoadTable serves the fixed-step solvers only; give the adaptive one the Road")
    elif isinstance(solver, Adaptive):
        if checkpoint_block is not None:
            raise ValueError("checkpoint_block applies to the fixed-step solvers only")
        xs, samples, failed = _adaptive_solve(field, sample, road, solver, n_steps, dt)
        acc = jax.lax.scan(lambda a, ks: (_observed(observer, a, ks[1], ks[0], n_observed), None),
                           observer.init(), (jnp.arange(n_steps), samples))[0]
        result = observer.finalize(acc, n_steps if n_observed is None else n_observed,
                                   jnp.where(failed, FLAG_STEP_FAILURE, 0))
    else:
        raise TypeError(f"unknown solver {solver!r}: use jaxsusp.solvers.RK4, Rosenbrock or Adaptive")
    if not record:
        return result, None
    return result, Trajectory(dt * jnp.arange(1, n_steps + 1), xs, samples)


def _field_of(m, controller):
    """The closed loop's ẋ = field(x, w) for plant matrices ``m`` and ``controller``: an array
    (6,) in, an array out; a tuple of 6 in, a tuple out."""
    def field(x, w):
        if isinstance(x, tuple):
            return field_components(m, controller, x, w)
        return vector_field(m, controller, x, w)

    return field


def _observed(observer, acc, s, k, n_observed):
    """``acc`` with sample ``s`` (the (k+1)-th) folded in, unless it lies past ``n_observed``."""
    new = observer.update(acc, s)
    if n_observed is None:
        return new
    return jax.tree_util.tree_map(lambda a, b: jnp.where(k < n_observed, a, b), new, acc)


def _fixed_step_scan(sample, road, solver, observer, n_steps, dt, record, block, jac, n_observed, inputs):
    """Scan over sample intervals, ``solver.substeps`` fixed steps each (RK4 or ROS2).  The
    road velocity at a step's end is carried into the next step (it is the next step's start),
    and within an interval the sinusoids' phasors are rotated by half steps
    (:class:`jaxsusp.roads.Phasors`); a :class:`RoadTable` gives those same values read off.
    ``inputs``: the run's plant matrices and controller (the field is theirs, and the carry
    starts batched as they are: :func:`_batched_as`).  Returns (observer accumulator, the
    recorded ys or None, solver flags: :data:`~jaxsusp.metrics.FLAG_STIFF_STEP` where ROS2's
    error estimate of the voltage reached its tolerance within the observed samples)."""
    field = _field_of(*inputs)
    substeps = solver.substeps
    rk4 = isinstance(solver, RK4)
    refine = solver.refine if rk4 else 0
    below = solver.refine_below if rk4 else None
    if refine and below is not None and isinstance(substeps, int) and substeps >= below:
        refine = 0  # fine enough steps: no repeat (a traced count decides in the loop)
    table = isinstance(road, RoadTable)
    for count in (substeps, refine * substeps):
        if table and isinstance(count, int) and count and road.substeps % count:
            raise ValueError(f"a table of {road.substeps} substeps serves no solver of {count}")

    # ROS2 with a valve controller: the carried state is (x, the largest voltage error estimate
    # so far), each step's estimate |u(x⁺) − u(x + h·k1)| (see Rosenbrock.voltage_tol)
    controller = inputs[1]
    checked = not rk4 and solver.voltage_tol is not None and isinstance(controller, ValveController)
    w0 = road.w[0, 0] if table else road_input(road, 0.0)[1]
    # RK4 in float32: the state is carried as (x, its Kahan compensation), see compensated_add
    compensated = rk4 and jnp.result_type(w0) == jnp.float32

    def state(x):
        """The state's 6 components from the carried x (without a compensation)."""
        return x[0] if compensated else x

    def step(x, h, w, wm, w1, field=field):  # x: the tuple of the 6 components (see the carry below)
        if compensated:
            x, lo = x
            return compensated_add(x, lo, rk4_step(field, x, h, w, wm, w1, solver.unroll_stages, increment=True))
        if rk4:
            return rk4_step(field, x, h, w, wm, w1, solver.unroll_stages)
        x, worst = x if checked else (x, None)
        out = (ros2_step(field, x, h, w, w1, jac, embedded=checked) if jac is not None
               else ros2_step(field, jnp.stack(x), h, w, w1, embedded=checked))
        if not checked:
            return components(out)
        new, first = out
        p = inputs[0].p
        du = jnp.abs(controller.voltage(p, components(new)) - controller.voltage(p, components(first)))
        return components(new), jnp.maximum(worst, du)

    def advance(x, w, t0, row, count, field=field):
        """(x, w) after one sample interval of ``count`` steps from ``x`` (of ``field``)."""
        static = isinstance(count, int)
        unroll = {"unroll": min(count, 8)} if static else {}
        h = dt / count
        if table:
            nodes = row[0]
            stride = road.substeps // count  # columns per half step

            def body(j, x):
                i = 2 * j * stride
                return step(x, h, nodes[i], nodes[i + stride], nodes[i + 2 * stride], field)

            return jax.lax.fori_loop(0, count, body, x, **unroll), nodes[-1]
        rot = half_step_rotation(road, h)

        def body(j, state):
            x, w, z = state
            t = t0 + j * h
            zm = z.rotate(rot)
            z1 = zm.rotate(rot)
            w1 = velocity_from_phasors(road, z1, t + h)
            wm = velocity_from_phasors(road, zm, t + 0.5 * h) if rk4 else None
            return step(x, h, w, wm, w1, field), w1, z1

        x, w, _ = jax.lax.fori_loop(0, count, body, (x, w, Phasors.at(road, t0)), **unroll)
        return x, w

    def interval(carry, row):
        k, x0, w0, acc = carry
        t0 = k * dt
        x, w = advance(x0, w0, t0, row, substeps)
        if checked:  # the estimate counts within the observed samples only
            (x, worst), before = x, x0[1]
            if n_observed is not None:
                worst = jnp.where(k < n_observed, worst, before)
        if refine:
            # Where x6 changed sign the field jumps (see RK4.refine): that member's interval
            # again at refine × substeps steps.  The repeat is computed whenever any member of
            # the batch (over solver.axes) crossed, and taken only by those that did, so that
            # a member's result does not depend on the others in its batch (but for rounding:
            # whether its repeat was gathered or the whole batch's, see REPEAT_FRACTION).  The sign is
            # compared at the interval's ends only (a flag per substep cost 16 % of the whole
            # loop instead of 3 %, measured at N = 4096, 2 host devices; the same errors on
            # road (25)).  A NaN member never counts: it must not slow its batch down.
            c = jnp.sign(state(x0)[5]) * jnp.sign(state(x)[5]) < 0

            def again():
                fine = advance(x0, w0, t0, row, refine * substeps)
                return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), fine, (x, w))

            crossed = _any(c, solver.axes)
            if below is not None and not isinstance(substeps, int):
                crossed = crossed & (substeps < below)
            if table and solver.axes and _batch_size(solver.axes) >= REPEAT_GATHER_FROM:
                # Few crossed (as in a batch of diverse gain sets, where someone crosses in
                # almost every interval): repeat those members only, gathered from the batch.
                axes, cap = solver.axes, repeat_capacity(_batch_size(solver.axes))

                def few():
                    *ins, flat_c = _gathered((x0, w0, row, inputs, c), axes)
                    idx, count = _first_true(flat_c, cap)
                    fine = jax.vmap(lambda x0, w0, row, inp: advance(x0, w0, t0, row, refine * substeps,
                                                                     _field_of(*inp)))(
                        *jax.tree_util.tree_map(lambda a: a[idx], ins))
                    # this member's row among the gathered: how many crossed before it
                    # (_first_true lists them in order), not a search of idx per member
                    pos = count[_member_index(axes)] - 1
                    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a[pos], b), fine, (x, w))

                n_crossed = jax.lax.psum(c.astype(jnp.int32), axes)
                which = jnp.where(crossed, jnp.where(n_crossed <= cap, 1, 2), 0)
                x, w = jax.lax.switch(which, [lambda: (x, w), few, again])
            else:
                x, w = jax.lax.cond(crossed, again, lambda: (x, w))
        s = sample(state(x), t0 + dt, row[1:]) if table else sample(state(x), t0 + dt)
        ys = (jnp.stack(state(x)), s) if record else None
        return (k + 1, (x, worst) if checked else x, w, _observed(observer, acc, s, k, n_observed)), ys

    # The sample index rides in the carry (no length-n array of indices: a long horizon
    # costs time, not memory).  The state is carried as a tuple of its 6 components: under
    # vmap, 6 contiguous (N,) arrays that elementwise kernels read and write (measured at
    # N = 1024 gain sets, 3 substeps, one core: 24–26 ns per field evaluation and member
    # against 38–43 ns with an (N, 6) state and a batched dot per product).
    x0 = components(jnp.zeros(6, jnp.result_type(w0)))
    x0 = (x0, x0) if compensated else x0
    carry = (jnp.asarray(0), *_batched_as(((x0, jnp.zeros_like(w0)) if checked else x0, w0, observer.init()),
                                          (inputs, w0)))
    xs = (road.w, road.zr, road.w_sample) if table else None

    def flags(x):
        if not checked:
            return 0
        return jnp.where(x[1] >= solver.voltage_tol * inputs[0].p.ulim, FLAG_STIFF_STEP, 0)

    if block is None:
        (_, x, _, acc), ys = jax.lax.scan(interval, carry, xs, length=n_steps)
        return acc, ys, flags(x)
    if record or n_steps % block:
        raise ValueError(f"checkpoint_block {block} must divide n_steps {n_steps}, without record")
    if xs is not None:
        xs = jax.tree_util.tree_map(lambda a: a.reshape(n_steps // block, block, *a.shape[1:]), xs)

    @jax.checkpoint
    def run_block(carry, xs):
        return jax.lax.scan(interval, carry, xs, length=block)[0], None

    (_, x, _, acc), _ = jax.lax.scan(run_block, carry, xs, length=n_steps // block)
    return acc, None, flags(x)


def _batched_as(tree, like):
    """``tree``, its values unchanged, batched (under ``jax.vmap``) along every axis that some
    leaf of ``like`` is.  Why: a loop whose carry starts unbatched and comes out batched is
    batched twice by vmap's rules for scan and while (once more per pass of their fixpoint),
    for each vmap level; started as batched as it ends, once.  Tracing a group of 64 gain
    sets × 7 scenarios (traced substeps) took 1.21 s instead of 1.87 s."""
    seed = sum(jnp.ravel(v)[0] for v in jax.tree_util.tree_leaves(like))
    same = seed == seed  # true or false, the select below returns its operand
    return jax.tree_util.tree_map(lambda a: jnp.where(same, a, a), tree)


#: The repeat of crossing intervals gathers the members that crossed, up to 1/REPEAT_FRACTION of
#: the batch (on each device; at least REPEAT_MIN); more than that, and it repeats the whole
#: batch.  Each member finds its row among the gathered by a running count of the crossings
#: (an O(n) cumsum); a search of the gathered indices per member was O(n·cap) per interval
#: and cost more than the repeat it saved.  Measured on the 800 designs of a 40 × 40 grid's
#: second chunk, 7 train scenarios (second and third calls, interleaved rounds): 8.9–9.8 s
#: against 11.2–11.8 s with that search, and 10.4–12.0 s for the whole-batch repeat alone
#: (the first chunk, whose time is mostly the Rosenbrock group's: 12.7–13.1 against
#: 13.4–14.0 s); the metrics of all 1600 grid designs bit for bit the same.  In a diverse
#: batch a member crosses in about 2 % of the intervals (24 rk4x1 grid designs); gathering
#: up to 1/4 or 1/16 instead of 1/8 was no faster (9.3–9.7, 8.4–9.0 s).
#: On bench_sim's alike sets, which cross together, the crossing intervals are few, but many
#: cross in each: 4096 of them at 1/16 ran at 1207–1508 design-sims/s against 1767–1771 at
#: 1/8 (2 cores of an AVX2 AMD EPYC, 2026-12-25).  A search generation's 32 designs on the 7
#: train scenarios (112 members a device, of which a few cross in an interval) simulated in
#: 0.17–0.18 s with a capacity of 8 against 0.20–0.21 s with 14, but the capacity rounded
#: down to whole multiples of 8 gave a grid chunk's RK4 group at 4 substeps (224 members a
#: device) 24 instead of 28, and that chunk simulated in 12.2–14.3 s against 10.6–12.7 s
#: (four runs each, interleaved): not kept.
REPEAT_FRACTION = 8
REPEAT_MIN = 8
#: ... in batches of at least this many members per device.  In smaller ones the repeat costs
#: its kernels' launches more than its arithmetic: 8 designs × 7 scenarios (28 a device) took
#: 0.085 s gathered against 0.084 s whole.  A search generation's group is above it (its
#: designs on the 7 train scenarios, 84–112 a device), where almost every interval has a
#: member that crossed, and the whole-batch repeat doubled the loop's cost: 32 designs
#: 0.20–0.21 s gathered against 0.25–0.26 s whole (no repeat at all: 0.12 s).  The gathered
#: repeat, a third integrator in the program, costs tracing (a group of 64 sets × 7 scenarios
#: traced in 1.95 s with it, 1.21 s without), once: the programs are stored.
REPEAT_GATHER_FROM = 64


def _batch_size(axes: tuple) -> int:
    return int(np.prod([jax.lax.axis_size(a) for a in axes]))


def repeat_capacity(members: int) -> int:
    """Members the gathered repeat integrates in a batch of ``members`` (on one device):
    1/REPEAT_FRACTION of them, at least REPEAT_MIN, at most all."""
    return min(members, max(REPEAT_MIN, members // REPEAT_FRACTION))


def _first_true(flags, size: int):
    """(the indices of the first ``size`` true entries of ``flags`` ``(M,)`` in order, 0 past
    the last, and the running count of true entries ``(M,)``).  The indices are
    ``jnp.nonzero(flags, size=size, fill_value=0)[0]``, found by a binary search of the count
    instead.  Why: nonzero scatters, and a scatter in the loop keeps XLA:CPU from compiling
    the whole sample loop as one kernel (see :mod:`jaxsusp.config`)."""
    count = jnp.cumsum(flags.astype(jnp.int32))
    idx = jnp.searchsorted(count, jnp.arange(1, size + 1, dtype=count.dtype), side="left", method="scan")
    return jnp.where(idx < flags.shape[0], idx, 0), count


def _gathered(tree, axes: tuple):
    """Every leaf of ``tree`` over the whole batch of the named vmap ``axes`` (innermost first),
    as one unbatched array with a leading axis of all members in :func:`_member_index` order."""
    for a in axes:
        tree = jax.tree_util.tree_map(lambda v, a=a: jax.lax.all_gather(v, a), tree)
    return jax.tree_util.tree_map(lambda v: v.reshape((-1,) + v.shape[len(axes):]), tree)


def _member_index(axes: tuple):
    """This member's position in the batch of the named vmap ``axes`` (innermost first)."""
    index, stride = 0, 1
    for a in axes:
        index = index + jax.lax.axis_index(a) * stride
        stride *= jax.lax.axis_size(a)
    return index


def _any(flag, axes: tuple):
    """``flag`` or'ed over the named vmap axes ``axes`` (unbatched when they are all the
    batch's axes: then a ``lax.cond`` on it stays a branch instead of a select)."""
    return jax.lax.pmax(flag.astype(jnp.int32), axes) > 0 if axes else flag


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
