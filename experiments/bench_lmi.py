"""Verified LMI designs per second: rebuild vs parametrised vs a process pool.

* rebuild: a new :class:`~jaxsusp.synthesis.DesignProblem` (cvxpy build + compile) per design;
* param: one problem, new (ε, ρ_p) values only (cvxpy DPP: no re-compilation);
* pool: the parametrised problem in each worker of a process pool over all cores;
* many: one :class:`~jaxsusp.lmi.LMIEngine` and :meth:`~jaxsusp.lmi.LMIEngine.solve_many`
  over all points per stage (the batched interface; with the cvxpy backend still one solve
  after the other, the baseline for a batched backend).

Each mode is timed for the default two-stage design (logdet, δ = 0.1) and for stage 1 alone
(min_gamma).  Only designs whose certificate verified count.  Prints a table, writes
``results/bench_lmi.json``; ``--json`` prints one JSON line; ``--quick`` is short.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

_P = None


def points(n: int, seed: int = 0) -> list[tuple[float, float]]:
    """n (ε, ρ_p) pairs, ε ∈ [0.1, 0.9], log10 ρ_p ∈ [-5, -3] (the paper's region)."""
    rng = np.random.default_rng(seed)
    return [(float(e), float(10 ** r)) for e, r in
            zip(rng.uniform(0.1, 0.9, n), rng.uniform(-5, -3, n))]


def _init():
    global _P
    from jaxsusp.synthesis import DesignProblem

    _P = DesignProblem()


def _one(args) -> bool:
    eps, rho, criterion = args
    return bool(_P.design(eps, rho, criterion).feasible)


def run_rebuild(pts, criterion):
    from jaxsusp.synthesis import DesignProblem

    t = time.perf_counter()
    ok = sum(DesignProblem().design(e, r, criterion).feasible for e, r in pts)
    return ok, time.perf_counter() - t


def run_param(pts, criterion):
    _init()
    _one((*pts[0], criterion))  # compile outside the clock
    t = time.perf_counter()
    ok = sum(_one((e, r, criterion)) for e, r in pts)
    return ok, time.perf_counter() - t


def run_many(pts, criterion):
    from jaxsusp.lmi import LMIEngine, LMIPoint
    from jaxsusp.synthesis import CRITERIA, DEFAULT_DELTA

    E = LMIEngine()
    f1 = E.problem()
    f2 = None if criterion == "min_gamma" else E.problem(criterion, CRITERIA[criterion],
                                                         gamma_cap=True)
    warm = E.solve(f1, LMIPoint(*pts[0]))  # compile outside the clock
    if f2 is not None:
        E.solve(f2, LMIPoint(*pts[0], gamma_cap=(1 + DEFAULT_DELTA) * warm.gamma_solver))
    t = time.perf_counter()
    s1 = E.solve_many(f1, [LMIPoint(e, r) for e, r in pts])
    if f2 is not None:  # stage 2 where stage 1 verified (a failed stage 2 keeps stage 1)
        E.solve_many(f2, [LMIPoint(s.eps, s.rho, gamma_cap=(1 + DEFAULT_DELTA) * s.gamma_solver)
                          for s in s1 if s.verified])
    return sum(s.verified for s in s1), time.perf_counter() - t


def run_pool(pts, criterion, workers):
    # spawn, not fork: the parent has imported JAX, whose threads do not survive a fork.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init) as ex:
        list(ex.map(_one, [(*pts[0], criterion)] * workers))  # warm every worker
        t = time.perf_counter()
        ok = sum(ex.map(_one, [(e, r, criterion) for e, r in pts], chunksize=4))
        return ok, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few designs (a smoke run)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--out", default="results/bench_lmi.json")
    args = ap.parse_args(argv)
    n_rebuild, n = (4, 16) if args.quick else (20, 120)
    workers = len(os.sched_getaffinity(0))
    rows = []
    for criterion in ("logdet", "min_gamma"):
        for mode, fn, m in (("rebuild", lambda p: run_rebuild(p, criterion), n_rebuild),
                            ("param", lambda p: run_param(p, criterion), n),
                            (f"pool{workers}", lambda p: run_pool(p, criterion, workers), n),
                            ("many", lambda p: run_many(p, criterion), n)):
            pts = points(m)
            ok, dt = fn(pts)
            rows.append({"criterion": criterion, "mode": mode, "designs": m, "verified": int(ok),
                         "seconds": round(dt, 3), "verified_per_s": round(ok / dt, 2)})
            if not args.json:
                r = rows[-1]
                print(f"{criterion:9s} {mode:8s} {r['verified']:4d}/{m:<4d} verified  "
                      f"{r['seconds']:7.2f} s  {r['verified_per_s']:7.2f} verified designs/s")
    out = {"workers": workers, "quick": args.quick, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
