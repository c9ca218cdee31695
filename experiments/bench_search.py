"""Benchmark: end-to-end evaluations per second of the design search (real LMI synthesis).

Runs a seeded search (solves over the local process pool, one batched simulation per
generation) and reports evaluations per second end to end, with the time split into solves
and simulation, the first generation (JAX compilation, worker start) apart from the rest.
Prints one JSON object and writes it to results/bench_search.json.

    .venv/bin/python experiments/bench_search.py [--population 16] [--generations 4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jaxsusp

jaxsusp.configure()  # float64 and one XLA host device per core, before any array
import search.evaluate as ev  # noqa: E402
from search.executors import SolvePool  # noqa: E402
from search.ga import SearchConfig, run_search  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=16)
    ap.add_argument("--generations", type=int, default=4)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scenarios", default="train", help="scenario set (preset or file)")
    ap.add_argument("--out", default="results/bench_search.json")
    args = ap.parse_args()
    cfg = SearchConfig(generations=args.generations, population=args.population, seed=0,
                       scenarios=args.scenarios)
    sim_time, gen_times = [0.0], []
    real_sim = ev.simulate_records

    def timed_sim(records, setup):  # wraps the batched simulation to split the time
        t = time.perf_counter()
        real_sim(records, setup)
        sim_time[0] += time.perf_counter() - t

    ev.simulate_records = timed_sim
    t_pool = time.perf_counter()
    with SolvePool("local", args.workers, time_limit=cfg.time_limit, warm_module="jaxsusp.synthesis") as pool:
        pool_start = time.perf_counter() - t_pool
        last = [time.perf_counter()]

        def progress(gen, records):
            now = time.perf_counter()
            gen_times.append(now - last[0])
            last[0] = now

        t0 = time.perf_counter()
        res = run_search(cfg, None, pool=pool, progress=progress)
        total = time.perf_counter() - t0
    ev.simulate_records = real_sim
    n = len(res.records)
    per_gen = args.population
    later = sum(gen_times[1:])
    solve = [r["solve_time"] for r in res.records if r["solve_time"] == r["solve_time"]]
    out = {
        "evaluations": n,
        "seconds": round(total, 2),
        "evaluations_per_second": round(n / total, 3),
        "evaluations_per_second_after_first_generation":
            round((n - per_gen) / later, 3) if later > 0 else None,
        "first_generation_s": round(gen_times[0], 2),
        "simulation_s": round(sim_time[0], 2),
        "pool_start_s": round(pool_start, 2),
        "mean_solve_s": round(sum(solve) / len(solve), 3) if solve else None,
        "workers": pool.workers,
        "ok": sum(r["status"] == "ok" for r in res.records),
        "config": {"population": args.population, "generations": args.generations,
                   "scenarios": args.scenarios},
        "machine": {"cpus": len(os.sched_getaffinity(0)), "python": platform.python_version()},
    }
    print(json.dumps(out))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
