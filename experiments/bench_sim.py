"""Benchmark: design-simulations per second, batched JAX vs scipy solve_ivp one at a time.

5 s of road (25), float64 unless ``--dtype float32``.  Gain sets: paper24 scaled by a factor
in [0.9, 1.1] with 0.2 % element-wise noise (seeded); paper24 sits close to its stability margin, and ±2 %
element-wise noise makes about 40 % of such sets unstable, which the simulator flags without
integrating, which would flatter the throughput.  Each size is timed ``--repeats`` times after a
compiling run (best kept: default 3).  Each row reports the batch's solver
histogram (members per RK4 substep count / stiff path).  A second table prices each path
per member against the ordinary (paper24-like) one: paper26-like sets (RK4 at 12
substeps), paper27-like ones (24 RK4 substeps: the ROS2 path) and stiff sets (spool gain
×2000, ROS2 too).  Prints the device and the tables, writes results/bench_sim.json;
``--json`` prints one JSON line; ``--quick``: a 0.5 s horizon and small sizes, under 30 s;
``--dtype float32`` times the single-precision RK4 path of ``simulate_batch`` instead;
``--road SPEC`` another road of the road grammar (e.g. ``iso-C:4@8``, 200 sinusoids: the
search's scenario sets are mostly such roads).

    python experiments/bench_sim.py [--quick] [--json] [--sizes 1 256 4096] [--road paper] [--dtype float32]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import jaxsusp as js

js.configure()  # float64 and one XLA host device per core, before any array
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxsusp.io import write_json  # noqa: E402
from jaxsusp.metrics import MetricsObserver  # noqa: E402
from jaxsusp.reference import reference_simulate  # noqa: E402
from jaxsusp.roads import parse_road_spec  # noqa: E402
from jaxsusp.rollout import rollout  # noqa: E402
from jaxsusp.simulate import solver_histogram  # noqa: E402
from jaxsusp.solvers import Adaptive  # noqa: E402


def gain_sets(n: int, seed: int = 0, base: str = "paper24") -> np.ndarray:
    K0 = js.load_gains(base)
    rng = np.random.default_rng(seed)
    scale = 1 + 0.1 * rng.uniform(-1, 1, (n, 1, 1))
    return K0[None] * scale * (1 + 0.002 * rng.standard_normal((n, 2, 6)))


def timed(fn, repeats: int = 1):
    fn()  # compile
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_diffrax(p, road, K, duration):
    """Tsit5 (adaptive, explicit), vmapped, same vector field: the diffrax alternative."""
    n = int(round(duration / 1e-3))
    solver = Adaptive("tsit5", 1e-8, 1e-10)
    fn = jax.jit(jax.vmap(lambda k: rollout(p, js.FuzzyPDC(k), road, solver, MetricsObserver(1e-3), n, 1e-3)[0].rms_accel))
    return timed(lambda: np.asarray(fn(jax.numpy.asarray(K))))


def path_costs(p, road, duration, n: int, dtype: str = "float64") -> dict:
    """Seconds per member of each solver path, batches of ``n`` alike members, and the ratio
    to the ordinary (paper24-like, RK4 at 3 substeps) member."""
    stiff = gain_sets(n)
    stiff[:, :, 5] *= 2000.0  # spool gain ~ -4.5e7: RK4 would need far more than 128 substeps
    sets = {"paper24-like": gain_sets(n), "paper26-like": gain_sets(n, base="paper26"),
            "paper27-like": gain_sets(n, base="paper27"), "stiff": stiff}
    out = {}
    for name, K in sets.items():
        secs, m = timed(lambda K=K: js.simulate_batch(p, K, road, duration, dtype=dtype))
        out[name] = {"paths": solver_histogram(p, K), "seconds_per_member": secs / n,
                     "valid": int(np.sum(m.valid))}
    base = out["paper24-like"]["seconds_per_member"]
    for row in out.values():
        row["cost_vs_ordinary"] = row["seconds_per_member"] / base
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.5 s horizon, small sizes: under 30 s")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--sizes", type=int, nargs="+")
    ap.add_argument("--duration", type=float, help="horizon [s] (default 5, quick 0.5)")
    ap.add_argument("--n-ref", type=int, help="designs integrated by scipy (default 4, quick 1)")
    ap.add_argument("--n-paths", type=int, help="members per batch in the path-cost table (default 256, quick 32)")
    ap.add_argument("--road", default="paper", help="road spec (default: paper, road (25))")
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                    help="precision of the batched RK4 members (default float64)")
    ap.add_argument("--repeats", type=int, help="timed runs per size after the compiling one, best "
                    "kept (default 3, quick 1): this machine is shared and noisy")
    ap.add_argument("--out", default="results/bench_sim.json")
    args = ap.parse_args(argv)
    sizes = args.sizes or ([1, 256] if args.quick else [1, 256, 4096])
    duration = args.duration or (0.5 if args.quick else 5.0)
    spec = parse_road_spec(args.road)
    p, road = js.plant_params(), spec.build()
    n_ref = args.n_ref or (1 if args.quick else 4)
    repeats = args.repeats or (1 if args.quick else 3)
    Kref = gain_sets(max(n_ref, 1))[:n_ref]

    t0 = time.perf_counter()
    refs = [reference_simulate(p, "fuzzy", K, road, duration)[0]["rms_accel"] for K in Kref]
    scipy_per_design = (time.perf_counter() - t0) / n_ref

    rows = []
    for n in sizes:
        K, k = gain_sets(n), min(n, n_ref)
        K[:k] = Kref[:k]  # the first members are the ones the reference integrated
        secs, m = timed(lambda: js.simulate_batch(p, K, road, duration, dtype=args.dtype), repeats)
        err = float(np.max(np.abs(m.rms_accel[:k] / np.asarray(refs[:k]) - 1)))
        rows.append({"n": n, "seconds": secs, "designs_per_second": n / secs,
                     "valid": int(np.sum(m.valid)), "max_rel_error_vs_scipy": err,
                     "paths": solver_histogram(p, K)})
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    costs = path_costs(p, road, duration, args.n_paths or (32 if args.quick else 256), args.dtype)

    n_dfx = 8 if args.quick else 64
    Kd, k = gain_sets(n_dfx), min(n_dfx, n_ref)
    Kd[:k] = Kref[:k]
    dsecs, drms = bench_diffrax(p, road, Kd, duration)
    derr = float(np.max(np.abs(drms[:k] / np.asarray(refs[:k]) - 1)))

    best = rows[-1]
    result = {
        "benchmark": "bench_sim",
        "device": str(jax.devices()[0].platform), "n_devices": jax.local_device_count(),
        "machine": platform.processor() or platform.machine(), "duration_s": duration,
        "road": spec.label,
        "dtype": args.dtype, "repeats": repeats, "rows": rows,
        "scipy_seconds_per_design": scipy_per_design,
        "diffrax_tsit5": {"n": n_dfx, "designs_per_second": n_dfx / dsecs, "max_rel_error_vs_scipy": derr},
        "designs_per_second": best["designs_per_second"],
        "speedup": best["designs_per_second"] * scipy_per_design,
        "peak_rss_mb": peak_rss_mb, "peak_rss_at_n": best["n"],
        # 1, 5, 15 min load averages at the end: on a shared machine a throughput is only
        # comparable with one measured under the same load.
        "load_average": list(os.getloadavg()),
        "path_costs": costs,
        "max_cost_vs_ordinary": max(r["cost_vs_ordinary"] for r in costs.values()),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, result)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"device: {result['device']} x{result['n_devices']} ({result['machine']}), "
              f"{duration:g} s of road {spec.label}, {args.dtype}")
        print(f"scipy solve_ivp DOP853 (rtol 1e-10): {scipy_per_design:.2f} s per design")
        print(f"{'N':>6} {'seconds':>9} {'designs/s':>10} {'speedup':>8} {'valid':>6} {'max rel err':>11}  paths")
        for r in rows:
            print(f"{r['n']:>6} {r['seconds']:>9.3f} {r['designs_per_second']:>10.1f} "
                  f"{r['designs_per_second'] * scipy_per_design:>8.0f} {r['valid']:>6} "
                  f"{r['max_rel_error_vs_scipy']:>11.2e}  {r['paths']}")
        print(f"{'members':>14} {'s/member':>10} {'x ordinary':>10} {'valid':>6}  paths")
        for name, c in costs.items():
            print(f"{name:>14} {c['seconds_per_member']:>10.2e} {c['cost_vs_ordinary']:>10.2f} "
                  f"{c['valid']:>6}  {c['paths']}")
        d = result["diffrax_tsit5"]
        print(f"diffrax Tsit5 vmapped, N={d['n']}: {d['designs_per_second']:.1f} designs/s, max rel err {d['max_rel_error_vs_scipy']:.2e}")
        print(f"peak RSS {peak_rss_mb:.0f} MB (process, after N={best['n']}); load average "
              f"{' '.join(f'{v:.2f}' for v in result['load_average'])}; written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
