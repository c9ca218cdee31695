"""Simulation: one run, and batches of gain sets (× roads × plants) on the JAX device.

The fixed-step path integrates with RK4 at ``dt / substeps``, the substep count chosen per
gain set from the closed-loop spectra (:mod:`jaxsusp.stepsize`), and accumulates metrics on
the sample grid t_k = k·dt.  Gain sets too stiff for :data:`~jaxsusp.stepsize.MAX_SUBSTEPS`
go to diffrax's implicit Kvaerno5 (:mod:`jaxsusp.simulate_diffrax`), or come back flagged
with ``stiff="flag"``.  A batch is split into groups of equal substep count, each group one
``jit(vmap(...))`` call, padded to a bucket size so that a genetic algorithm's varying group
sizes reuse compiled code, and sharded over the local devices (on a CPU, one XLA host device
per core: see :mod:`jaxsusp`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from .controllers import FuzzyPDC, Passive, Skyhook
from .dynamics import observe, step, system
from .errors import InputError
from .metrics import (
    DEFAULT_DT, FLAG_NONFINITE, FLAG_TOO_STIFF, FLAG_UNSTABLE, Metrics, Sample, accumulate, check_horizon,
    finalize, init_accumulator,
)
from .params import PlantParams
from .roads import Road
from .simulate_diffrax import run_adaptive, run_adaptive_jit
from .stepsize import substeps_for

class Trajectory(NamedTuple):
    """Time histories on the sample grid (leading axis: time)."""

    t: Float[Array, " T"]
    x: Float[Array, "T 6"]
    sample: Sample


def rollout(p: PlantParams, ctrl, road: Road, dt, n_steps: int, substeps, record: bool):
    """One run from x(0) = 0 at a fixed RK4 step ``dt / substeps``: (Metrics, Trajectory or None).

    Pure; batch with ``jax.vmap`` from outside.  ``substeps`` may be a Python int (unrolled,
    differentiable by ``jax.grad``) or a traced integer (one compiled program serves every
    substep count, forward only).  The caller picks it (:func:`jaxsusp.stepsize.substeps_for`):
    no stability check is made here.
    """
    sys = system(p)
    h = dt / substeps
    unroll = {"unroll": min(substeps, 8)} if isinstance(substeps, int) else {}

    def sample_interval(carry, k):
        x, acc = carry
        t0 = k * dt
        x = jax.lax.fori_loop(0, substeps, lambda j, x: step(sys, ctrl, road, x, t0 + j * h, h), x, **unroll)
        s = observe(sys, ctrl, road, x, t0 + dt)
        return (x, accumulate(acc, s)), ((x, s) if record else None)

    x0 = jnp.zeros(6)
    (_, acc), ys = jax.lax.scan(sample_interval, (x0, init_accumulator()), jnp.arange(n_steps))
    metrics = finalize(acc, n_steps)
    if not record:
        return metrics, None
    t = dt * jnp.arange(1, n_steps + 1)
    return metrics, Trajectory(t, ys[0], ys[1])


#: :func:`rollout` compiled with a static substep count: differentiable (wrap the loss in
#: ``jax.checkpoint`` for long horizons).
run_fixed_step = jax.jit(rollout, static_argnames=("n_steps", "substeps", "record"))


def substeps_of(p: PlantParams, ctrl, dt: float) -> int:
    """Substeps for one controller: 1 for the ideal-force baselines, else see ``substeps_for``."""
    if not ctrl.hydraulic:
        return 1
    return int(substeps_for(p, np.asarray(ctrl.K)[None], dt)[0])


def simulate(
    p: PlantParams,
    ctrl: Passive | Skyhook | FuzzyPDC,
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
    n = check_horizon(duration, dt)
    sub = substeps_of(p, ctrl, dt) if substeps is None else int(substeps)
    if sub < 0:
        return _flagged_metrics((), FLAG_UNSTABLE), None
    if sub > 0:
        return run_fixed_step(p, ctrl, road, dt, n, sub, record)
    metrics, xs, samples, _ = run_adaptive_jit(p, ctrl, road, dt, n)
    return metrics, (Trajectory(dt * jnp.arange(1, n + 1), xs, samples) if record else None)


def _flagged_metrics(shape, flags) -> Metrics:
    """NaN metrics for members that are not integrated; ``flags`` broadcasts to ``shape``."""
    nan = np.full(shape, np.nan)
    return Metrics(*([nan] * 14), valid=np.zeros(shape, bool), flags=np.full(shape, flags))


def _bucket(n: int, n_devices: int) -> int:
    """Padded group size: powers of two up to 256, then multiples of 256; ≥ ``n_devices``."""
    size = 1 << (n - 1).bit_length() if n <= 256 else -(-n // 256) * 256
    return -(-size // n_devices) * n_devices


def _shard(K: np.ndarray):
    """Place the gains on all local devices, split along the batch axis."""
    devices = jax.local_devices()
    if len(devices) == 1:
        return jnp.asarray(K)
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.device_put(jnp.asarray(K), NamedSharding(mesh, PartitionSpec("batch")))


#: Largest batch one call integrates; larger groups run as several calls.  Measured on road
#: (25), 4096 gain sets: chunks of 1024 ran 1.7× faster than one call of 4096 (the working
#: set of a step then stays in cache).
CHUNK = 1024
#: Groups at least this large compile with a static (unrolled) substep count: 10–30 % faster
#: per step, worth a compilation; smaller groups share one program with a traced count.
STATIC_GROUP = 256


@partial(jax.jit, static_argnames=("n_steps", "static_substeps", "implicit", "road_batched", "plant_batched"))
def _run_gains(p, K, road, dt, n_steps, substeps, static_substeps, implicit, road_batched, plant_batched) -> Metrics:
    """vmap over gains (and roads, plants) of one run, RK4 or the implicit solver.

    ``substeps`` is traced unless ``static_substeps`` is given: a genetic algorithm's small
    groups with varying substep counts then reuse one program per bucket size.
    """

    def one(p, K, road):
        if implicit:
            return run_adaptive(p, FuzzyPDC(K), road, dt, n_steps)[0]
        sub = substeps if static_substeps is None else static_substeps
        return rollout(p, FuzzyPDC(K), road, dt, n_steps, sub, False)[0]

    fn = jax.vmap(one, in_axes=(None, 0, None))
    if road_batched:
        fn = jax.vmap(fn, in_axes=(None, None, 0))
    if plant_batched:
        fn = jax.vmap(fn, in_axes=(0, None, None))
    return fn(p, K, road)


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
) -> Metrics:
    """Metrics of N PDC gain sets, optionally over R stacked roads and P stacked plants.

    ``K``: ``(N, 2, 6)``.  With ``road_batched`` the road's leaves carry a leading axis R
    (:func:`jaxsusp.roads.stack_roads`); with ``plant_batched`` the plant's carry P
    (:func:`jaxsusp.params.stack_params`).  The result's arrays have shape ``([P,] [R,] N)``
    as numpy.  One member that diverges is flagged in its own entry; the others are unaffected.
    Members with non-finite gains (``FLAG_NONFINITE``) or an unstable unsaturated closed loop
    (``FLAG_UNSTABLE``) are not integrated: their metrics are NaN.  Members too stiff
    for the fixed-step path go to the implicit solver (``stiff="implicit"``) or are flagged
    ``FLAG_TOO_STIFF`` (``stiff="flag"``).
    """
    K = np.asarray(K, dtype=float)
    if K.ndim != 3 or K.shape[1:] != (2, 6):
        raise InputError(f"gains must have shape (N, 2, 6), got {K.shape}")
    if stiff not in ("implicit", "flag"):
        raise InputError(f"stiff must be 'implicit' or 'flag', got {stiff!r}")
    n = check_horizon(duration, dt)
    plants = (
        [jax.tree_util.tree_map(lambda v, i=i: v[i], p) for i in range(_leading(p))]
        if plant_batched else [p]
    )
    per_plant = np.array([substeps_for(q, K, dt) for q in plants])
    # The stiffest plant sets the step; unstable or too stiff on any plant decides the member.
    worst = per_plant.min(axis=0)
    sub = np.where(worst <= 0, worst, per_plant.max(axis=0))
    lead = (_leading(p),) if plant_batched else ()
    lead += (_leading(road),) if road_batched else ()
    finite = np.all(np.isfinite(K), axis=(1, 2))
    flags = np.select([~finite, sub < 0, sub == 0], [FLAG_NONFINITE, FLAG_UNSTABLE, FLAG_TOO_STIFF], 0)
    out = [np.array(v) for v in _flagged_metrics(lead + (K.shape[0],), flags)]
    groups = np.unique(sub[(sub > 0) | ((sub == 0) & (stiff == "implicit"))])
    pending = []  # dispatch every chunk first (JAX runs them asynchronously), then collect
    for s in groups:
        members = np.flatnonzero(sub == s)
        for start in range(0, members.size, CHUNK):
            idx = members[start : start + CHUNK]
            size = _bucket(idx.size, jax.local_device_count())
            padded = np.concatenate([idx, np.full(size - idx.size, idx[0])])
            static = int(s) if size >= STATIC_GROUP else None
            m = _run_gains(p, _shard(K[padded]), road, dt, n, jnp.asarray(max(int(s), 1)), static,
                           bool(s == 0), road_batched, plant_batched)
            pending.append((idx, m))
    for idx, m in pending:
        for field, arr in zip(out, m):
            field[..., idx] = np.asarray(arr)[..., : idx.size]
    return Metrics(*out)
