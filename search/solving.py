"""The LMI side of an evaluation: what a solve worker runs, and how a generation's (or a grid
chunk's) points are dealt out to the workers (:func:`solve_points`).

The synthesis function's contract is :mod:`search.evaluate`'s; :data:`synthesize` is the real
one.  Everything a worker receives here is picklable and module level.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from .executors import SolvePool, TaskFailure


def _solved(res) -> dict:
    """The synthesis-function dict of one :class:`jaxsusp.synthesis.DesignResult`."""
    scope = res.as_dict()
    return {
        "outcome": str(res.outcome.value),
        "gamma": float(res.gamma) if res.gamma is not None else math.nan,
        "K": None if res.K is None else np.asarray(res.K, dtype=float).reshape(2, 6),
        "reason": str(res.reason or ""),
        "status": str(res.status or ""),
        "solve_time": float(res.solve_time),
        "solver": str(res.solver or ""),
        "guaranteed_road_energy": scope.get("guaranteed_road_energy"),
        "ellipsoid_in_ts_region": scope.get("ellipsoid_in_ts_region"),
    }


class Synthesize:
    """Adapter to :mod:`jaxsusp.synthesis`: the one place that knows its API.

    Called with one point it runs :func:`~jaxsusp.synthesis.design`; :meth:`many` runs
    :func:`~jaxsusp.synthesis.design_many` over a chunk (each stage of the chunk in one batch
    of the chosen LMI backend).  Picklable: workers receive it with their task.
    """

    def __call__(self, eps: float, rho: float, **options) -> dict:
        from jaxsusp import synthesis

        return _solved(synthesis.design(float(eps), float(rho), **options))

    def granule(self, options: dict) -> int:
        """Points the chosen LMI backend solves as one batch (see :func:`task_indices`)."""
        from jaxsusp.lmi_backends import batch_rows

        return batch_rows(str(options.get("backend", "cvxpy")))

    def many(self, points, **options) -> list[dict]:
        from jaxsusp import synthesis

        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        delta = np.where(np.isnan(pts[:, 2]), synthesis.DEFAULT_DELTA, pts[:, 2])  # δ per point
        return [_solved(r) for r in synthesis.design_many(pts[:, 0], pts[:, 1], delta=delta, **options)]


synthesize = Synthesize()


def solve_task(synth, eps: float, rho: float, options: dict) -> dict:
    """Worker side: run ``synth`` and time it [s].  Exceptions propagate (the pool records them)."""
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # solver chatter; the result's reason says what matters
        warnings.simplefilter("ignore")
        out = dict(synth(eps, rho, **options))
    out.setdefault("solve_time", time.perf_counter() - t0)
    return out


def solve_chunk_task(synth, points: np.ndarray, options: dict) -> list[dict]:
    """Worker side: ``synth.many`` over a chunk of points ``(n, 3)``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [dict(o) for o in synth.many(points, **options)]


#: Where a worker's warm-up solves (ε, ρ_p): inside the search's and the paper's regions, so
#: that both stages run.
WARM_POINT = (0.5, 1e-4)
#: XLA host devices in each solve worker (the search's and the grid's pools).  XLA keys a
#: compiled CPU program by its device, so a worker with two compiled each LMI program twice
#: when the caches were empty, and both workers did so at once.  Measured, from empty caches:
#: the demo's search 74.8 and 91.2 s against 100.3 and 114.5 s with two (interleaved pairs),
#: ``jaxsusp grid --n-eps 40 --n-rho 40`` 114.9 s against 140.5 s; with the caches filled the
#: same within the noise (search 14.2–17.1 s against 14.1–16.7 s, four pairs; grid 41.4 and
#: 39.6 s against 38.3 and 40.6 s), and the same records but for ``solve_time``.
WORKER_DEVICES = 1


def warm_task(synth, options: dict) -> None:
    """Worker side, before its first task (:class:`SolvePool`'s ``warm_call``): one batch of
    ``synth.many`` at :data:`WARM_POINT`, so that the solve programs are loaded (measured, the
    demo's search: a new worker's first generation took 1.6 s of solving, a steady one 0.2 s).
    One batch, on the first device only: XLA compiles a program once per device, and with
    empty caches a batch on each device made both workers compile twice at once (the demo's
    search 86–89 s against 73–75 s).  The workers now have one device each
    (:data:`WORKER_DEVICES`)."""
    if not callable(getattr(synth, "many", None)):
        return
    granule = synth.granule(options) if callable(getattr(synth, "granule", None)) else 1
    opts = {k: v for k, v in options.items() if k != "delta"}
    point = [*WARM_POINT, float(options.get("delta", math.nan))]
    solve_chunk_task(synth, np.tile(point, (granule, 1)), opts)


def solve_points(points: np.ndarray, pool: SolvePool, synth, opts: dict, on_solved=None) -> list:
    """The synthesis-function dicts of design points ``(N, 3)`` = (ε, ρ_p, δ), solved on
    ``pool``: in chunks of whole batches when ``synth`` has ``many``, else point by point.
    ``on_solved(i)`` is called as point i is done."""
    if callable(getattr(synth, "many", None)):
        return _solve_in_chunks(points, pool, synth, opts, on_solved)
    return pool.map(solve_task, _point_tasks(synth, points, opts), on_done=on_solved)


def _point_tasks(synth, points: np.ndarray, opts: dict) -> list[tuple]:
    """One :func:`solve_task` per point (ε, ρ_p, δ); a NaN δ leaves the options' (or default)."""
    return [(synth, e, r, {**opts, **({} if math.isnan(d) else {"delta": d})}) for e, r, d in points]


def task_indices(n: int, workers: int, granule: int = 1) -> list[np.ndarray]:
    """The points of each worker's task: blocks of ``granule`` consecutive points dealt out in
    turn to at most ``workers`` tasks, so that a backend that solves ``granule`` points as one
    padded batch gets whole batches (at most one partial).  With fewer blocks than workers,
    an even split.  Why: 24 points on 2 workers as 12 + 12 made each worker solve a batch of 8
    and one of 4 padded to 8 (32 rows for 24 points); as 16 + 8 they are 24 rows.  Measured,
    the demo's search (seed 0, 15 generations, both ways four times, interleaved): solving took
    4.97–5.16 s against 5.24–5.63 s, the records the same but for solve_time."""
    granule = max(1, int(granule))
    blocks = [np.arange(k, min(k + granule, n)) for k in range(0, n, granule)]
    workers = max(1, min(int(workers), n))
    if len(blocks) < workers:
        return [c for c in np.array_split(np.arange(n), workers) if len(c)]
    return [np.concatenate(blocks[j::workers]) for j in range(workers)]


def _solve_in_chunks(points: np.ndarray, pool: SolvePool, synth, opts: dict, on_solved=None) -> list:
    """One task per worker, each a chunk of the points (δ per point: its column, else the
    options', else the synthesis default).  A chunk that fails (an exception, a timeout, a
    crash) is re-run point by point, so that a failure is charged to the point that causes it."""
    pts = points.copy()
    pts[np.isnan(pts[:, 2]), 2] = float(opts.get("delta", math.nan))
    opts = {k: v for k, v in opts.items() if k != "delta"}
    granule = synth.granule(opts) if callable(getattr(synth, "granule", None)) else 1
    chunks = task_indices(len(pts), int(getattr(pool, "capacity", 1) or 1), granule)

    solved: list = [None] * len(pts)
    results = pool.map(solve_chunk_task, [(synth, pts[c], opts) for c in chunks])
    retry = []
    for c, res in zip(chunks, results):
        if isinstance(res, TaskFailure) or len(res) != len(c):
            retry.extend(int(i) for i in c)
            continue
        for j, i in enumerate(c):
            solved[int(i)] = res[j]
            if on_solved:
                on_solved(int(i))
    if retry:
        tasks = _point_tasks(synth, pts[retry], opts)
        for i, res in zip(retry, pool.map(solve_task, tasks, on_done=lambda k: on_solved and on_solved(retry[k]))):
            solved[i] = res
    return solved
