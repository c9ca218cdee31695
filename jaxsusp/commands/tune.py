"""``jaxsusp tune --from paper24|FILE.json --eps E --rho R [--scenarios NAME|FILE | --roads ...]
[--objective wk|rms] [--gamma-budget G] [--steps N] [--out DIR] [--json]``: certified tuning.

``--json`` prints one object: K1, K2, certified, gamma (from :func:`jaxsusp.synthesis.certify`
on the final gains — tune's final check, not the loop's bookkeeping), ``before`` and ``after``
metrics on road (25), and the train/validation table with the operating envelope's verdict per
scenario and per set (``envelope_met``).  Steps are kept only inside the envelope unless
``--no-envelope`` (:attr:`jaxsusp.tune.TuneConfig.envelope`).  DIR (default ``results/tune/run``) gets
``gains.json`` (only when the final gains are certified), ``loss.png``, ``validation.csv``,
``validation.md`` and ``history.csv``.  A start that does not certify is a result (exit 0,
``"certified": false``); bad input exits 2 before any work.

While it runs, DIR holds ``tune_checkpoint.json`` (:mod:`jaxsusp.tune_checkpoint`, rewritten
after every step, removed when the run is finished) and a lock: ``jaxsusp tune --resume DIR``
continues an interrupted run exactly as it was configured (only ``--out DIR``, ``--json`` and
``--no-progress`` may be given with it); a second run into DIR is refused while one runs.
"""

from __future__ import annotations

import time
from pathlib import Path

from ..io import given_options, track_given
from ..parsing import number_type

DEFAULT_OUT = "results/tune/run"
#: Options a resumed run accepts (they change neither the tuning nor its files' contents).
RESUME_ALLOWED = ("--out", "--json", "--no-progress")
#: Metrics of the before/after tables.
METRICS = ("wk_rms_accel", "rms_accel", "max_voltage", "saturation_fraction", "cert_violation",
           "max_force", "max_deflection", "rms_tyre_ratio", "valid")


def register(subparsers) -> None:
    from ..scenarios import MAX_DURATION
    from ..tune import DEFAULT_TRAIN_ROADS, TuneConfig
    from ..tune_loss import OBJECTIVES, Weights

    d, w = TuneConfig(0.5, 1.0), Weights()
    ps = subparsers.add_parser("tune", help="gradient tuning of K1, K2 that stays LMI-certified")
    ps.add_argument("--from", dest="start", help="paper24|paper26|paper27 or a gains file (required unless --resume)")
    ps.add_argument("--eps", type=number_type("--eps"), help="saturation sector, in (0, 1) (required unless --resume)")
    ps.add_argument("--rho", type=number_type("--rho"), help="ellipsoid level rho_p > 0 (required unless --resume)")
    ps.add_argument("--steps", type=number_type("--steps", lo=0, integer=True), default=d.steps)
    ps.add_argument("--scenarios", metavar="NAME|FILE",
                    help="training scenario set: train | validation | a JSON/TOML file (default: --roads)")
    ps.add_argument("--roads", default=DEFAULT_TRAIN_ROADS,
                    help=f"training roads on the nominal car, comma separated ({DEFAULT_TRAIN_ROADS})")
    ps.add_argument("--duration", type=number_type("--duration", positive=True, hi=MAX_DURATION), default=d.duration,
                    help="horizon of --roads [s]")
    ps.add_argument("--objective", choices=OBJECTIVES, default=d.objective,
                    help="ride objective: wk (ISO 2631-1 weighted RMS, default) | rms")
    ps.add_argument("--validation", default="validation", metavar="NAME|FILE",
                    help="scenario set of the before/after table (default validation)")
    ps.add_argument("--gamma-budget", type=number_type("--gamma-budget", positive=True),
                    help="accept only gains certified with gamma <= G (default: unbounded)")
    ps.add_argument("--lr", type=number_type("--lr", positive=True), default=d.lr, help="peak Adam step")
    for name, v, what in (("w-sat", w.sat, "saturated share beyond half the envelope's 1 %%"),
                          ("w-cert", w.cert, "share outside the certificate's premises beyond 0.5 %%"),
                          ("w-defl", w.defl, "travel beyond the rattle space"),
                          ("w-tyre", w.tyre, "tyre load beyond the static load")):
        ps.add_argument(f"--{name}", type=number_type(f"--{name}", lo=0.0), default=v, help=f"weight on {what}")
    ps.add_argument("--no-envelope", action="store_true",
                    help="let steps break the operating envelope (saturation <= 1 %%, certificate validity "
                         ">= 99 %%, tyre contact, travel) on a training scenario: the penalties alone then guard it")
    ps.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory ({DEFAULT_OUT})")
    ps.add_argument("--resume", metavar="DIR", help="continue the unfinished run in DIR as it was configured")
    ps.add_argument("--overwrite", action="store_true", help="start afresh in a DIR that holds an unfinished run")
    ps.add_argument("--no-validate", action="store_true", help="skip the validation table")
    ps.add_argument("--no-progress", action="store_true", help="no progress bar")
    ps.add_argument("--json", action="store_true", help="one JSON object on stdout")
    track_given(ps)  # --resume refuses the options that would change the run
    ps.set_defaults(func=run)


def scenario_rows(K_before, K_after, eps, sets) -> list[dict]:
    """Rows {set, scenario, <metric>_before, <metric>_after, fails_before, fails_after} on each
    named scenario set; ``fails_*`` names the operating envelope's constraints that fail there
    (the search's test, :mod:`jaxsusp.envelope`), "" where all hold."""
    import numpy as np

    from ..envelope import Envelope, envelope_margins
    from ..scenarios import simulate_scenarios

    K, env = np.stack([K_before, K_after]), Envelope()
    rows = []
    for sset in sets:
        m = simulate_scenarios(sset, K, eps=eps)
        g = envelope_margins(m, sset, env)  # (C, S, 2)
        for i, name in enumerate(sset.names):
            row = {"set": sset.name, "scenario": name}
            for metric in METRICS:
                v = np.asarray(getattr(m, metric))[i]
                row[f"{metric}_before"] = bool(v[0]) if metric == "valid" else float(v[0])
                row[f"{metric}_after"] = bool(v[1]) if metric == "valid" else float(v[1])
            for j, when in enumerate(("before", "after")):
                row[f"fails_{when}"] = "; ".join(n for n, v in zip(env.names(), g[:, i, j]) if not v <= 0)
            rows.append(row)
    return rows


def envelope_met(rows: list[dict], when: str = "after") -> dict:
    """{set: whether the envelope holds on every scenario of it} from :func:`scenario_rows`."""
    out: dict = {}
    for r in rows:
        out[r["set"]] = out.get(r["set"], True) and not r[f"fails_{when}"]
    return out


def markdown(rows: list[dict]) -> str:
    """The before/after table as Markdown (W_k RMS change in percent)."""
    head = ["set", "scenario", "W_k before", "W_k after", "change", "max |u| after [V]",
            "sat after", "cert. viol. after", "max |F_a| after [N]", "valid after", "envelope fails after"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        b, a = r["wk_rms_accel_before"], r["wk_rms_accel_after"]
        ch = f"{100 * (a / b - 1):+.1f} %" if b and a == a else "n/a"
        cells = [r["set"], r["scenario"], f"{b:.4g}", f"{a:.4g}", ch, f"{r['max_voltage_after']:.3g}",
                 f"{r['saturation_fraction_after']:.3g}", f"{r['cert_violation_after']:.3g}",
                 f"{r['max_force_after']:.4g}", str(r["valid_after"]), r["fails_after"] or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_history(history: list[dict], labels: list[str], path: Path) -> None:
    """Loss and per-scenario ride objective against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import save_figure

    k = [h["step"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(k, [h["loss"] for h in history], "k.-")
    ax[0].set(xlabel="step", ylabel="training loss", title="loss (ride + penalties)")
    for i, lab in enumerate(labels):
        ax[1].plot(k, [h["rms"][i] for h in history], ".-", label=lab)
    ax[1].set(xlabel="step", ylabel="ride objective [m/s²]", title="per training scenario")
    ax[1].legend(fontsize=7)
    g = ax[1].twinx()
    g.plot(k, [h["gamma"] for h in history], "r--", lw=1)
    g.set_ylabel("certified γ", color="r")
    fig.tight_layout()
    save_figure(fig, path)


def run(args) -> int:
    from dataclasses import replace

    from ..controllers import load_gains
    from ..envelope import Envelope
    from ..errors import InputError
    from ..io import prepare_out_dir, refuse_on_resume, run_lock
    from ..scenarios import load_scenarios
    from ..synthesis import check_eps_rho
    from ..tune import TuneConfig
    from ..tune_checkpoint import TUNE_CHECKPOINT, load_tune_checkpoint
    from ..tune_loss import Weights

    if args.resume:
        refuse_on_resume(args, RESUME_ALLOWED)
        if "--out" in given_options(args) and Path(args.out) != Path(args.resume):
            raise InputError("--out and --resume name different directories: give one")
        if not Path(args.resume).is_dir():
            raise InputError(f"--resume {args.resume}: no such directory")
        out = prepare_out_dir(args.resume, "--resume")
        with run_lock(out, "--resume"):
            ck = load_tune_checkpoint(out)
            return _tune_in(out, ck["cfg"], ck["K0"], ck["from"], ck["valid"], args, ck)
    missing = [o for o, v in (("--from", args.start), ("--eps", args.eps), ("--rho", args.rho)) if v is None]
    if missing:
        raise InputError(f"the following arguments are required: {', '.join(missing)} (or --resume DIR)")
    eps, rho = check_eps_rho(args.eps, args.rho)
    K0 = load_gains(args.start)
    cfg = TuneConfig(eps, rho, steps=args.steps, lr=args.lr, gamma_budget=args.gamma_budget,
                     scenarios=args.scenarios, roads=args.roads, duration=args.duration, objective=args.objective,
                     weights=Weights(args.w_sat, args.w_cert, args.w_defl, args.w_tyre),
                     envelope=None if args.no_envelope else Envelope())
    cfg = replace(cfg, scenarios=cfg.scenario_set())  # TuneConfig alone decides --scenarios or --roads
    valid = None if args.no_validate else load_scenarios(args.validation)
    out = prepare_out_dir(args.out)
    with run_lock(out):
        if not args.overwrite and (out / TUNE_CHECKPOINT).exists():
            raise InputError(f"{out} holds an unfinished tuning run: use --resume {out}, --overwrite or another --out")
        return _tune_in(out, cfg, K0, args.start, valid, args, None)


def _tune_in(out: Path, cfg, K0, start: str, valid, args, ck: dict | None) -> int:
    """The tune command's work in the locked directory ``out``; ``ck``: the checkpoint resumed."""
    import numpy as np

    from ..cli import emit
    from ..controllers import format_gains, gains_json
    from ..io import nan_to_none, write_atomic, write_csv, write_json
    from ..params import plant_params
    from ..roads import paper_road
    from ..simulate import simulate_batch
    from ..tune import tune
    from ..tune_checkpoint import TUNE_CHECKPOINT, config_data, save_tune_checkpoint

    eps, rho, train = cfg.eps, cfg.rho, cfg.scenarios
    if ck is None:
        saved = {"config": config_data(cfg, train), "start": {"from": start, "K": np.asarray(K0).tolist()},
                 "validation": None if valid is None else valid.as_dict()}
        save_tune_checkpoint(out, {**saved, "loop": None})
    else:
        saved = {k: ck[k] for k in ("config", "start", "validation")}
    bar = None

    def on_start(done):  # after the checkpoint's state is in place: no bar before its errors
        nonlocal bar
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps + 1, initial=done, desc="tune", unit="step", leave=False)

    def on_step(k, info):
        if bar is not None:
            bar.set_postfix(loss=f"{info['loss']:.4f}", gamma=f"{info['gamma']:.3g}", refresh=False)
            bar.update(1)

    t0 = time.perf_counter()
    try:
        res = tune(K0, cfg, on_step=on_step, on_start=on_start, resume=None if ck is None else ck["loop"],
                   on_checkpoint=lambda state: save_tune_checkpoint(out, {**saved, "loop": state}))
    finally:
        if bar is not None:
            bar.close()
    result = {"certified": False, "gamma": None, "K1": None, "K2": None, "from": start,
              "eps": eps, "rho": rho, "gamma_budget": cfg.gamma_budget, "gamma_start": res.gamma0,
              "objective": cfg.objective, "scenarios": train.name, "steps": cfg.steps,
              "accepted": res.accepted, "rejected": res.rejected, "retracted": res.retracted,
              "envelope_held": cfg.envelope is not None, "envelope_refused": res.envelope_refused,
              "steps_run": res.steps_run, "start_loss": res.start_loss, "best_loss": res.best_loss,
              "grad_time_s": res.grad_time, "step_time_s": res.step_time, "reason": res.reason,
              "train_scenarios": res.road_labels, "out": str(out)}
    K_after = None
    (out / "gains.json").unlink(missing_ok=True)  # a gains file in DIR is always this run's
    if res.certified:
        # tune()'s final check is synthesis.certify on these gains: its certificate is reported.
        c, K_after = res.certificate, res.K
        scope = c.as_dict()
        result.update(certified=True, gamma=c.gamma, K1=K_after[0].tolist(), K2=K_after[1].tolist(),
                      certificate_scope={k: scope.get(k) for k in ("guaranteed_road_energy", "ellipsoid_in_ts_region")})
        write_json(out / "gains.json", gains_json(K_after, eps=eps, rho=rho, gamma=c.gamma, certified=True,
                                                  tuned_from=start, gamma_budget=cfg.gamma_budget))
    K_out = K_after if K_after is not None else K0
    m = simulate_batch(plant_params(), np.stack([K0, K_out]), paper_road(), 5.0, eps=eps)
    result["before"] = {k: m.to_dict(0)[k] for k in METRICS}
    result["after"] = {k: m.to_dict(1)[k] for k in METRICS} if K_after is not None else None
    rows = [] if valid is None else scenario_rows(K0, K_out, eps, [train, valid])
    result["validation"] = None  # the key is always there: null with --no-validate
    result["envelope_met"] = None  # {set: bool} for the final gains, with the validation table
    if rows:
        result["envelope_met"] = envelope_met(rows, "after" if K_after is not None else "before")
        header = list(rows[0])
        write_csv(out / "validation.csv", header, [[r[k] for k in header] for r in rows])
        write_atomic(out / "validation.md", markdown(rows))
        result["validation"] = rows
    if res.history:
        plot_history(res.history, res.road_labels, out / "loss.png")
        cols = ["step", "loss", "gamma", "substeps", "certified", "retracted", "halvings"]
        write_csv(out / "history.csv", cols + [f"ride_{lab}" for lab in res.road_labels],
                  [[h[c] for c in cols] + h["rms"] for h in res.history])
    result["wall_s"] = time.perf_counter() - t0
    lines = [f"tune from {start} at eps={eps:g} rho={rho:g} (gamma budget {cfg.gamma_budget or 'none'}, "
             f"objective {cfg.objective}, scenarios {train.name}): certified={result['certified']}"
             + (f", gamma = {result['gamma']:.4g} (start {res.gamma0:.4g})" if result["certified"]
                else f" ({result['reason']})"),
             f"  {res.steps_run} of {cfg.steps} steps: {res.accepted} kept, {res.rejected} without a "
             f"certified point, {res.retracted} retracted, {res.envelope_refused} candidates refused by the "
             f"envelope{'' if cfg.envelope is not None else ' (not held: --no-envelope)'}; {res.step_time:.2f} s/step; "
             f"loss {res.start_loss:.4g} -> {res.best_loss:.4g}"]
    if K_after is not None:
        lines += [f"  K{i + 1} = {row}" for i, row in enumerate(format_gains(K_after))]
    if rows:
        met = result["envelope_met"]
        lines += ["  operating envelope on every scenario: "
                  + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in met.items()), "", markdown(rows)]
    lines.append(f"  files in {out}")
    (out / TUNE_CHECKPOINT).unlink()  # every result is written: the run is finished
    emit(nan_to_none(result), args.json, text="\n".join(lines))
    return 0
