"""``jaxsusp search`` and ``jaxsusp grid``: plugin sub-commands of the jaxsusp console script.

Registered in pyproject.toml under ``[project.entry-points."jaxsusp.commands"]``; the core
package never imports this one.  Heavy libraries (pymoo, dask, the LMI stack) are imported
when a command runs, not when its parser is built.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import platform
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from jaxsusp.errors import InputError
from jaxsusp.io import prepare_out_dir, refuse_on_resume, run_lock, track_given
from jaxsusp.parsing import number_type, optional_number_type, parse_assignments

DEFAULT_OUT = "results/search"
PACKAGES = ("jaxsusp", "jax", "jaxlib", "numpy", "scipy", "pymoo", "cvxpy", "clarabel", "scs",
            "dask", "distributed")


def _common(p) -> None:
    p.add_argument("--scenarios", default="train", metavar="NAME|FILE",
                   help="scenario set designs are ranked on: train | validation | a JSON/TOML file (default train)")
    p.add_argument("--objectives", default="comfort", choices=("comfort", "mission"),
                   help="comfort: W_k RMS against RMS tyre-load ratio (default); mission: RMS accel. and saturation")
    p.add_argument("--max-saturation", type=optional_number_type("--max-saturation", lo=0, hi=1), default=0.01,
                   metavar="S", help="constraint on every scenario: share of time |u| > u_lim (default 0.01; 'none')")
    p.add_argument("--min-cert-validity", type=optional_number_type("--min-cert-validity", lo=0, hi=1),
                   default=0.99, metavar="V", help="constraint on every scenario: share of time with |F_a| <= 800 N "
                   "and |u| <= u_lim/eps (default 0.99; 'none')")
    p.add_argument("--max-force", type=optional_number_type("--max-force", positive=True), default=None, metavar="N",
                   help="constraint on every scenario: max |F_a| [N] (default none)")
    p.add_argument("--no-tyre-contact", action="store_true", help="drop the tyre-contact constraint")
    p.add_argument("--no-travel", action="store_true", help="drop the travel (rattle space) constraint")
    p.add_argument("--stiff", default="flag", choices=("flag", "implicit"),
                   help="designs beyond 128 RK4 substeps per ms: flag (ranked last, default) | implicit "
                   "(simulated on the ROS2 path, about 4x an ordinary design's cost)")
    p.add_argument("--executor", default="local", choices=("local", "dask"), help="local process pool | dask")
    p.add_argument("--scheduler", metavar="ADDR", help="dask scheduler address (with --executor dask)")
    p.add_argument("--workers", type=number_type("--workers", lo=1, integer=True), help="local worker processes")
    p.add_argument("--time-limit", type=number_type("--time-limit", positive=True, hi=86400), default=120.0,
                   help="per task [s]: one chunk of points (a failed chunk is re-solved point by point)")
    p.add_argument("--synth", action="append", metavar="NAME=VALUE",
                   help="option of the synthesis (repeatable): criterion, delta, solver, ellipsoid_in_region, "
                   "backend (jax, the default for a new run, or cvxpy)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def register_search(sub) -> None:
    p = sub.add_parser("search", help="genetic search over (eps, rho_p, delta): certified designs ranked")
    p.add_argument("--generations", type=number_type("--generations", lo=1, hi=10000, integer=True), default=None,
                   help="generations (default 15; with --resume: the run's own count unless given, to extend it)")
    p.add_argument("--population", type=number_type("--population", lo=2, hi=4096, integer=True), default=24)
    p.add_argument("--seed", type=number_type("--seed", lo=0, integer=True), default=0)
    p.add_argument("--eps-range", type=number_type("--eps-range"), nargs=2, default=(0.01, 0.99), metavar=("LO", "HI"))
    p.add_argument("--log-rho-range", type=number_type("--log-rho-range"), nargs=2, default=(-8.0, 2.0),
                   metavar=("LO", "HI"))
    p.add_argument("--delta-range", type=number_type("--delta-range", lo=0), nargs=2, default=(0.02, 1.0),
                   metavar=("LO", "HI"), help="stage-2 gamma budget: gamma <= (1 + delta) gamma*")
    p.add_argument("--validation", default="validation", metavar="NAME|FILE|none",
                   help="held-out scenario set the non-dominated designs are re-run on (default validation)")
    p.add_argument("--out", metavar="DIR", help=f"run directory (default {DEFAULT_OUT})")
    p.add_argument("--resume", metavar="DIR", help="continue the run checkpointed in DIR")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a DIR that holds a run")
    _common(p)
    track_given(p)  # --resume refuses the options that would change the run
    p.set_defaults(func=run_search_cmd)


#: Cells per grid chunk (solved, simulated, checkpointed together).  Measured, 40 × 40 with the
#: JAX backend, warm cache: 97.6 s wall with chunks of 200, 70.4 s with 800 (each chunk's
#: groups of alike designs are batches of their own: fewer, larger calls).
GRID_CHUNK = 800


def register_grid(sub) -> None:
    p = sub.add_parser("grid", help="design-space heat map over eps x log10 rho_p")
    p.add_argument("--n-eps", type=number_type("--n-eps", lo=1, hi=1000, integer=True), default=40)
    p.add_argument("--n-rho", type=number_type("--n-rho", lo=1, hi=1000, integer=True), default=40)
    p.add_argument("--eps-range", type=number_type("--eps-range"), nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--log-rho-range", type=number_type("--log-rho-range"), nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--delta", type=number_type("--delta", lo=0, hi=100), default=None,
                   help="stage-2 gamma budget of every cell (default: the synthesis default)")
    p.add_argument("--search", metavar="DIR", help="overlay the Pareto set of this search run")
    p.add_argument("--out", metavar="DIR", help="output directory (default results/grid)")
    p.add_argument("--chunk", type=number_type("--chunk", lo=1, hi=100000, integer=True), default=GRID_CHUNK,
                   help=f"cells solved and simulated between checkpoints (default {GRID_CHUNK})")
    p.add_argument("--resume", metavar="DIR", help="continue the grid checkpointed in DIR")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a DIR that holds a grid")
    _common(p)
    track_given(p)  # --resume refuses the options that would change the grid
    p.set_defaults(func=run_grid_cmd)


def _envelope(args):
    from .evaluate import Envelope

    return Envelope(max_saturation=args.max_saturation, min_cert_validity=args.min_cert_validity,
                    tyre_contact=not args.no_tyre_contact, travel=not args.no_travel, max_force=args.max_force)


def _config(args):
    from .evaluate import new_run_options
    from .ga import SearchConfig

    validation = None if str(args.validation).lower() == "none" else args.validation
    return SearchConfig(
        generations=args.generations or 15, population=args.population, seed=args.seed,
        eps_bounds=tuple(args.eps_range), log_rho_bounds=tuple(args.log_rho_range),
        delta_bounds=tuple(args.delta_range), scenarios=args.scenarios, validation=validation,
        objectives=args.objectives, envelope=_envelope(args), stiff=args.stiff,
        synth_options=new_run_options(parse_assignments(args.synth, "--synth", numeric=False)),
        time_limit=args.time_limit,
    ).check()


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def design_summary(r: dict) -> dict:
    """The JSON view of one ranked record (both rankings' metrics, the certificate's scope)."""
    keys = ("eps", "rho", "delta", "gamma", "wk_rms_accel", "rms_tyre_ratio", "rms_accel",
            "saturation_fraction", "worst_saturation", "worst_cert_violation", "max_force",
            "max_deflection", "guaranteed_road_energy", "ellipsoid_in_ts_region")
    return {**{k: r.get(k) for k in keys}, "K1": r["K"][0].tolist(), "K2": r["K"][1].tolist(),
            "certified": True}


def _progress_bar(total_evals: int, done: int, desc: str):
    """A tqdm bar counted in evaluations (solves), updated as each solve lands."""
    from tqdm import tqdm

    return tqdm(total=total_evals, initial=done, desc=desc, unit="eval", file=sys.stderr, dynamic_ncols=True)


#: Options a resumed search accepts: they change how it is computed or shown, not its result
#: (``--generations`` extends it).  Every other option given with ``--resume`` is refused.
RESUME_ALLOWED = ("--out", "--generations", "--workers", "--executor", "--scheduler", "--json")


def run_search_cmd(args: argparse.Namespace) -> int:
    from .checkpoint import load_checkpoint

    if args.resume:
        refuse_on_resume(args, RESUME_ALLOWED)
        if args.out and Path(args.out) != Path(args.resume):
            raise InputError("--out and --resume name different directories: give one")
        if not Path(args.resume).is_dir():
            raise InputError(f"--resume {args.resume}: no such directory")
    out = Path(args.resume or args.out or DEFAULT_OUT)
    cfg = _config(args)
    prepare_out_dir(out, "--resume" if args.resume else "--out")
    with run_lock(out, "--resume" if args.resume else "--out"):
        if args.resume:
            saved = int(load_checkpoint(out)["config"]["generations"])
            if args.generations is not None and args.generations < saved:
                raise InputError(f"--generations {args.generations} is fewer than the run's own {saved}: "
                                 "a resumed run can only be extended")
            cfg.generations = args.generations or saved
        elif not args.overwrite and (out / "checkpoint.json").exists():
            raise InputError(f"{out} already holds a run: use --resume {out}, --overwrite or another --out")
        return _search_in(out, cfg, args)


def _search_in(out: Path, cfg, args: argparse.Namespace) -> int:
    """The search command's work, in the locked run directory ``out``."""
    from jaxsusp.io import nan_to_none, write_atomic, write_json

    from .evaluate import OBJECTIVE_SETS
    from .frontier import frontier, frontier_json, frontier_markdown
    from .ga import run_search
    from .validation import (baselines, choose_best, markdown, plot_front, scenario_markdown, table_rows,
                             validate_front)

    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    bar = None

    def start(cfg, gen):  # after the checkpoint's state is restored: no bar before its errors
        nonlocal bar
        bar = _progress_bar(cfg.generations * cfg.population, gen * cfg.population, "search")

    def update(gen, records):
        ok = [r for r in records if r["status"] == "ok"]
        best = min((r["wk_rms_accel"] for r in ok), default=math.nan)
        bar.set_postfix(gen=gen, ranked=f"{len(ok)}/{len(records)}", best_wk=f"{best:.4f}", refresh=True)

    try:
        res = run_search(cfg, out, resume=bool(args.resume), progress=update, executor=args.executor,
                         scheduler=args.scheduler, workers=args.workers, on_solved=lambda *a: bar.update(1),
                         on_start=start)
    finally:
        if bar is not None:
            bar.close()
    cfg = res.config
    train, valid = cfg.setup(), (cfg.validation_setup() if cfg.validation else None)
    base = baselines(train, valid)
    rows = validate_front(res.pareto, train, valid) if valid is not None else []
    best, why = choose_best(rows, cfg.objectives) if valid is not None else (None, "no validation set")
    flat = table_rows(rows, base)
    first = OBJECTIVE_SETS[cfg.objectives][0]
    front = frontier(res.records, cfg.envelope.names(), first)
    write_json(out / "validation.json", {"rule": why, "rows": [
        {"design": design_summary(r["design"]), "train": r["train"], "validation": r["validation"]} for r in rows],
        "baselines": base, "frontier": frontier_json(front)})
    write_atomic(out / "validation.md", "# Train against validation\n\n" + markdown(flat)
                 + f"\nbest.json: {why}\n\n## Per validation scenario\n\n"
                 + (scenario_markdown(best, base) if valid is not None else "")
                 + "\n## What binds (training set, every certified design this run evaluated)\n\n"
                 + frontier_markdown(front, base["paper24"]["train"][first], "paper24",
                                     "W_k RMS" if first == "wk_rms_accel" else "RMS accel"))
    if best is not None:
        from jaxsusp.controllers import gains_json

        b = design_summary(best["design"])
        write_json(out / "best.json", gains_json(best["design"]["K"], **{k: v for k, v in b.items() if k not in ("K1", "K2")},
                                                 objectives=cfg.objectives, selected_by=why,
                                                 validation_wk_rms_accel=best["validation"]["wk_rms_accel"]))
    elif (out / "best.json").exists():
        (out / "best.json").unlink()  # a stale best from an earlier run must not stand for this one
    write_json(out / "metadata.json", {
        "versions": versions(), "seed": cfg.seed, "config": nan_to_none(_asdict(cfg)), "argv": sys.argv[1:],
        "executor": args.executor, "scheduler": args.scheduler, "started": started,
        "seconds_this_call": res.seconds, "evaluations": len(res.records), "generations_done": res.generations_done,
        "scenarios": train.scenario_set().as_dict(),
        "validation_scenarios": valid.scenario_set().as_dict() if valid is not None else None})
    plot_front(res.records, rows, base, cfg.objectives, out / "pareto.png")
    pareto = [design_summary(r) for r in res.pareto]
    result = {"best": design_summary(best["design"]) if best else None, "best_rule": why,
              "best_validation": None if best is None else {k: best["validation"][k] for k in
                                                            ("wk_rms_accel", "rms_tyre_ratio", "worst_saturation",
                                                             "worst_cert_violation", "envelope_met")},
              "pareto": pareto, "evaluations": len(res.records), "generations": res.generations_done,
              "seconds": round(res.seconds, 1), "baselines": {k: {w: (None if v[w] is None else {
                  m: v[w][m] for m in ("wk_rms_accel", "rms_tyre_ratio", "rms_accel", "worst_saturation")})
                  for w in ("train", "validation")} for k, v in base.items()}, "out": str(out)}
    counts: dict[str, int] = {}
    for r in res.records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    text = (markdown(flat) + f"\nbest.json: {why}\n" + f"{len(res.records)} evaluations in {res.generations_done} "
            "generations: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f"\nfiles in {out}")
    from jaxsusp.cli import emit

    emit(nan_to_none(result), args.json, text)
    return 0


def _asdict(cfg) -> dict:
    from dataclasses import asdict

    return asdict(cfg)


#: Options a resumed grid accepts (they do not change its cells).
GRID_RESUME_ALLOWED = ("--out", "--workers", "--executor", "--scheduler", "--json", "--search", "--chunk")


def _grid_config(args) -> dict:
    """Everything that determines a grid's cells (saved in its checkpoint), checked."""
    from dataclasses import asdict

    from .evaluate import EvalSetup, check_synth_options, new_run_options
    from .grid import GRID_EPS, GRID_LOG_RHO, grid_axes

    cfg = {"n_eps": args.n_eps, "n_rho": args.n_rho, "eps_range": list(args.eps_range or GRID_EPS),
           "log_rho_range": list(args.log_rho_range or GRID_LOG_RHO), "scenarios": args.scenarios,
           "objectives": args.objectives, "envelope": asdict(_envelope(args)), "stiff": args.stiff,
           "synth_options": check_synth_options(new_run_options(parse_assignments(args.synth, "--synth",
                                                                                  numeric=False))),
           "time_limit": args.time_limit}
    if args.delta is not None:
        cfg["synth_options"]["delta"] = args.delta
    grid_axes(cfg["n_eps"], cfg["n_rho"], tuple(cfg["eps_range"]), tuple(cfg["log_rho_range"]))
    EvalSetup(args.scenarios, args.objectives, _envelope(args), 1e-3, args.stiff).scenario_set()
    return cfg


def run_grid_cmd(args: argparse.Namespace) -> int:
    from jaxsusp.io import nan_to_none

    from .checkpoint import GRID_CHECKPOINT, load_grid_checkpoint, save_grid_checkpoint
    from .evaluate import Envelope, EvalSetup
    from .executors import SolvePool
    from .grid import grid_axes, plot_grid, read_pareto_csv, run_grid
    from .solving import WORKER_DEVICES

    if args.resume:
        refuse_on_resume(args, GRID_RESUME_ALLOWED)
        if args.out and Path(args.out) != Path(args.resume):
            raise InputError("--out and --resume name different directories: give one")
        cfg = load_grid_checkpoint(args.resume)["config"]
    else:
        cfg = _grid_config(args)
    out = Path(args.resume or args.out or "results/grid")
    pareto = read_pareto_csv(args.search) if args.search else None
    out = prepare_out_dir(out, "--resume" if args.resume else "--out")
    with run_lock(out, "--resume" if args.resume else "--out"):
        if args.resume:
            state = load_grid_checkpoint(out)  # again, under the lock
            cfg, done = state["config"], state["records"]
        elif not args.overwrite and (out / GRID_CHECKPOINT).exists():
            raise InputError(f"{out} already holds a grid: use --resume {out}, --overwrite or another --out")
        else:
            done = []
        try:
            eps, log_rho = grid_axes(cfg["n_eps"], cfg["n_rho"], tuple(cfg["eps_range"]),
                                     tuple(cfg["log_rho_range"]))
            setup = EvalSetup(cfg["scenarios"], cfg["objectives"], Envelope(**cfg["envelope"]), 1e-3, cfg["stiff"])
            options, time_limit = dict(cfg["synth_options"]), float(cfg["time_limit"])
        except (KeyError, TypeError) as e:
            raise InputError(f"--resume {out}: the checkpoint's configuration is not this version's "
                             f"({type(e).__name__}: {e})") from None
        save_grid_checkpoint(out, cfg, done)
        bar = _progress_bar(len(eps) * len(log_rho), len(done), "grid")
        with SolvePool(args.executor, args.workers, args.scheduler, time_limit,
                       warm_module="jaxsusp.synthesis", worker_devices=WORKER_DEVICES) as pool:
            records = run_grid(eps, log_rho, pool, setup, out / "grid.csv", options=options,
                               on_solved=lambda *a: bar.update(1), done=done, chunk=args.chunk,
                               on_chunk=lambda recs: save_grid_checkpoint(out, cfg, recs))
        bar.close()
        png = plot_grid(records, eps, log_rho, out / "grid.png", pareto,
                        title=f"design space on scenario set {setup.scenario_set().name}")
        from .grid_dataset import write_grid_dataset

        nc = write_grid_dataset(records, eps, log_rho, out / "grid.nc", {
            "scenario_set": setup.scenario_set().name, "objectives": cfg["objectives"],
            "delta": options.get("delta", "default")})
    counts: dict[str, int] = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    # The map shows every cell; "best" is among the cells that meet the envelope.
    ok = [r for r in records if r["status"] == "ok"]
    key = "wk_rms_accel" if cfg["objectives"] == "comfort" else "rms_accel"
    best = min(ok, key=lambda r: r[key], default=None)
    result = {"cells": len(records), "counts": counts, "csv": str(out / "grid.csv"), "png": str(png), "netcdf": str(nc),
              "best": design_summary(best) if best else None, "best_by": key}
    from jaxsusp.cli import emit

    emit(nan_to_none(result), args.json)
    return 0
