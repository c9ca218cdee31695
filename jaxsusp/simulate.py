"""Simulation for users: one run, and batches of gain sets (× roads × plants), on the device.

Both call the one engine, :func:`jaxsusp.rollout.rollout`, with the metrics observer.  This
module is the host-side scheduler around it:

* the solver per gain set: RK4 at ``dt / substeps``, the substep count from the closed-loop
  spectra (:mod:`jaxsusp.stepsize`); gain sets too stiff for
  :data:`~jaxsusp.stepsize.MAX_SUBSTEPS` go to the implicit :class:`~jaxsusp.solvers.Adaptive`
  solver, or come back flagged with ``stiff="flag"``;
* a batch is split into groups of equal substep count, each group one ``jit(vmap(rollout))``
  call, padded to a bucket size so that a genetic algorithm's varying group sizes reuse
  compiled code, cut into chunks, and sharded over the local devices (on a CPU, one XLA host
  device per core: see :func:`jaxsusp.configure`).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from .config import require_x64
from .controllers import Controller, FuzzyPDC, IdealForce
from .errors import InputError
from .metrics import (
    DEFAULT_DT, FLAG_NONFINITE, FLAG_TOO_STIFF, FLAG_UNSTABLE, Metrics, MetricsObserver,
    check_horizon, flagged_metrics,
)
from .params import PlantParams
from .roads import Road
from .rollout import Trajectory, rollout
from .solvers import RK4, Adaptive
from .stepsize import substeps_for

__all__ = ["simulate", "simulate_batch", "substeps_of", "Trajectory"]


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
    grid t_k = k·dt.  ``substeps`` overrides the automatic choice; gains too stiff for the
    fixed-step path are integrated by the implicit adaptive solver instead.
    """
    require_x64()
    n = check_horizon(duration, dt)
    sub = substeps_of(p, ctrl, dt) if substeps is None else int(substeps)
    if sub < 0:
        return flagged_metrics((), FLAG_UNSTABLE), None
    solver = RK4(sub) if sub > 0 else Adaptive()
    return _run_one(p, ctrl, road, solver, n, float(dt), bool(record))


def _bucket(n: int, n_devices: int) -> int:
    """Padded group size: powers of two up to 256, then multiples of 256; ≥ ``n_devices``."""
    size = 1 << (n - 1).bit_length() if n <= 256 else -(-n // 256) * 256
    return -(-size // n_devices) * n_devices


def _shard(a: np.ndarray):
    """Place ``a`` on all local devices, split along its first (batch) axis."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return jnp.asarray(a)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.device_put(jnp.asarray(a), NamedSharding(mesh, PartitionSpec("batch")))


#: Largest batch one call integrates; larger groups run as several calls.  Measured on road
#: (25), 4096 gain sets: chunks of 1024 ran 1.7× faster than one call of 4096 (the working
#: set of a step then stays in cache).
CHUNK = 1024
#: Groups at least this large compile with a static (unrolled) substep count: 10–30 % faster
#: per step, worth a compilation; smaller groups share one program with a traced count.
STATIC_GROUP = 256


@partial(jax.jit, static_argnames=("n_steps", "dt", "static_substeps", "implicit", "road_batched",
                                   "plant_batched", "paired"))
def _run_gains(p, K, eps, road, n_steps, dt, substeps, static_substeps, implicit, road_batched,
               plant_batched, paired) -> Metrics:
    """vmap of :func:`rollout` over gains (and roads, plants), RK4 or the implicit solver.

    ``substeps`` is traced unless ``static_substeps`` is given: a genetic algorithm's small
    groups with varying substep counts then reuse one program per bucket size.
    """
    observer = MetricsObserver(dt)
    solver = Adaptive() if implicit else RK4(substeps if static_substeps is None else static_substeps)

    def one(p, K, eps, road):
        return rollout(p, FuzzyPDC(K, eps), road, solver, observer, n_steps, dt)[0]

    fn = jax.vmap(one, in_axes=(None, 0, 0, None))
    if paired:  # scenario axis: the s-th plant drives on the s-th road
        return jax.vmap(fn, in_axes=(0, None, None, 0))(p, K, eps, road)
    if road_batched:
        fn = jax.vmap(fn, in_axes=(None, None, None, 0))
    if plant_batched:
        fn = jax.vmap(fn, in_axes=(0, None, None, None))
    return fn(p, K, eps, road)


def _leading(tree) -> int | None:
    leaves = [np.shape(v) for v in jax.tree_util.tree_leaves(tree)]
    return leaves[0][0] if leaves and len(leaves[0]) else None


def simulate_batch(
    p: PlantParams,
    K: Float[Array, "N 2 6"],
    road: Road,
    duration: float = 5.0,
    dt: float = DEFAULT_DT,
    road_batched: bool = False,
    plant_batched: bool = False,
    stiff: str = "implicit",
    eps: Float[Array, " N"] | float = 1.0,
    paired: bool = False,
) -> Metrics:
    """Metrics of N PDC gain sets, optionally over R stacked roads and P stacked plants.

    ``K``: ``(N, 2, 6)``; ``eps``: the sector ε each set was designed at, ``(N,)`` or one
    number (1: unknown, so every saturated sample counts against ``cert_violation``).  With
    ``road_batched`` the road's leaves carry a leading axis R
    (:func:`jaxsusp.roads.stack_roads`); with ``plant_batched`` the plant's carry P
    (:func:`jaxsusp.params.stack_params`).  The result's arrays have shape ``([P,] [R,] N)``
    as numpy; with ``paired`` the plant and road stacks share one scenario axis S (the s-th
    plant on the s-th road) and the shape is ``(S, N)``.  One member that diverges is flagged in its own entry; the others are unaffected.
    Members with non-finite gains (``FLAG_NONFINITE``) or an unstable unsaturated closed loop
    (``FLAG_UNSTABLE``) are not integrated: their metrics are NaN.  Members too stiff
    for the fixed-step path go to the implicit solver (``stiff="implicit"``) or are flagged
    ``FLAG_TOO_STIFF`` (``stiff="flag"``).
    """
    require_x64()
    K = np.asarray(K, dtype=float)
    if K.ndim != 3 or K.shape[1:] != (2, 6):
        raise InputError(f"gains must have shape (N, 2, 6), got {K.shape}")
    if stiff not in ("implicit", "flag"):
        raise InputError(f"stiff must be 'implicit' or 'flag', got {stiff!r}")
    eps = np.broadcast_to(np.asarray(eps, dtype=float), K.shape[:1])
    n = check_horizon(duration, dt)
    if paired:
        plant_batched = road_batched = True
        if _leading(p) != _leading(road):
            raise InputError(f"paired needs as many plants as roads, got {_leading(p)} and {_leading(road)}")
    sub = batch_substeps(p, K, dt, plant_batched)
    lead = (_leading(p),) if plant_batched else ()
    lead += (_leading(road),) if road_batched and not paired else ()
    finite = np.all(np.isfinite(K), axis=(1, 2))
    flags = np.select([~finite, sub < 0, sub == 0], [FLAG_NONFINITE, FLAG_UNSTABLE, FLAG_TOO_STIFF], 0)
    out = [np.array(v) for v in flagged_metrics(lead + (K.shape[0],), flags)]
    groups = np.unique(sub[(sub > 0) | ((sub == 0) & (stiff == "implicit"))])
    pending = []  # dispatch every chunk first (JAX runs them asynchronously), then collect
    for s in groups:
        members = np.flatnonzero(sub == s)
        for start in range(0, members.size, CHUNK):
            idx = members[start : start + CHUNK]
            size = _bucket(idx.size, jax.local_device_count())
            padded = np.concatenate([idx, np.full(size - idx.size, idx[0])])
            static = int(s) if size >= STATIC_GROUP else None
            m = _run_gains(p, _shard(K[padded]), _shard(eps[padded]), road, n, float(dt),
                           jnp.asarray(max(int(s), 1)), static, bool(s == 0), road_batched,
                           plant_batched, paired)
            pending.append((idx, m))
    for idx, m in pending:
        for field, arr in zip(out, m):
            field[..., idx] = np.asarray(arr)[..., : idx.size]
    return Metrics(*out)


def batch_substeps(p: PlantParams, K: np.ndarray, dt: float, plant_batched: bool = False) -> np.ndarray:
    """Substeps per gain set ``(N,)`` over every plant of a stack: the stiffest plant sets the
    step; unstable (−1) or too stiff (0) on any plant decides the member."""
    plants = ([jax.tree_util.tree_map(lambda v, i=i: v[i], p) for i in range(_leading(p))]
              if plant_batched else [p])
    per_plant = np.array([substeps_for(q, K, dt) for q in plants])
    worst = per_plant.min(axis=0)
    return np.where(worst <= 0, worst, per_plant.max(axis=0))
