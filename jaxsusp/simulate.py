"""Simulation for users: one run, and batches of gain sets (× roads × plants), on the device.

Both call the one engine, :func:`jaxsusp.rollout.rollout`, with the metrics observer.  This
module is the host-side scheduler around it:

* the solver per gain set: RK4 at ``dt / substeps``, the substep count from the closed-loop
  spectra (:mod:`jaxsusp.stepsize`); gain sets that would need more than
  :data:`RK4_SUBSTEP_LIMIT` RK4 substeps go to the fixed-step implicit
  :class:`~jaxsusp.solvers.Rosenbrock` path, whose cost per member is bounded (a few times an
  ordinary member's); those too stiff for :data:`~jaxsusp.stepsize.MAX_SUBSTEPS` take it
  too, or diffrax's Kvaerno5 (``stiff="adaptive"``), or come back flagged
  (``stiff="flag"``); :func:`solver_histogram` counts the members per path;
* a batch is split into groups of equal substep count, each group one ``jit(vmap(rollout))``
  call, padded to a bucket size so that a genetic algorithm's varying group sizes reuse
  compiled code, cut into chunks, and sharded over the local devices (on a CPU, one XLA host
  device per core: see :func:`jaxsusp.configure`);
* every group reads the road off one :class:`~jaxsusp.rollout.RoadTable` per road and
  horizon, computed once and kept across calls (the road is the same for every member).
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
from .controllers import Controller, FuzzyPDC, IdealForce
from .errors import InputError
from .metrics import (
    DEFAULT_DT, FLAG_NONFINITE, FLAG_TOO_STIFF, FLAG_UNSTABLE, Metrics, MetricsObserver,
    check_horizon, flagged_metrics,
)
from .params import PlantParams
from .roads import Road
from .rollout import RoadTable, Trajectory, road_table, rollout
from .solvers import RK4, Adaptive, Rosenbrock
from .stepsize import LADDER, substeps_for

__all__ = ["simulate", "simulate_batch", "substeps_of", "solver_histogram", "Trajectory"]

#: RK4 substep counts above this go to the Rosenbrock path.  Measured (experiments/
#: bench_sim.py, batches of 256 alike members, 5 s of road (25), 2 cores): per member, RK4 at
#: 12 substeps costs 5.4× RK4 at 3 (the median design's count), at 24 about 11.5× (more than
#: the 8× of its arithmetic): beyond 12, RK4 would break the bound of 10× the median member
#: that a batch promises.
RK4_SUBSTEP_LIMIT = 12
#: ROS2 substeps per sample interval on the stiff path: 125 µs steps.  Measured against
#: scipy (5 s of road (25)): RMS metrics within 2.3e-5…3.9e-5 for paper26/paper27 (RK4 gets
#: 1e-9; ROS2 is second order: 16 substeps gave 6e-6…1e-5 at twice the cost, 13× an
#: ordinary member), and within 2.5e-5 of Radau for a spool gain of −4e7 (1 s).
ROSENBROCK_SUBSTEPS = 8
#: RK4 sample intervals in which the spool displacement x6 changes sign are integrated again
#: at this many times their substeps (:class:`~jaxsusp.solvers.RK4` ``refine``), decided for
#: the whole batch.  Measured on road (25), 5 s, against scipy: a paper24-like set's RMS
#: acceleration 1.21e-6 off at 3 substeps, 3.1e-7 with 2 (2.1e-7 with 4, 1.6e-7 with 8: the
#: remainder is RK4's own); paper24 itself 1.0e-7 either way.
REFINE = 2
#: ... but only for RK4 counts below this: at 6 substeps and more the crossings' error is
#: small without the repeat.  Measured against scipy (DOP853, rtol 1e-10), 5 s of road (25),
#: 3 certified grid designs per count, RMS acceleration with the repeat | without: at 2–4
#: substeps up to 1.0e-6 | 1.6e-6, at 6 up to 5.8e-9 | 1.7e-8, at 8 8.1e-10 | 2.4e-9, at 12
#: 4.1e-9 | 3.5e-9.  A grid chunk of 800 diverse designs on the 7 train scenarios, whose
#: members cross somewhere in almost every interval, paid the repeat nearly everywhere: its
#: groups at 6, 8 and 12 substeps took 2.4, 3.7 and 4.5 s with it.
REFINE_BELOW = 6


@partial(jax.jit, static_argnames=("solver", "n_steps", "dt", "record"))
def _run_one(p, ctrl, road, solver, n_steps, dt, record):
    return rollout(p, ctrl, road, solver, MetricsObserver(dt), n_steps, dt, record)


def substeps_of(p: PlantParams, ctrl: Controller, dt: float) -> int:
    """Substeps for one controller: 1 for the ideal-force baselines, else see ``substeps_for``."""
    if isinstance(ctrl, IdealForce):
        return 1
    return int(substeps_for(p, np.asarray(ctrl.K)[None], dt)[0])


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
    solver = RK4(sub) if explicit else _solver(int(_route(np.array([sub]), "implicit")[0]))
    if record:
        return _run_one(p, ctrl, road, solver, n, float(dt), True)
    leaves = programs.call(_run_one, dict(p=p, ctrl=ctrl, road=road),
                           dict(solver=solver, n_steps=n, dt=float(dt), record=False), "simulate_one")
    return Metrics(*leaves), None


#: Route codes of :func:`_route`, beside RK4's substep count (> 0).
_ROS2, _ADAPTIVE, _FLAGGED = -100, -200, -300


def _route(sub: np.ndarray, stiff: str) -> np.ndarray:
    """Per member: its RK4 substep count, or ``_ROS2``/``_ADAPTIVE``; ``_FLAGGED`` for the
    unstable and non-finite (sub < 0).  ``stiff`` decides only for the members beyond
    :data:`~jaxsusp.stepsize.MAX_SUBSTEPS` (sub = 0); those between
    :data:`RK4_SUBSTEP_LIMIT` and it take ROS2 whatever ``stiff`` says, as RK4 integrated
    them before, so that ``stiff="flag"`` flags no more members than it used to."""
    code = {"implicit": _ROS2, "adaptive": _ADAPTIVE, "flag": _FLAGGED}[stiff]
    return np.where(sub < 0, _FLAGGED, np.where(sub == 0, code, np.where(sub > RK4_SUBSTEP_LIMIT, _ROS2, sub)))


def _solver(route: int, axes: tuple = ()):
    if route == _ROS2:
        return Rosenbrock(ROSENBROCK_SUBSTEPS)
    if route == _ADAPTIVE:
        return Adaptive()
    return RK4(int(route), REFINE, axes, refine_below=REFINE_BELOW)


def solver_histogram(p: PlantParams, K: Float[Array, "N 2 6"], dt: float = DEFAULT_DT,
                     plant_batched: bool = False, stiff: str = "implicit") -> dict[str, int]:
    """How :func:`simulate_batch` would integrate N gain sets: counts per path, e.g.
    ``{"rk4x3": 4000, "rk4x12": 90, "ros2x8": 6, "unstable": 2}`` (``rk4xS``: RK4 with S
    substeps per sample; ``ros2xS``: the stiff path; ``adaptive``: Kvaerno5; ``unstable``,
    ``nonfinite``, ``too_stiff``: flagged, not integrated)."""
    K = np.asarray(K, dtype=float)
    sub = batch_substeps(p, K, dt, plant_batched)
    route = _route(sub, stiff)
    finite = np.all(np.isfinite(K), axis=(1, 2))
    fixed = {_ROS2: f"ros2x{ROSENBROCK_SUBSTEPS}", _ADAPTIVE: "adaptive", _FLAGGED: "too_stiff"}
    names = ["nonfinite" if not ok else "unstable" if s < 0 else fixed.get(int(r), f"rk4x{r}")
             for ok, s, r in zip(finite, sub, route)]
    keys, counts = np.unique(names, return_counts=True)
    rk4 = sorted((int(k[4:]), str(k), int(c)) for k, c in zip(keys, counts) if k.startswith("rk4x"))
    rest = [(str(k), int(c)) for k, c in zip(keys, counts) if not k.startswith("rk4x")]
    return {k: c for _, k, c in rk4} | dict(rest)


#: The smallest padded group.  Measured on the 7 train scenarios (paper24-like sets, 3
#: substeps, best of 3, 2 host devices): groups of 1, 2, 4 and 8 sets took 0.15–0.20 s alike
#: (the kernels' launches cost, not the members), 16 took 0.26 s, 32 0.47 s; a search traced a
#: program for each of 2, 4 and 8 before (about 1.1 s each, every process).
MIN_BUCKET = 8


def _bucket(n: int, n_devices: int) -> int:
    """Padded group size: powers of two from MIN_BUCKET up to 256, then multiples of 256;
    ≥ ``n_devices``."""
    size = max(MIN_BUCKET, 1 << (n - 1).bit_length()) if n <= 256 else -(-n // 256) * 256
    return -(-size // n_devices) * n_devices


def _shard(a: np.ndarray):
    """Place ``a`` on all local devices, split along its first (batch) axis."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return jnp.asarray(a)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.device_put(jnp.asarray(a), NamedSharding(mesh, PartitionSpec("batch")))


#: Largest batch one call integrates; larger groups run as several calls.  Measured on road
#: (25), 4096 gain sets, 2 host devices: with the (N, 6) state and batched dots, chunks of
#: 1024 ran 1.7× faster than one call of 4096 (the working set of a step then stayed in
#: cache); with the elementwise stage loop (a tuple state, :func:`jaxsusp.solvers.rk4_step`)
#: chunks of 2048 and one call of 4096 ran alike and 1.25–1.3× faster than chunks of 1024
#: (2 s horizon, interleaved, load ~4: 1.24 and 1.22 s against 1.58 s).
CHUNK = 2048
#: Groups at least this large compile with a static (unrolled) substep count: 10–30 % faster
#: per step, worth a compilation; smaller groups share one program with a traced count.
STATIC_GROUP = 256


#: Precisions of :func:`simulate_batch`'s ``dtype``.
DTYPES = ("float64", "float32")


def _single(tree):
    """``tree`` with its floating leaves in float32 (integers and static fields unchanged)."""
    return jax.tree_util.tree_map(
        lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


@partial(jax.jit, static_argnames=("n_steps", "dt", "static_route", "road_batched",
                                   "plant_batched", "paired", "dtype"))
def _run_gains(p, K, eps, road, n_steps, dt, substeps, static_route, road_batched,
               plant_batched, paired, n_observed=None, dtype="float64") -> Metrics:
    """vmap of :func:`rollout` over gains (and roads, plants), with the solver of
    ``static_route`` (a :func:`_route` code); ``"rk4"`` or ``"ros2"``: that method with a
    traced ``substeps``, so that a genetic algorithm's small groups with varying substep
    counts reuse one program per bucket size.  ``road``: a Road or its RoadTable.
    ``n_observed`` (paired only): samples observed per scenario ``(S,)``.  ``dtype``
    ``"float32"``: an RK4 route integrates in single precision (see :func:`simulate_batch`).
    """
    observer = MetricsObserver(dt)
    rk4 = static_route == "rk4" or (isinstance(static_route, int) and static_route > 0)
    if dtype == "float32" and rk4:
        p, K, eps, road = _single((p, K, eps, road))
    # Every vmap axis is named, so that RK4's repeat of a crossing interval is decided once
    # for the whole batch (a branch, not a select that would run it for every interval).
    axes = ("gains",) + (("scenarios",) if paired else (("roads",) if road_batched else ())
                         + (("plants",) if plant_batched else ()))
    if static_route == "rk4":  # a small group: see STATIC_GROUP
        solver = RK4(substeps, REFINE, axes, unroll_stages=True, refine_below=REFINE_BELOW)
    elif static_route == "ros2":
        solver = Rosenbrock(substeps)
    else:
        solver = _solver(static_route, axes)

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
    return _per_device(fn, len(axes) - 1)(p, K, eps, road, n_observed)


def _per_device(fn, n_lead: int):
    """``fn(p, K, eps, road, n_observed)`` run on each local device for its own share of the
    gain sets (``jax.shard_map``), its result's gain axis after ``n_lead`` others.  Why: a
    batch-wide decision inside (RK4's repeat of a crossing interval) is then each device's
    own; taken over the whole sharded batch it was an all-reduce per sample interval that
    kept the two host devices in lockstep (measured: 13 % slower at N = 2048, 2 s, against
    1 % on one device)."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return fn
    mesh = Mesh(np.array(devices), ("batch",))
    rep, split = PartitionSpec(), PartitionSpec("batch")
    return jax.shard_map(fn, mesh=mesh, in_specs=(rep, split, split, rep, rep),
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


def _calls(route: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """The calls of a batch: (members, route code), a group per route cut into chunks of
    :data:`CHUNK`.  (One call for the small RK4 groups together, each member at its own
    count under a vmapped loop bound, measured slower than a call per count: 9.6–10.0 s
    against 1.0–1.5 s for a search generation of 24 designs on the train set.)"""
    return [(members[i:i + CHUNK], int(r)) for r in np.unique(route[route != _FLAGGED])
            for members in [np.flatnonzero(route == r)] for i in range(0, members.size, CHUNK)]


def _leading(tree) -> int | None:
    leaves = [np.shape(v) for v in jax.tree_util.tree_leaves(tree)]
    return leaves[0][0] if leaves and len(leaves[0]) else None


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
    ``dtype="float32"``: the RK4 members integrate their state in single precision (the
    metrics' sums, maxima and the W_k filter stay double), a fast path checked against the
    float64 default in ``tests/test_sim_fast.py``; the Rosenbrock and adaptive paths stay
    float64.  Measured on road (25), 5 s, 2048 paper24-like sets, 2 host devices: 1.29× the
    throughput, RMS metrics within 2.3e-7 (rms_accel), 1.2e-6 (rms_zs) of float64 and peaks
    within 7e-6 (max_voltage; 1.3e-5 for paper26 at 12 substeps); on a bump road rms_zs
    differed by 7.8e-6, hence not the default.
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
    durations = np.atleast_1d(np.asarray(duration, dtype=float))
    if durations.ndim != 1 or (durations.size > 1 and not paired):
        raise InputError("one duration per scenario needs paired=True (one number otherwise)")
    horizons = np.array([check_horizon(float(d), dt) for d in durations])
    n = int(horizons.max())
    observed = None
    if paired:
        plant_batched = road_batched = True
        if _leading(p) != _leading(road):
            raise InputError(f"paired needs as many plants as roads, got {_leading(p)} and {_leading(road)}")
        if durations.size not in (1, _leading(p)):
            raise InputError(f"{durations.size} durations for {_leading(p)} scenarios")
        observed = jnp.asarray(np.broadcast_to(horizons, (_leading(p),)))
    sub = batch_substeps(p, K, dt, plant_batched)
    lead = (_leading(p),) if plant_batched else ()
    lead += (_leading(road),) if road_batched and not paired else ()
    route = _route(sub, stiff)
    finite = np.all(np.isfinite(K), axis=(1, 2))
    flags = np.select([~finite, sub < 0, route == _FLAGGED], [FLAG_NONFINITE, FLAG_UNSTABLE, FLAG_TOO_STIFF], 0)
    out = [np.array(v) for v in flagged_metrics(lead + (K.shape[0],), flags)]
    pending = []  # dispatch every call first (JAX runs them asynchronously), then collect
    calls = _calls(route)
    table = _road_for(road, n, dt, road_batched) if any(r != _ADAPTIVE for _, r in calls) else road
    for idx, r in calls:
        size = _bucket(idx.size, jax.local_device_count())
        padded = np.concatenate([idx, np.full(size - idx.size, idx[0])])
        # Groups below STATIC_GROUP share one program per method with a traced substep count:
        # no unrolling, and no compilation per count.
        traced = r != _ADAPTIVE and size < STATIC_GROUP
        static = ("ros2" if r == _ROS2 else "rk4") if traced else int(r)
        steps = jnp.asarray(ROSENBROCK_SUBSTEPS if r == _ROS2 else max(r, 1))
        m = programs.call(
            _run_gains, dict(p=p, K=_shard(K[padded]), eps=_shard(eps[padded]), substeps=steps,
                             road=road if r == _ADAPTIVE else table, n_observed=observed),
            dict(n_steps=n, dt=float(dt), static_route=static, road_batched=road_batched,
                 plant_batched=plant_batched, paired=paired, dtype=dtype), "simulate")
        pending.append((idx, Metrics(*m)))
    for idx, m in pending:
        for field, arr in zip(out, m):
            field[..., idx] = np.asarray(arr)[..., : idx.size]
    return Metrics(*out)


def batch_substeps(p: PlantParams, K: np.ndarray, dt: float, plant_batched: bool = False) -> np.ndarray:
    """Substeps per gain set ``(N,)`` over every plant of a stack: the stiffest plant sets the
    step; unstable (−1) or too stiff (0) on any plant decides the member."""
    # numpy leaves: the plant matrices are then built by numpy arithmetic, not by one JAX
    # dispatch per scalar operation (0.17 s a search generation, 7 plants, before)
    p = jax.tree_util.tree_map(np.asarray, p)
    plants = ([jax.tree_util.tree_map(lambda v, i=i: v[i], p) for i in range(_leading(p))]
              if plant_batched else [p])
    per_plant = np.array([substeps_for(q, K, dt) for q in plants])
    worst = per_plant.min(axis=0)
    return np.where(worst <= 0, worst, per_plant.max(axis=0))
