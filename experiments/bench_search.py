"""Benchmark: end-to-end evaluations per second of the design search (real LMI synthesis).

Runs a seeded search (solves over the local process pool, one batched simulation per
generation) and reports evaluations per second end to end, with the time split into solves
and simulation, the first generation (JAX compilation, worker start) apart from the rest.
The simulation time is split into JAX compilation (tracing, lowering and XLA compilation,
from jax.monitoring's compile events) and the rest, per generation, and each generation's
solver histogram (members per RK4 substep count / stiff path, over the horizon's plants) is
recorded.  Prints the device and a summary, writes results/bench_search.json; ``--json``
prints one JSON line; ``--quick``: 8 designs × 2 generations.

    .venv/bin/python experiments/bench_search.py [--quick] [--json] [--population 16] [--generations 4] [--synth backend=cvxpy]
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
import jax  # noqa: E402
import numpy as np  # noqa: E402

import search.evaluate as ev  # noqa: E402
from jaxsusp.io import nan_to_none, write_json  # noqa: E402
from jaxsusp.scenarios import _stacked  # noqa: E402
from jaxsusp.simulate import solver_histogram  # noqa: E402
from search.ga import SearchConfig, run_search, search_pool  # noqa: E402


def _histogram(setup, K) -> dict:
    """Members per solver path on the set (its plants' stiffest step decides)."""
    if not K:
        return {}
    plants = _stacked(setup.scenario_set())[0]
    return solver_histogram(plants, np.stack(K), setup.dt, plant_batched=True, stiff=setup.stiff)


def _substep_ratio(sims) -> float | None:
    """Most RK4 substeps of a member over the median member's, over every generation: an
    upper bound on their cost ratio (each sample's observation costs the same for all)."""
    sub = [int(path[4:]) for g in sims for path, n in g["paths"].items() if path.startswith("rk4x") for _ in range(n)]
    return round(max(sub) / float(np.median(sub)), 2) if sub else None


def _path_costs(setup, K, eps, size: int = 8, repeats: int = 2) -> dict:
    """Seconds per member of each solver path among the last generation's designs, each
    path timed alone on the scenario set (``size`` copies of one of its designs, best of
    ``repeats`` after a compiling run), and the largest over the median member's, the median
    taken over the generation's members."""
    from jaxsusp.scenarios import simulate_scenarios

    plants = _stacked(setup.scenario_set())[0]
    paths = {}
    for k, e in zip(K, eps):
        name = next(iter(solver_histogram(plants, k[None], setup.dt, plant_batched=True, stiff=setup.stiff)))
        paths.setdefault(name, (k, e, []))[2].append(1)
    per = {}
    for name, (k, e, members) in paths.items():
        if not (name.startswith("rk4x") or name.startswith("ros2x")):
            continue
        best = float("inf")
        for i in range(repeats + 1):
            t = time.perf_counter()
            simulate_scenarios(setup.scenario_set(), np.repeat(k[None], size, 0), eps=np.full(size, e),
                               dt=setup.dt, stiff=setup.stiff)
            if i:
                best = min(best, time.perf_counter() - t)
        per[name] = {"members": len(members), "seconds_per_member": round(best / size, 5)}
    each = sorted(v["seconds_per_member"] for v in per.values() for _ in range(v["members"]))
    median = float(np.median(each)) if each else None
    return {"paths": per, "median_member_s": median,
            "max_vs_median": round(max(each) / median, 2) if each else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, help="designs per generation (default 16, quick 8)")
    ap.add_argument("--generations", type=int, help="generations (default 4, quick 2)")
    ap.add_argument("--quick", action="store_true", help="8 designs x 2 generations (a smoke run)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scenarios", default="train", help="scenario set (preset or file)")
    ap.add_argument("--synth", action="append", default=[], metavar="NAME=VALUE",
                    help="synthesis option, e.g. backend=cvxpy (repeatable; default: a new search's)")
    ap.add_argument("--out", default="results/bench_search.json")
    args = ap.parse_args()
    args.population = args.population or (8 if args.quick else 16)
    args.generations = args.generations or (2 if args.quick else 4)
    # a new search's options (its default LMI backend included), as `jaxsusp search` has them
    synth = ev.new_run_options(ev.check_synth_options(dict(o.split("=", 1) for o in args.synth)))
    cfg = SearchConfig(generations=args.generations, population=args.population, seed=0,
                       scenarios=args.scenarios, synth_options=synth)
    sim_time, gen_times, sims, final = [0.0], [], [], []  # final: the last generation's designs
    compiling, compile_s = [False], [0.0]

    def on_event(event, duration, **_):  # JAX's compile events, counted during simulations
        if compiling[0] and event.startswith("/jax/core/compile/"):
            compile_s[0] += duration

    jax.monitoring.register_event_duration_secs_listener(on_event)
    real_sim = ev.simulate_records

    def timed_sim(records, setup):  # wraps the batched simulation to split the time
        ok = [r["K"] for r in records if r["status"] == ev.OK]
        final[:] = [setup, ok, [r["eps"] for r in records if r["status"] == ev.OK]]
        compile_s[0], compiling[0] = 0.0, True
        t = time.perf_counter()
        real_sim(records, setup)
        dt = time.perf_counter() - t
        compiling[0] = False
        sim_time[0] += dt
        sims.append({"designs": len(ok), "seconds": round(dt, 3), "compile_s": round(compile_s[0], 3),
                     "paths": _histogram(setup, ok)})

    ev.simulate_records = timed_sim
    # The pool of `jaxsusp search`: it starts in the background (each worker loading its LMI
    # programs), so the run's time counts from its creation, as the search's own does.
    t0 = time.perf_counter()
    with search_pool(cfg, workers=args.workers) as pool:
        last = [time.perf_counter()]

        def progress(gen, records):
            now = time.perf_counter()
            gen_times.append(now - last[0])
            last[0] = now

        res = run_search(cfg, None, pool=pool, progress=progress)
        total = time.perf_counter() - t0
    ev.simulate_records = real_sim
    costs = _path_costs(*final) if final and final[1] else {}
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
        "simulation_compile_s": round(sum(g["compile_s"] for g in sims), 2),
        "simulation_after_first_generation_s": round(sum(g["seconds"] for g in sims[1:]), 2),
        "simulations_per_generation": sims,
        "max_rk4_substeps_vs_median": _substep_ratio(sims),
        "last_generation_member_costs": costs,
        "mean_solve_s": round(sum(solve) / len(solve), 3) if solve else None,
        "workers": pool.workers,
        "ok": sum(r["status"] == "ok" for r in res.records),
        "config": {"population": args.population, "generations": args.generations,
                   "scenarios": args.scenarios, "synth": synth},
        "device": str(jax.devices()[0].platform), "n_devices": jax.local_device_count(),
        "machine": {"cpus": len(os.sched_getaffinity(0)), "python": platform.python_version()},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, out)
    if args.json:
        print(json.dumps(nan_to_none(out)))
        return
    c = out["last_generation_member_costs"]
    print(f"device: {out['device']} x{out['n_devices']} ({out['machine']}), {out['workers']} solve workers, "
          f"scenarios {args.scenarios}, synthesis {synth}")
    print(f"{n} evaluations in {out['seconds']} s: {out['evaluations_per_second']} evaluations/s, "
          f"{out['evaluations_per_second_after_first_generation']}/s after the first generation "
          f"(the first {out['first_generation_s']} s, with the pool's start)")
    print(f"simulation {out['simulation_s']} s (compilation {out['simulation_compile_s']} s), "
          f"mean solve {out['mean_solve_s']} s a design; costliest member of the last generation "
          f"{c.get('max_vs_median')}x the median; {out['ok']} ok; written {args.out}")


if __name__ == "__main__":
    main()
