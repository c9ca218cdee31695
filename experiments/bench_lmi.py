"""Verified LMI designs per second: rebuild vs parametrised vs a process pool.

* rebuild: a new :class:`~jaxsusp.synthesis.DesignProblem` (cvxpy build + compile) per design;
* param: one problem, new (ε, ρ_p) values only (cvxpy DPP: no re-compilation);
* pool: the parametrised problem in each worker of a process pool over all cores;
* many: one :class:`~jaxsusp.lmi.LMIEngine` and :meth:`~jaxsusp.lmi.LMIEngine.solve_many`
  over all points per stage (the batched interface; with the cvxpy backend still one solve
  after the other, the baseline for a batched backend).

Each mode is timed for the default two-stage design (logdet, δ = 0.1) and for stage 1 alone
(min_gamma).  Only designs whose certificate verified count.

Then the batched JAX backend (:mod:`jaxsusp.lmi_ipm`) against Clarabel, side by side in one
run on the same points (the search's range ε ∈ [0.05, 0.95], log10 ρ_p ∈ [−7, −3], and the
paper's region): ``design_many`` with ``backend="jax"`` (the barrier method, Clarabel for
what it does not verify) and with ``backend="cvxpy"``, both in this one process; per point
the relative difference of γ* and of the stage-2 optimum (log det Q̃, scaled coordinates) and
whether the verdicts agree; the JAX time with and without its compilation (``--repeats``
timed runs after the compiling one: the best, and the median beside it).

Prints a table and the device, writes ``results/bench_lmi.json``; ``--json`` prints one JSON
line; ``--quick`` is short.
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

import jaxsusp

jaxsusp.configure()  # float64, one XLA host device per core, the compilation cache

_P = None


def points(n: int, seed: int = 0, eps=(0.1, 0.9), log_rho=(-5, -3)) -> list[tuple[float, float]]:
    """n (ε, ρ_p) pairs, ε ∈ eps, log10 ρ_p ∈ log_rho (default: the paper's region)."""
    rng = np.random.default_rng(seed)
    return [(float(e), float(10 ** r)) for e, r in
            zip(rng.uniform(*eps, n), rng.uniform(*log_rho, n))]


#: The search's range of (ε, log10 ρ_p), and the paper's region.
REGIONS = {"search": ((0.05, 0.95), (-7, -3)), "paper": ((0.1, 0.9), (-5, -3))}


def _logdet_scaled(r, T) -> float:
    """log det Q̃ (the stage-2 objective, scaled coordinates) of a verified design."""
    return float(np.linalg.slogdet(r.Q)[1] - 2.0 * np.sum(np.log(T)))


def _rel(a, b) -> float:
    return float(abs(a - b) / max(abs(b), 1e-300))


def compare_jax(pts, criterion: str = "logdet", box_logdet: float | None = None,
                repeats: int = 1) -> dict:
    """design_many with backend jax vs cvxpy on the same points, side by side; the JAX call
    timed ``repeats`` times after its compiling call (the best kept, as in bench_sim, and
    the median reported beside it), cvxpy's once.

    ``box_logdet``: the JAX rung's box for a log-det objective (None: its default, the box of
    stage 1).  logdet_travel's bound Q̃₀₀ ≤ 64/ρ_p exceeds the default box 1e7 below
    ρ_p = 6.4e-6, where the box, not the bound, then decides the JAX answer."""
    from jaxsusp.lmi_ipm import IPMOptions
    from jaxsusp.lmi_jax import JaxBackend
    from jaxsusp.synthesis import DesignProblem

    J = DesignProblem(backend=JaxBackend(IPMOptions(box_logdet=box_logdet)))
    C = DesignProblem(backend="cvxpy")
    eps, rho = np.array(pts).T
    t = time.perf_counter()
    J.design_many(eps, rho, criterion)  # compiles (one shape per stage and batch bucket)
    t_first = time.perf_counter() - t
    times = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        rj = J.design_many(eps, rho, criterion)
        times.append(time.perf_counter() - t)
    t_jax, t_med = min(times), float(np.median(times))
    C.design_many(eps[:1], rho[:1], criterion)  # cvxpy's compile outside the clock
    t = time.perf_counter()
    rc = C.design_many(eps, rho, criterion)
    t_cvx = time.perf_counter() - t
    T = J.engine.T
    both = [(a, b) for a, b in zip(rj, rc) if a.verified and b.verified]
    d_gamma = [_rel(a.gamma_star, b.gamma_star) for a, b in both]
    two = [(a, b) for a, b in both if a.criterion == b.criterion == criterion != "min_gamma"]
    # the stage-2 optimum: only logdet_travel has one (plain log det grows with the box)
    d_obj = [_rel(_logdet_scaled(a, T), _logdet_scaled(b, T)) for a, b in two] \
        if criterion in ("logdet", "logdet_travel") else []
    # log det Q̃ is not bounded above on the stage-2 set (it grows by ln 10 per decade of the
    # JAX box, along Q̃₀₀): which backend went further, not only how far apart they are
    excess = [_logdet_scaled(a, T) - _logdet_scaled(b, T) for a, b in two] \
        if criterion in ("logdet", "logdet_travel") else []
    by = {}
    for a in rj:  # which rung delivered each JAX-backend design (its last stage)
        by[a.solver or a.status] = by.get(a.solver or a.status, 0) + 1
    n_ok_j, n_ok_c = sum(a.verified for a in rj), sum(b.verified for b in rc)
    t_verify = _verify_cost(J.engine, [a for a in rj if a.verified])
    return {
        "criterion": criterion, "designs": len(pts), "box_logdet": box_logdet,
        "jax_verified": n_ok_j, "cvxpy_verified": n_ok_c,
        "jax_seconds": round(t_jax, 3), "jax_seconds_with_compile": round(t_first, 3),
        "cvxpy_seconds": round(t_cvx, 3),
        "jax_verified_per_s": round(n_ok_j / t_jax, 2),
        "jax_verified_per_s_median": round(n_ok_j / t_med, 2),
        "jax_timed_runs": len(times),
        "cvxpy_verified_per_s": round(n_ok_c / t_cvx, 2),
        "verdict_agreement": float(np.mean([a.verified == b.verified for a, b in zip(rj, rc)])),
        "gamma_star_rel_diff_max": max(d_gamma, default=None),
        "gamma_star_rel_diff_median": float(np.median(d_gamma)) if d_gamma else None,
        "stage2_rel_diff_max": max(d_obj, default=None),
        "stage2_rel_diff_median": float(np.median(d_obj)) if d_obj else None,
        "stage2_compared": len(d_obj),
        "stage2_jax_minus_cvxpy_logdet_min": min(excess, default=None),
        "stage2_jax_minus_cvxpy_logdet_median": float(np.median(excess)) if excess else None,
        "jax_rungs": by,
        "verify_ms_per_certificate": t_verify,
    }


def _verify_cost(E, results) -> dict:
    """ms per certificate of the engine's stacked check of these designs, with and without
    the H∞ sweep (a two-stage design is checked twice)."""
    from jaxsusp.lmi import LMIPoint

    if not results:
        return {}
    cands = [dict(Q=r.Q, K=r.K, mu=r.mu, gamma=r.gamma) for r in results]
    pts = [LMIPoint(r.eps, r.rho) for r in results]
    out = {}
    for hinf in (True, False):
        t = time.perf_counter()
        E.verify_many(cands, pts, check_hinf=hinf)
        out["with_hinf" if hinf else "without_hinf"] = round(
            (time.perf_counter() - t) / len(cands) * 1e3, 3)
    return out


def box_sweep(pt=(0.3, 1e-4), boxes=(1e6, 1e7, 1e8), delta: float = 0.1) -> list[dict]:
    """Stage 2 (log det) at one point by the JAX rung alone for several boxes |x_i| < box.

    Shows whether the box binds: if log det Q̃ grows by ln 10 per decade of the box, the
    stage-2 problem has no maximum and the box decides the answer.  Each box compiles anew.
    """
    from jaxsusp.lmi import LMIEngine, LMIPoint
    from jaxsusp.lmi_ipm import IPMOptions
    from jaxsusp.lmi_jax import JaxBackend
    from jaxsusp.synthesis import CRITERIA

    out = []
    for box in boxes:
        E = LMIEngine(backend=JaxBackend(IPMOptions(box=box)))
        s1 = E.solve_many(E.problem(), [LMIPoint(*pt)], solver="jax")[0]
        s2 = E.solve_many(E.problem("logdet", CRITERIA["logdet"], gamma_cap=True),
                          [LMIPoint(*pt, gamma_cap=(1 + delta) * s1.gamma_solver)],
                          solver="jax", start=[s1])[0]
        Qt = None if s2.Q is None else s2.Q / np.outer(E.T, E.T)
        out.append({"box": box, "verified": s2.verified,
                    "logdet_Qt": None if Qt is None else float(np.linalg.slogdet(Qt)[1]),
                    "max_eig_Qt": None if Qt is None else float(np.linalg.eigvalsh(Qt)[-1])})
    return out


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
    ap.add_argument("--only-jax", action="store_true",
                    help="skip the rebuild/param/pool/many rows (the JAX comparison only)")
    ap.add_argument("--criteria", default=None,
                    help="comma-separated stage-2 criteria of the JAX comparison on the search's "
                         "range (default logdet,min_gamma; --quick min_gamma); logdet_travel has "
                         "a maximum, so its stage-2 difference to Clarabel means something")
    ap.add_argument("--box-logdet", type=float, default=None,
                    help="the JAX rung's box for a log-det objective (default: stage 1's 1e7)")
    ap.add_argument("--repeats", type=int, help="timed JAX runs per comparison after the "
                    "compiling one, best kept and median reported (default 3; --quick 1)")
    ap.add_argument("--box-sweep", action="store_true",
                    help="only: stage 2 at (0.3, 1e-4) by the JAX rung for boxes 1e6, 1e7, 1e8")
    args = ap.parse_args(argv)
    repeats = (1 if args.quick else 3) if args.repeats is None else args.repeats
    if repeats < 1:
        ap.error("--repeats must be at least 1")
    if args.box_sweep:
        rows = box_sweep()
        for r in rows:
            print(json.dumps(r) if args.json else
                  f"box {r['box']:.0e}: verified {r['verified']}, log det Q~ {r['logdet_Qt']}, "
                  f"largest eigenvalue of Q~ {r['max_eig_Qt']}")
        return 0
    n_rebuild, n = (2, 8) if args.quick else (20, 120)
    workers = len(os.sched_getaffinity(0))
    rows = []
    for criterion in () if args.only_jax else ("logdet", "min_gamma"):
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
    import jax

    device = str(jax.devices()[0])
    n_cmp = 4 if args.quick else 100
    jax_rows = []
    for region, (er, lr) in REGIONS.items():
        if args.quick and region != "search":
            continue
        # stage 1 alone (min_gamma) too on the search's range: the JAX rung's own share
        # --quick: stage 1 only (each formulation costs 10-20 s of compilation)
        crits = (("min_gamma",) if args.quick else ("logdet", "min_gamma")) \
            if args.criteria is None else tuple(args.criteria.split(","))
        for criterion in crits if region == "search" else ("logdet",):
            r = {"region": region, **compare_jax(points(n_cmp, 1, er, lr), criterion,
                                                 args.box_logdet, repeats)}
            jax_rows.append(r)
            if not args.json:
                print(f"jax vs cvxpy, {region}, {criterion} ({r['designs']} points): "
                      f"{r['jax_verified_per_s']} (median {r['jax_verified_per_s_median']}) vs "
                      f"{r['cvxpy_verified_per_s']} verified designs/s; verdicts agree {r['verdict_agreement']:.0%}; gamma* rel diff "
                      f"max {r['gamma_star_rel_diff_max']}, stage 2 max "
                      f"{r['stage2_rel_diff_max']}; rungs {r['jax_rungs']}")
    out = {"workers": workers, "quick": args.quick, "device": device, "rows": rows,
           "jax": jax_rows}
    from jaxsusp.io import nan_to_none, write_json

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, out)
    if args.json:
        print(json.dumps(nan_to_none(out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
