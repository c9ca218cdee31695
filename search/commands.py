"""``jaxsusp search`` and ``jaxsusp grid``: plugin sub-commands of the jaxsusp console script.

Registered in pyproject.toml under ``[project.entry-points."jaxsusp.commands"]``; the core
package never imports this one.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from jaxsusp.cli import emit
from jaxsusp.controllers import gains_json
from jaxsusp.errors import InputError

from .checkpoint import nan_to_none, write_json
from .executors import DEFAULT_TIME_LIMIT
from .ga import DEFAULT_GENERATIONS, DEFAULT_POPULATION, EPS_BOUNDS, LOG_RHO_BOUNDS, SearchConfig

DEFAULT_OUT = "results/search"
PACKAGES = ("jaxsusp", "jax", "jaxlib", "numpy", "scipy", "pymoo", "cvxpy", "clarabel", "scs",
            "dask", "distributed")


def _common(p) -> None:
    p.add_argument("--road", action="append", metavar="NAME",
                   help="road of the set (repeatable): paper | iso-A..iso-H | bump (default paper)")
    p.add_argument("--road-seed", type=int, default=0, help="seed of ISO roads (default 0)")
    p.add_argument("--speed", type=float, default=20.0, help="vehicle speed of ISO roads [m/s]")
    p.add_argument("--duration", type=float, default=5.0, help="simulated horizon [s] (default 5)")
    p.add_argument("--stiff", default="flag", help="designs too stiff for the fixed-step path: "
                   "flag (ranked last, default) | implicit (simulated, minutes each)")
    p.add_argument("--executor", default="local", help="local (process pool, default) | dask")
    p.add_argument("--scheduler", metavar="ADDR", help="dask scheduler address (with --executor dask)")
    p.add_argument("--workers", type=int, help="local worker processes (default: CPU count)")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT, help="per solve [s]")
    p.add_argument("--synth", action="append", metavar="NAME=VALUE",
                   help="keyword option of the synthesis (repeatable), e.g. criterion=h2")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def register_search(sub) -> None:
    p = sub.add_parser("search", help="genetic search over (eps, rho_p): certified designs ranked")
    p.add_argument("--generations", type=int, default=DEFAULT_GENERATIONS)
    p.add_argument("--population", type=int, default=DEFAULT_POPULATION)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eps-range", type=float, nargs=2, default=EPS_BOUNDS, metavar=("LO", "HI"))
    p.add_argument("--log-rho-range", type=float, nargs=2, default=LOG_RHO_BOUNDS, metavar=("LO", "HI"))
    p.add_argument("--max-force", type=_limit, default=800.0, metavar="N",
                   help="rank only designs with max |F_a| <= N [N] (default 800: the T-S region, "
                        "where the certificate holds; 'none' to disable)")
    p.add_argument("--max-saturation", type=_limit, metavar="S", help="rank only designs saturating <= this share")
    p.add_argument("--out", metavar="DIR", help=f"run directory (default {DEFAULT_OUT})")
    p.add_argument("--resume", metavar="DIR", help="continue the run checkpointed in DIR")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a DIR that holds a run")
    _common(p)
    p.set_defaults(func=run_search_cmd)


def register_grid(sub) -> None:
    p = sub.add_parser("grid", help="design-space heat map over eps x log10 rho_p")
    p.add_argument("--n-eps", type=int, default=40)
    p.add_argument("--n-rho", type=int, default=40)
    p.add_argument("--eps-range", type=float, nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--log-rho-range", type=float, nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--search", metavar="DIR", help="overlay the Pareto set of this search run")
    p.add_argument("--max-force", type=_limit, default=800.0, metavar="N",
                   help="'best' only among cells with max |F_a| <= N [N] (default 800; 'none')")
    p.add_argument("--out", metavar="DIR", default="results/grid", help="output directory")
    _common(p)
    p.set_defaults(func=run_grid_cmd)


def _limit(text: str) -> float | None:
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None


def _synth_options(items) -> dict:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise InputError(f"--synth expects NAME=VALUE, got {item!r}")
        try:
            out[name] = float(value)
        except ValueError:
            out[name] = value
    return out


def _config(args) -> SearchConfig:
    return SearchConfig(
        generations=args.generations, population=args.population, seed=args.seed,
        eps_bounds=tuple(args.eps_range), log_rho_bounds=tuple(args.log_rho_range),
        roads=tuple(args.road or ("paper",)), road_seed=args.road_seed, speed=args.speed,
        duration=args.duration, stiff=args.stiff, synth_options=_synth_options(args.synth),
        time_limit=args.time_limit, limits={k: v for k, v in (("max_force", args.max_force),
                                                               ("max_saturation", args.max_saturation)) if v is not None},
    ).validate()


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def design_summary(r: dict) -> dict:
    """The JSON view of one ranked record: eps, rho, gamma, K1, K2, metrics, certified."""
    return {"eps": r["eps"], "rho": r["rho"], "gamma": r["gamma"], "K1": r["K"][0].tolist(),
            "K2": r["K"][1].tolist(), "rms_accel": r["rms_accel"],
            "saturation_fraction": r["saturation_fraction"], "max_force": r["max_force"],
            "ts_violation": r["ts_violation"], "certified": True}


def _progress_bar(total: int, start: int):
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc="search", unit="gen", file=sys.stderr, dynamic_ncols=True)

    def update(gen: int, records: list[dict]) -> None:
        ok = [r for r in records if r["status"] == "ok"]
        best = min((r["rms_accel"] for r in ok), default=math.nan)
        bar.set_postfix(evals=len(records), feasible=f"{len(ok) / max(len(records), 1):.0%}",
                        best_rms=f"{best:.4f}", refresh=False)
        bar.update(1)

    return bar, update


def run_search_cmd(args: argparse.Namespace) -> int:
    from .evaluate import baseline_metrics
    from .ga import run_search

    if args.resume and args.out and Path(args.out) != Path(args.resume):
        raise InputError("--out and --resume name different directories: give one")
    out = Path(args.resume or args.out or DEFAULT_OUT)
    cfg = _config(args)
    start = 0
    if args.resume:
        from .checkpoint import load_checkpoint

        state = load_checkpoint(out)
        start = int(state["generation"])
        total = max(int(state["config"]["generations"]), cfg.generations)
    else:
        total = cfg.generations
    if not args.resume and not args.overwrite and (out / "checkpoint.pkl").exists():
        raise InputError(f"{out} already holds a run: use --resume {out}, --overwrite or another --out")
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    bar, update = _progress_bar(total, start)
    try:
        res = run_search(cfg, out, resume=bool(args.resume), progress=update, executor=args.executor,
                         scheduler=args.scheduler, workers=args.workers)
    finally:
        bar.close()
    base = baseline_metrics(res.config.sim_setup())
    pareto = [design_summary(r) for r in res.pareto]
    best = pareto[0] if pareto else None
    result = {"best": best, "pareto": pareto, "evaluations": len(res.records),
              "generations": res.generations_done, "seconds": round(res.seconds, 1),
              "baselines": base, "out": str(out)}
    if best is not None:
        write_json(out / "best.json", gains_json(res.best["K"], **{k: v for k, v in best.items()
                                                                    if k not in ("K1", "K2")}))
    from dataclasses import asdict

    from .grid import plot_pareto

    write_json(out / "metadata.json", {
        "versions": versions(), "seed": res.config.seed, "config": asdict(res.config),
        "argv": sys.argv[1:], "executor": args.executor, "scheduler": args.scheduler,
        "started": started, "seconds_this_call": res.seconds, "evaluations": len(res.records),
        "generations_done": res.generations_done})
    plot_pareto(res.records, res.pareto, base, out / "pareto.png")
    emit(nan_to_none(result), args.json, _table(res, base))
    return 0


def _table(res, base) -> str:
    lines = [f"{'design':<28} {'rms_accel':>10} {'saturation':>10} {'max_force':>10} {'gamma':>8}"]
    for name, m in base.items():
        sat = m["saturation_fraction"]
        lines.append(f"{name:<28} {m['rms_accel']:10.4f} {'-' if math.isnan(sat) else f'{sat:.4f}':>10} "
                     f"{m['max_force']:10.1f} {'':>8}")
    for k, r in enumerate(res.pareto):
        label = f"#{k + 1} eps={r['eps']:.3f} rho={r['rho']:.2e}"
        lines.append(f"{label:<28} {r['rms_accel']:10.4f} {r['saturation_fraction']:10.4f} "
                     f"{r['max_force']:10.1f} {r['gamma']:8.3f}")
    counts: dict[str, int] = {}
    for r in res.records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines.append(f"{len(res.records)} evaluations in {res.generations_done} generations: "
                 + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return "\n".join(lines)


def run_grid_cmd(args: argparse.Namespace) -> int:
    from .evaluate import SimSetup
    from .executors import SolvePool
    from .grid import GRID_EPS, GRID_LOG_RHO, grid_axes, plot_grid, read_pareto_csv, run_grid

    eps, log_rho = grid_axes(args.n_eps, args.n_rho, tuple(args.eps_range or GRID_EPS),
                             tuple(args.log_rho_range or GRID_LOG_RHO))
    cfg = SearchConfig(roads=tuple(args.road or ("paper",)), road_seed=args.road_seed, speed=args.speed,
                       duration=args.duration, stiff=args.stiff, time_limit=args.time_limit).validate()
    pareto = read_pareto_csv(args.search) if args.search else None
    out = Path(args.out)
    from tqdm import tqdm

    bar = tqdm(total=len(eps) * len(log_rho), desc="grid", unit="pt", file=sys.stderr, dynamic_ncols=True)
    with SolvePool(args.executor, args.workers, args.scheduler, cfg.time_limit,
                   warm_module="jaxsusp.synthesis") as pool:
        records = run_grid(eps, log_rho, pool, cfg.sim_setup(), out / "grid.csv",
                           options=_synth_options(args.synth),
                           on_chunk=lambda n, total: bar.update(n - bar.n))
    bar.close()
    png = plot_grid(records, eps, log_rho, out / "grid.png", pareto,
                    title=f"design space on road(s) {', '.join(cfg.roads)}, {cfg.duration:g} s")
    counts: dict[str, int] = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    # The map shows every cell; "best" respects the force limit, as the search's ranking does.
    ok = [r for r in records if r["status"] == "ok"
          and (args.max_force is None or r["max_force"] <= args.max_force)]
    best = min(ok, key=lambda r: r["rms_accel"], default=None)
    result = {"cells": len(records), "counts": counts, "csv": str(out / "grid.csv"), "png": str(png),
              "best": design_summary(best) if best else None, "best_max_force_limit": args.max_force}
    emit(nan_to_none(result), args.json)
    return 0
