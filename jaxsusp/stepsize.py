"""Step-size choice for the fixed-step RK4 path, from the closed-loop spectra.

The trap of this plant: the spool loop makes the closed loop stiff (eigenvalues near −5e3 s⁻¹
for paper24, −5e4 for paper27, −1e7 for gains a search may propose).  An RK4 step is stable
for an eigenvalue λ when h·λ lies inside the RK4 stability region; we take the largest such h
over the unsaturated closed loops A(f) + B2·K_h(f), f across [f_min, f_max] (memberships
matching), and over the open loop A(f) (the saturated case), times a safety factor.
The base sample interval ``dt`` is then split into a number of substeps from a short ladder
(1, 2, 3, 4, 6, 8, 12, …: powers of two and 1.5 times them), so that batches fall into few
groups that each compile once.  Measured on road (25): beyond the stability limit RK4 does not
always blow up — saturation bounds the error and paper26 at 1.35× the limit returned an RMS
0.13 % off, a plausible wrong number — hence the margin.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from .model import input_matrix, membership, state_matrix
from .params import PlantParams

#: Largest RK4 substep count the table returns; stiffer designs get 0 and go to the stiff
#: path that ``simulate_batch(..., stiff=...)`` names (the scheduler already sends designs
#: beyond ``jaxsusp.routes.RK4_SUBSTEP_LIMIT`` to the fixed-step Rosenbrock path).
MAX_SUBSTEPS = 128
#: Fraction of the RK4 stability limit actually used.
SAFETY = 0.8


def _rk4_amplification(r, direction):
    """|R(z)| of classical RK4, R(z) = 1 + z + z²/2 + z³/6 + z⁴/24, at z = r·direction."""
    z = r * direction
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def _rk4_ray_limits(n_angles: int = 721, n_r: int = 30000, coarse: int = 100):
    """r*(θ): distance from 0 to the RK4 stability boundary along direction e^{iθ}, θ ∈ [π/2, π].

    The first radius on the grid r = 3k/n_r (k = 1…n_r) where |R| exceeds 1, minus one grid
    step.  Found on every ``coarse``-th grid point first, then on the fine grid within the
    bracket: the same table as scanning the whole fine grid (checked in the tests), in 20 ms
    instead of the 3.4 s that made this module the slowest import of ``jaxsusp simulate``.
    """
    theta = np.linspace(np.pi / 2, np.pi, n_angles)
    r = np.linspace(0.0, 3.0, n_r + 1)[1:]
    e = np.exp(1j * theta)[:, None]
    out_c = _rk4_amplification(r[coarse - 1 :: coarse][None, :], e) > 1.0 + 1e-12
    exits = out_c.any(axis=1)
    lo = np.maximum(np.where(exits, out_c.argmax(axis=1), 0) * coarse - coarse, 0)
    idx = np.minimum(lo[:, None] + np.arange(2 * coarse)[None, :], r.size - 1)
    out_f = _rk4_amplification(r[idx], e) > 1.0 + 1e-12
    first = idx[np.arange(n_angles), out_f.argmax(axis=1)]
    first = np.where(exits & out_f.any(axis=1), first, r.size - 1)
    return theta, r[np.maximum(first - 1, 0)]


_THETA, _RSTAR = _rk4_ray_limits()
# Along the imaginary axis itself the region's edge is at 2√2; the table's first entry can
# be 0 because |R(iy)| exceeds 1 by rounding only; use the analytic value there.
_RSTAR[0] = 2.0 * np.sqrt(2.0)


def rk4_max_step(eigenvalues: np.ndarray) -> np.ndarray:
    """Largest stable RK4 step [s] for each set of eigenvalues (last axis), no safety factor.

    Eigenvalues with Re λ ≥ 0 are ignored here (see :func:`is_unstable`).
    """
    lam = np.asarray(eigenvalues, dtype=complex)
    mag = np.abs(lam)
    theta = np.abs(np.angle(lam))
    rstar = np.interp(np.clip(theta, np.pi / 2, np.pi), _THETA, _RSTAR)
    with np.errstate(divide="ignore"):
        h = np.where((mag > 0) & (lam.real < 0), rstar / np.where(mag > 0, mag, 1.0), np.inf)
    return h.min(axis=-1)


def is_unstable(eigenvalues: np.ndarray) -> np.ndarray:
    """True where any eigenvalue (last axis) has Re λ ≥ 0."""
    return np.any(np.asarray(eigenvalues).real >= 0, axis=-1)


def closed_loop_eigenvalues(p: PlantParams, K: np.ndarray, n_f: int = 3) -> np.ndarray:
    """Eigenvalues of A(f) + B2·K_h(f) and of A(f), f on ``n_f`` points of [f_min, f_max].

    ``K`` has shape ``(..., 2, 6)``; the result has shape ``(..., 2·n_f·6)``.  The open loop
    A(f) is the same for every gain set: its eigenvalues are computed once per f and
    broadcast (computed per set, they were half of the 112 ms this took for 4096 sets, 8 %
    of that batch's whole simulation in float64 and 12 % in float32).
    """
    K = np.asarray(K, dtype=float)
    B2, frozen = _frozen_loops(p, n_f)
    loops, opens = [], []
    for A, h1, open_eig in frozen:
        Kh = h1 * K[..., 0, :] + (1.0 - h1) * K[..., 1, :]
        loops.append(A + B2 * Kh[..., None, :])
        opens.append(np.broadcast_to(open_eig, K.shape[:-2] + (6,)))
    closed = _eigvals(np.stack(loops))
    return np.concatenate([e for pair in zip(closed, opens) for e in pair], axis=-1)


_FROZEN: dict = {}  # (the plant's values, n_f) → _frozen_loops' answer
_FROZEN_MAX = 64


def _frozen_loops(p: PlantParams, n_f: int):
    """(B2, [(A(f), h1(f), eigenvalues of A(f))] for f on ``n_f`` points of [f_min, f_max]),
    kept per plant: they do not depend on the gains.  Why: built by :mod:`jaxsusp.model`'s
    JAX arithmetic, they cost about 24 ms of each search generation's simulation call (7
    plants × 3 f; cProfile, 24 designs on ``train``), the same every generation.  A plant
    whose values are not plain numbers (a stack, a tracer) is computed, not kept."""
    try:
        key = (tuple(float(v) for v in jax.tree_util.tree_leaves(p)), int(n_f))
    except TypeError:  # not scalars: no key
        key = None
    hit = _FROZEN.get(key) if key is not None else None
    if hit is None:
        terms = []
        for f in np.linspace(float(p.fmin), float(p.fmax), n_f):
            A = np.asarray(state_matrix(p, f))
            terms.append((A, float(membership(p, f)), np.linalg.eigvals(A)))
        hit = (np.asarray(input_matrix(p)), terms)
        for a in (hit[0], *(a for t in terms for a in (t[0], t[2]))):
            a.setflags(write=False)  # shared by every later call
        if key is not None:
            if len(_FROZEN) >= _FROZEN_MAX:
                _FROZEN.clear()
            _FROZEN[key] = hit
    return hit


#: Stacks of at least this many matrices are split over threads (numpy's LAPACK loop
#: releases the GIL): 12288 6×6 eigenvalue problems took 37 ms on two threads against 61 ms
#: on one.
THREADED_FROM = 2048
_pool: dict = {}  # pid → its executor (a forked child gets its own: the parent's threads are not in it)


def _eigvals(M: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvals`` of a stack (..., n, n), split over the CPU's threads when large."""
    flat = M.reshape((-1,) + M.shape[-2:])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    workers = min(cores, 8)
    if flat.shape[0] < THREADED_FROM or workers < 2:
        return np.linalg.eigvals(M)
    pool = _pool.get(os.getpid())
    if pool is None:
        pool = _pool[os.getpid()] = ThreadPoolExecutor(workers, thread_name_prefix="jaxsusp-eig")
    parts = list(pool.map(np.linalg.eigvals, np.array_split(flat, workers)))
    return np.concatenate(parts).reshape(M.shape[:-1])


#: Allowed substep counts: powers of two and 1.5 times them, up to MAX_SUBSTEPS.
LADDER = np.array(sorted({1} | {m * 2**k for k in range(11) for m in (2, 3)}))
LADDER = LADDER[LADDER <= MAX_SUBSTEPS]


def substeps_for(p: PlantParams, K: np.ndarray, dt: float, safety: float = SAFETY) -> np.ndarray:
    """Substeps per sample interval ``dt`` for each gain set, from :data:`LADDER`.

    ``K``: ``(N, 2, 6)``.  0: too stiff for :data:`MAX_SUBSTEPS`; −1: unstable closed loop
    (:func:`is_unstable`) or non-finite gains, not worth integrating.
    """
    K = np.asarray(K, dtype=float)
    finite = np.all(np.isfinite(K), axis=(-2, -1))
    Ks = np.where(finite[..., None, None], K, 0.0)
    eig = closed_loop_eigenvalues(p, Ks)
    h = safety * rk4_max_step(eig)
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.where(h > 0, dt / h, np.inf)
    pos = np.searchsorted(LADDER, need, side="left")  # smallest rung >= need
    n = np.where(pos < LADDER.size, LADDER[np.minimum(pos, LADDER.size - 1)], 0)
    return np.where(finite & ~is_unstable(eig), n, -1).astype(int)
