"""Simulation for users: one run, and batches of gain sets (× roads × plants), on the device.

Both call the one engine, :func:`jaxsusp.rollout.rollout`, with the metrics observer.  This
module is the host-side scheduler around it:

* the solver per gain set (:mod:`jaxsusp.routes`): RK4 at ``dt / substeps``, the substep
  count from the closed-loop spectra (:mod:`jaxsusp.stepsize`); gain sets that would need
  more than :data:`~jaxsusp.routes.RK4_SUBSTEP_LIMIT` RK4 substeps go to the fixed-step
  implicit :class:`~jaxsusp.solvers.Rosenbrock` path, whose cost per member is bounded (a few
  times an ordinary member's); those too stiff for :data:`~jaxsusp.stepsize.MAX_SUBSTEPS`
  take it too, or diffrax's Kvaerno5 (``stiff="adaptive"``), or come back flagged
  (``stiff="flag"``); :func:`~jaxsusp.routes.solver_histogram` counts the members per path;
* a batch is split into groups of equal substep count, each group one ``jit(vmap(rollout))``
  call, padded to a bucket size so that a genetic algorithm's varying group sizes reuse
  compiled code, cut into chunks, and sharded over the local devices (on a CPU, one XLA host
  device per core: see :func:`jaxsusp.configure`); small groups share a call, one a device
  (:mod:`jaxsusp.schedule`);
* every group reads the road off one :class:`~jaxsusp.rollout.RoadTable` per road and
  horizon, computed once and kept across calls (the road is the same for every member);
* :func:`prepare_batch` loads the small groups' programs ahead, without running them.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from . import programs
from .config import require_x64
from .controllers import Controller, FuzzyPDC
from .dynamics import Sample
from .errors import InputError
from .metrics import (
    DEFAULT_DT, FLAG_NONFINITE, FLAG_TOO_STIFF, FLAG_UNSTABLE, Metrics, MetricsObserver,
    check_horizon, flagged_metrics,
)
from .params import PlantParams
from .roads import Road
from .rollout import RoadTable, Trajectory, road_table, rollout
from .routes import (ADAPTIVE, FLAGGED, REFINE, REFINE_BELOW, RK4_SUBSTEP_LIMIT, ROS2, ROSENBROCK_SUBSTEPS,
                     batch_substeps, leading, route_of, solver_for, solver_histogram, substeps_of)
from .schedule import MIN_BUCKET, STATIC_GROUP, bucket, calls as _calls
from .solvers import RK4, Rosenbrock
from .stepsize import LADDER

__all__ = ["simulate", "simulate_paired", "simulate_batch", "prepare_batch", "substeps_of", "solver_histogram", "Trajectory"]

@partial(jax.jit, static_argnames=("solver", "n_steps", "dt", "record"))
def _run_one(p, ctrl, road, solver, n_steps, dt, record):
    return rollout(p, ctrl, road, solver, MetricsObserver(dt), n_steps, dt, record)


def simulate(
    p: PlantParams,
    ctrl: Controller,
    road: Road,
    duration: float = 5.0,
    dt: float = DEFAULT_DT,
    record: bool = False,
    substeps: int | None = None,
) -> tuple[Metrics, Trajectory | None]:
    """Simulate one controller on one road from x(0) = 0.

    Returns scalar :class:`Metrics` and, with ``record=True``, the :class:`Trajectory` on the
    grid t_k = k·dt.  ``substeps`` (> 0) forces RK4 with that many substeps; otherwise gains
    too stiff for RK4 within :data:`RK4_SUBSTEP_LIMIT` substeps take the Rosenbrock path, as
    in :func:`simulate_batch`.
    """
    require_x64()
    n = check_horizon(duration, dt)
    sub = substeps_of(p, ctrl, dt) if substeps is None else int(substeps)
    if sub < 0:
        return flagged_metrics((), FLAG_UNSTABLE), None
    explicit = substeps is not None and sub > 0
    solver = RK4(sub) if explicit else solver_for(int(route_of(np.array([sub]), "implicit")[0]))
    leaves = programs.call(_run_one, dict(p=p, ctrl=ctrl, road=road),
                           dict(solver=solver, n_steps=n, dt=float(dt), record=bool(record)), "simulate_one")
    if not record:
        return Metrics(*leaves), None
    # the stored program gives leaves: (Metrics, Trajectory) again.  Why stored: a new process
    # traced each recorded run again (four 5 s runs in a new process: 1.56–1.66 s, against
    # 0.98 s loaded; 2-core CPU, 2026-12-22)
    return jax.tree_util.tree_unflatten(_RECORDED, leaves)


#: The tree of a recorded run's output, (Metrics, Trajectory with its Sample).
_RECORDED = jax.tree_util.tree_structure(
    (Metrics(*[0] * len(Metrics._fields)), Trajectory(0, 0, Sample(*[0] * len(Sample._fields)))))


@partial(jax.jit, static_argnames=("solver", "n_steps", "dt"))
def _run_paired(p, ctrl, road, n_observed, solver, n_steps, dt):
    def one(p, road, n_obs):
        return rollout(p, ctrl, road, solver, MetricsObserver(dt), n_steps, dt, n_observed=n_obs)[0]

    return jax.vmap(one, axis_name="scenarios")(p, road, n_observed)


def simulate_paired(
    p: PlantParams,
    ctrl: Controller,
    road: Road,
    duration: float | Float[Array, " S"] = 5.0,
    dt: float = DEFAULT_DT,
) -> Metrics:
    """One controller on S paired scenarios: the s-th plant of ``p`` on the s-th road of
    ``road`` (both stacked along a leading axis S), each observed over its own horizon [s]
    (``duration``: one number or one per scenario; all run to the longest).

    Returns :class:`Metrics` of arrays ``(S,)``, each scenario's those :func:`simulate` gives
    it alone, to rounding: it takes the integrator :func:`simulate` picks for its plant, and
    the scenarios whose integrators agree run in one call (an unstable closed loop is flagged
    ``FLAG_UNSTABLE``, not integrated).  The roads are read off their
    :class:`~jaxsusp.rollout.RoadTable` (kept across calls), as in :func:`simulate_batch`.
    """
    require_x64()
    if leading(p) is None or leading(road) is None:
        raise InputError("simulate_paired needs plants and roads stacked along a leading axis "
                         "(jaxsusp.params.stack_params, jaxsusp.roads.stack_roads)")
    n, observed = _horizon(p, road, duration, dt, paired=True)
    size = leading(p)

    def take(tree, idx):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[idx], tree)

    sub = np.array([substeps_of(take(p, s), ctrl, dt) for s in range(size)])
    route = route_of(sub, "implicit")
    # read off the scenarios' road tables (the phasors of 200-sinusoid roads cost several
    # times the closed loop), one device's copy: the call is not sharded
    table = _road_for(road, n, dt, True)
    if isinstance(table, RoadTable):
        table = jax.tree_util.tree_map(lambda a: a.addressable_shards[0].data, table)
    out = [np.array(v) for v in flagged_metrics((size,), np.where(sub < 0, FLAG_UNSTABLE, 0))]
    for r in np.unique(route[sub >= 0]):
        idx = np.flatnonzero((route == r) & (sub >= 0))
        leaves = programs.call(
            _run_paired, dict(p=take(p, idx), ctrl=ctrl, road=take(table, idx), n_observed=observed[idx]),
            dict(solver=solver_for(int(r), ("scenarios",)), n_steps=n, dt=float(dt)), "simulate_paired")
        for field, arr in zip(out, leaves):
            field[idx] = np.asarray(arr)
    return Metrics(*out)


def _shard(a: np.ndarray):
    """Place ``a`` on all local devices, split along its first (batch) axis."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return jnp.asarray(a)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.device_put(jnp.asarray(a), NamedSharding(mesh, PartitionSpec("batch")))


#: Precisions of :func:`simulate_batch`'s ``dtype``.
DTYPES = ("float64", "float32")


def _single(tree):
    """``tree`` with its floating leaves in float32 (integers and static fields unchanged)."""
    return jax.tree_util.tree_map(
        lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


#: A small group (traced substep count) unrolls RK4's stages when a device integrates fewer
#: members than this (:attr:`jaxsusp.solvers.RK4.unroll_stages`).  Measured on the 7 train
#: scenarios, 2 host devices, each program's best of 3 beside the other's (2 cores of an AVX2
#: AMD EPYC, 2026-12-25), unrolled against a loop, designs × substeps: 8 × 1 0.152 against
#: 0.183 s, 8 × 3 0.193/0.216, 8 × 6 0.288/0.378, 8 × 12 0.371/0.456 (28 members a device);
#: 16 × 1 0.234/0.240, 16 × 3 0.363/0.312, 16 × 6 0.419/0.376 (56); 32 × 1 0.333/0.280,
#: 32 × 3 0.498/0.343, 32 × 6 0.554/0.326, 32 × 12 1.233/0.656 (112); 64 × 3 1.133/0.684,
#: 64 × 12 2.704/1.360; 128 × 6 2.224/0.811.  The metrics agree to 2.2e-13 relative (the
#: rounding of other fusions).  Unrolled, every stage's kernel launch is saved, which is what
#: a tiny batch costs; on larger ones XLA's fusion of the whole step recomputes the earlier
#: stages in every later one (see :func:`jaxsusp.solvers.rk4_step`).
UNROLL_STAGES_BELOW = 48


@partial(jax.jit, static_argnames=("n_steps", "dt", "static_route", "road_batched",
                                   "plant_batched", "paired", "dtype"))
def _run_gains(p, K, eps, road, n_steps, dt, substeps, static_route, road_batched,
               plant_batched, paired, n_observed=None, dtype="float64") -> Metrics:
    """vmap of :func:`rollout` over gains (and roads, plants), with the solver of
    ``static_route`` (a :func:`route_of` code); ``"rk4"`` or ``"ros2"``: that method with a
    traced substep count, so that a genetic algorithm's small groups with varying substep
    counts reuse one program per bucket size.  ``substeps``: the count of each local device's
    share ``(n_devices,)``, sharded as the gain sets are (a call may run a different small
    group on each device: :func:`jaxsusp.schedule.calls`; a static route ignores it).
    ``road``: a Road or its RoadTable.  ``n_observed`` (paired only): samples observed per
    scenario ``(S,)``.  ``dtype`` ``"float32"``: an RK4 route integrates in single precision
    (see :func:`simulate_batch`).
    """
    observer = MetricsObserver(dt)
    rk4 = static_route == "rk4" or (isinstance(static_route, int) and static_route > 0)
    if dtype == "float32" and rk4:
        p, K, eps, road = _single((p, K, eps, road))
    # Every vmap axis is named, so that RK4's repeat of a crossing interval is decided once
    # for the whole batch (a branch, not a select that would run it for every interval).
    axes = ("gains",) + (("scenarios",) if paired else (("roads",) if road_batched else ())
                         + (("plants",) if plant_batched else ()))

    def run(p, K, eps, road, n_observed, substeps):  # one device's share
        if static_route == "rk4":  # a small group: see STATIC_GROUP
            members = K.shape[0] * math.prod(_lead(p, road, plant_batched, road_batched, paired))  # this device's
            solver = RK4(substeps[0], REFINE, axes, unroll_stages=members < UNROLL_STAGES_BELOW,
                         refine_below=REFINE_BELOW)
        elif static_route == "ros2":
            solver = Rosenbrock(substeps[0])
        else:
            solver = solver_for(static_route, axes)

        def one(p, K, eps, road, n_obs=None):
            return rollout(p, FuzzyPDC(K, eps), road, solver, observer, n_steps, dt, n_observed=n_obs)[0]

        if paired:  # scenario axis: the s-th plant drives on the s-th road, for its own horizon
            fn = jax.vmap(one, in_axes=(None, 0, 0, None, None), axis_name="gains")
            fn = jax.vmap(fn, in_axes=(0, None, None, 0, 0), axis_name="scenarios")
        else:
            fn = jax.vmap(lambda p, K, eps, road, _: one(p, K, eps, road), in_axes=(None, 0, 0, None, None),
                          axis_name="gains")
            if road_batched:
                fn = jax.vmap(fn, in_axes=(None, None, None, 0, None), axis_name="roads")
            if plant_batched:
                fn = jax.vmap(fn, in_axes=(0, None, None, None, None), axis_name="plants")
        return fn(p, K, eps, road, n_observed)

    return _per_device(run, len(axes) - 1)(p, K, eps, road, n_observed, substeps)


def _per_device(fn, n_lead: int):
    """``fn(p, K, eps, road, n_observed, substeps)`` run on each local device for its own
    share of the gain sets and of ``substeps`` (``jax.shard_map``), its result's gain axis
    after ``n_lead`` others.  Why: a batch-wide decision inside (RK4's repeat of a crossing
    interval) is then each device's own; taken over the whole sharded batch it was an
    all-reduce per sample interval that kept the two host devices in lockstep (measured:
    13 % slower at N = 2048, 2 s, against 1 % on one device)."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return fn
    mesh = Mesh(np.array(devices), ("batch",))
    rep, split = PartitionSpec(), PartitionSpec("batch")
    return jax.shard_map(fn, mesh=mesh, in_specs=(rep, split, split, rep, rep, split),
                         out_specs=PartitionSpec(*([None] * n_lead), "batch"), check_vma=False)


#: Tabulated roads (:class:`~jaxsusp.rollout.RoadTable`) are kept for reuse across calls (a
#: search or grid simulates the same scenario set every generation) up to this many, and
#: only while one is at most TABLE_BYTES; a longer horizon rotates phasors in the loop.
TABLE_CACHE = 16
TABLE_BYTES = 64 << 20
#: Substeps of the one table per road and horizon: the least common multiple of every count
#: a batch integrates at (RK4's up to RK4_SUBSTEP_LIMIT, ROS2's), so that each reads it.
TABLE_SUBSTEPS = math.lcm(*(int(v) * m for v in LADDER[LADDER <= RK4_SUBSTEP_LIMIT]
                            for m in ((1, REFINE) if v < REFINE_BELOW else (1,))), ROSENBROCK_SUBSTEPS)
_tables: OrderedDict = OrderedDict()


def _replicate(tree):
    """Place ``tree`` whole on every local device (the gain axis is sharded; the road is not)."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return tree
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


@partial(jax.jit, static_argnames=("n_steps", "dt", "batched"))
def _build_table(road, n_steps, dt, batched) -> RoadTable:
    build = partial(road_table, n_steps=n_steps, dt=dt, substeps=TABLE_SUBSTEPS)
    return jax.vmap(build)(road) if batched else build(road)


def _road_for(road: Road, n_steps: int, dt: float, batched: bool):
    """The road a batch integrates on: its :class:`RoadTable` (cached by the road's content
    and the schedule), or ``road`` itself when the table would exceed :data:`TABLE_BYTES`."""
    leaves = [np.asarray(v) for v in jax.tree_util.tree_leaves(road)]
    rows = leaves[0].shape[0] if batched else 1
    if rows * n_steps * (2 * TABLE_SUBSTEPS + 3) * 8 > TABLE_BYTES:
        return road
    digest = hashlib.sha1(b"".join(v.tobytes() + str(v.shape).encode() for v in leaves)).hexdigest()
    key = (digest, n_steps, float(dt), bool(batched))
    if key in _tables:
        _tables.move_to_end(key)
        return _tables[key]
    _tables[key] = _replicate(_build_table(road, n_steps, float(dt), batched))
    while len(_tables) > TABLE_CACHE:
        _tables.popitem(last=False)
    return _tables[key]


def simulate_batch(
    p: PlantParams,
    K: Float[Array, "N 2 6"],
    road: Road,
    duration: float | Float[Array, " S"] = 5.0,
    dt: float = DEFAULT_DT,
    road_batched: bool = False,
    plant_batched: bool = False,
    stiff: str = "implicit",
    eps: Float[Array, " N"] | float = 1.0,
    paired: bool = False,
    dtype: str = "float64",
) -> Metrics:
    """Metrics of N PDC gain sets, optionally over R stacked roads and P stacked plants.

    ``K``: ``(N, 2, 6)``; ``eps``: the sector ε each set was designed at, ``(N,)`` or one
    number (1: unknown, so every saturated sample counts against ``cert_violation``).  With
    ``road_batched`` the road's leaves carry a leading axis R
    (:func:`jaxsusp.roads.stack_roads`); with ``plant_batched`` the plant's carry P
    (:func:`jaxsusp.params.stack_params`).  The result's arrays have shape ``([P,] [R,] N)``
    as numpy; with ``paired`` the plant and road stacks share one scenario axis S (the s-th
    plant on the s-th road) and the shape is ``(S, N)``; ``duration`` may then be one horizon
    [s] per scenario (all run to the longest, each observed over its own).  One member that diverges is flagged in its own entry; the others are unaffected.
    Members with non-finite gains (``FLAG_NONFINITE``) or an unstable unsaturated closed loop
    (``FLAG_UNSTABLE``) are not integrated: their metrics are NaN.  Members that need more
    than :data:`RK4_SUBSTEP_LIMIT` RK4 substeps take the fixed-step Rosenbrock path (bounded
    cost); those beyond :data:`~jaxsusp.stepsize.MAX_SUBSTEPS` do too with
    ``stiff="implicit"``, go to diffrax's adaptive Kvaerno5 with ``stiff="adaptive"``
    (accurate, unbounded cost), or are flagged ``FLAG_TOO_STIFF`` with ``stiff="flag"``.  :func:`solver_histogram` says which members take which path.
    ``dtype="float32"``: the RK4 members integrate their state in single precision, summed
    with Kahan's compensation (the metrics' sums, maxima and the W_k filter stay double), a
    fast path checked against the float64 default in ``tests/test_sim_fast.py``; the
    Rosenbrock and adaptive paths stay float64.  Measured, 256 paper24-like sets, 5 s, against
    float64: RMS metrics within 2.5e-7 on road (25) and iso-C:4@8, peaks within 6.5e-6
    (max_voltage; 2.3e-5 for paper26-like sets at 12 substeps, 2 s); on a bump road rms_zs
    differed by 7.0e-6 (the compensation did not change it), hence not the default.
    Throughput: 4096 sets on road (25), 5 s, 3186–3351 against 1763–1794 design-sims/s in
    float64 (2 cores of an AVX2 AMD EPYC, 2026-12-22, two interleaved rounds).
    """
    require_x64()
    K = np.asarray(K, dtype=float)
    if K.ndim != 3 or K.shape[1:] != (2, 6):
        raise InputError(f"gains must have shape (N, 2, 6), got {K.shape}")
    if stiff not in ("implicit", "adaptive", "flag"):
        raise InputError(f"stiff must be 'implicit', 'adaptive' or 'flag', got {stiff!r}")
    if dtype not in DTYPES:
        raise InputError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    eps = np.broadcast_to(np.asarray(eps, dtype=float), K.shape[:1])
    n, observed = _horizon(p, road, duration, dt, paired)
    plant_batched, road_batched = plant_batched or paired, road_batched or paired
    sub = batch_substeps(p, K, dt, plant_batched)
    lead = _lead(p, road, plant_batched, road_batched, paired)
    route = route_of(sub, stiff)
    finite = np.all(np.isfinite(K), axis=(1, 2))
    flags = np.select([~finite, sub < 0, route == FLAGGED], [FLAG_NONFINITE, FLAG_UNSTABLE, FLAG_TOO_STIFF], 0)
    out = [np.array(v) for v in flagged_metrics(lead + (K.shape[0],), flags)]
    pending = []  # dispatch every call first (JAX runs them asynchronously), then collect
    calls = _calls(route, jax.local_device_count())
    table = _road_for(road, n, dt, road_batched) if any(c.routes[0] != ADAPTIVE for c in calls) else road
    for c in calls:
        on = road if c.routes[0] == ADAPTIVE else table
        m = programs.call(_run_gains, *_group_args(p, K[c.padded], eps[c.padded], on, c.routes, n, dt, observed,
                                                   road_batched, plant_batched, paired, dtype),
                          "simulate")
        pending.append((c, Metrics(*m)))
    for c, m in pending:
        for field, arr in zip(out, m):
            arr = np.asarray(arr)
            for members, offset in c.parts:
                field[..., members] = arr[..., offset: offset + members.size]
    return Metrics(*out)


def _lead(p, road, plant_batched: bool, road_batched: bool, paired: bool) -> tuple:
    """The batch axes before the gain axis: (P,) and/or (R,), or (S,) when ``paired``."""
    return ((leading(p),) if plant_batched else ()) + ((leading(road),) if road_batched and not paired else ())


def _horizon(p, road, duration, dt: float, paired: bool):
    """(samples the batch runs, samples observed per scenario ``(S,)`` or None) of
    :func:`simulate_batch`'s ``duration``; InputError for what does not fit."""
    durations = np.atleast_1d(np.asarray(duration, dtype=float))
    if durations.ndim != 1 or (durations.size > 1 and not paired):
        raise InputError("one duration per scenario needs paired=True (one number otherwise)")
    horizons = np.array([check_horizon(float(d), dt) for d in durations])
    if not paired:
        return int(horizons.max()), None
    if leading(p) != leading(road):
        raise InputError(f"paired needs as many plants as roads, got {leading(p)} and {leading(road)}")
    if durations.size not in (1, leading(p)):
        raise InputError(f"{durations.size} durations for {leading(p)} scenarios")
    return int(horizons.max()), jnp.asarray(np.broadcast_to(horizons, (leading(p),)))


def _group_args(p, K, eps, road, routes: tuple, n: int, dt: float, observed, road_batched: bool,
                plant_batched: bool, paired: bool, dtype: str) -> tuple[dict, dict]:
    """(dynamic, static) arguments of :func:`_run_gains` for one padded call ``K``
    ``(size, 2, 6)``, ``eps`` ``(size,)``, each device's share on its code of ``routes``
    (:func:`route_of` codes of one method; several only for small groups, see
    :func:`jaxsusp.schedule.calls`)."""
    # Groups below STATIC_GROUP share one program per method with a traced substep count:
    # no unrolling, and no compilation per count.
    route = routes[0]
    traced = route != ADAPTIVE and K.shape[0] < STATIC_GROUP
    static = ("ros2" if route == ROS2 else "rk4") if traced else int(route)
    steps = np.array([ROSENBROCK_SUBSTEPS if r == ROS2 else max(r, 1) for r in routes])
    return (dict(p=p, K=_shard(K), eps=_shard(eps), substeps=_shard(steps), road=road, n_observed=observed),
            dict(n_steps=n, dt=float(dt), static_route=static, road_batched=road_batched,
                 plant_batched=plant_batched, paired=paired, dtype=dtype))


def prepare_batch(p: PlantParams, road: Road, duration: float | Float[Array, " S"] = 5.0, dt: float = DEFAULT_DT,
                  sizes: tuple[int, ...] = (MIN_BUCKET,), methods: tuple[str, ...] = ("rk4", "ros2"),
                  road_batched: bool = False, plant_batched: bool = False, paired: bool = False,
                  dtype: str = "float64") -> None:
    """Load, without running them, the stored programs :func:`simulate_batch` (same
    arguments) runs for groups of up to ``sizes`` gain sets on ``methods`` (``"rk4"``,
    ``"ros2"``): the small groups' programs, whose substep count is traced (sizes padded
    below :data:`STATIC_GROUP`); those not stored yet are left to their first call
    (:func:`jaxsusp.programs.prepare`).  Also tabulates the road.  A search calls it while
    its solve workers start."""
    require_x64()
    codes = {"rk4": 1, "ros2": ROS2}
    if not set(methods) <= set(codes):
        raise InputError(f"methods must be among {', '.join(codes)}, got {', '.join(map(str, methods))}")
    n, observed = _horizon(p, road, duration, dt, paired)
    plant_batched, road_batched = plant_batched or paired, road_batched or paired
    table = _road_for(road, n, dt, road_batched)
    for size in sorted({bucket(int(s), jax.local_device_count()) for s in sizes}):
        if size >= STATIC_GROUP:
            continue
        for method in methods:
            args = _group_args(p, np.zeros((size, 2, 6)), np.ones(size), table,
                               (codes[method],) * jax.local_device_count(), n, dt, observed,
                               road_batched, plant_batched, paired, dtype)
            programs.prepare(_run_gains, *args, "simulate")
