"""``jaxsusp tune --from paper24|FILE.json --eps E --rho R [--steps N] [--roads ...]
[--gamma-budget G] [--out DIR] [--json]``: certified gradient tuning (issue 6).

``--json`` prints one line: K1, K2, certified, gamma (from :func:`jaxsusp.synthesis.certify`
on the final gains, not from the tuner), ``before`` and ``after`` metrics on road (25), and the
validation table.  DIR (default ``results/tune/run``) gets ``gains.json`` (a gains file, written
atomically), ``loss.png``, ``validation.csv``, ``validation.md`` and ``history.csv``.
A start that does not certify is a result (exit 0, ``"certified": false``); bad input exits 2.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from jaxsusp.errors import InputError

DEFAULT_OUT = "results/tune/run"
#: Held-out roads: other seeds of the training class, a gentler and a harsher class.  Class C
#: is at 10 m/s: at 20 m/s paper24 itself leaves the T-S region (986 N, 60 V).
HELD_OUT_ROADS = "iso-B:11,iso-B:12,iso-A:13,iso-C:14@10"
LONG_ROADS = "paper,iso-B:11"  #: roads of the 20 s check
MS_FACTORS = (0.8, 1.2)  #: sprung-mass perturbations of the robustness check
METRICS = ("rms_accel", "max_voltage", "saturation_fraction", "max_force", "ts_violation",
           "max_deflection", "valid")


def _num(name, lo=None, positive=False, integer=False):
    def parse(text):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise InputError(f"--{name}: {text!r} is not a{'n integer' if integer else ' number'}") from None
        if not math.isfinite(v) or (positive and v <= 0) or (lo is not None and v < lo):
            raise InputError(f"--{name} must be {'> 0' if positive else f'>= {lo}'}, got {text}")
        return v
    return parse


def register(subparsers) -> None:
    from .tune import DEFAULT_TRAIN_ROADS, TuneConfig, Weights

    d, w = TuneConfig(0.5, 1.0), Weights()
    ps = subparsers.add_parser("tune", help="gradient tuning of K1, K2 that stays LMI-certified")
    ps.add_argument("--from", dest="start", required=True, help="paper24|paper26|paper27 or a gains file")
    ps.add_argument("--eps", required=True, type=_num("eps"), help="saturation sector, in (0, 1)")
    ps.add_argument("--rho", required=True, type=_num("rho"), help="ellipsoid level rho_p > 0")
    ps.add_argument("--steps", type=_num("steps", lo=0, integer=True), default=d.steps)
    ps.add_argument("--roads", default=DEFAULT_TRAIN_ROADS,
                    help=f"training roads, paper|iso-X[:seed][@speed], comma separated ({DEFAULT_TRAIN_ROADS})")
    ps.add_argument("--gamma-budget", type=_num("gamma-budget", positive=True),
                    help="accept only gains certified with gamma <= G (default: unbounded)")
    ps.add_argument("--lr", type=_num("lr", positive=True), default=d.lr, help="peak Adam step")
    ps.add_argument("--duration", type=_num("duration", positive=True), default=d.duration,
                    help="training horizon [s]")
    for name, v, what in (("w-sat", w.sat, "saturation"), ("w-force", w.force, "|F_a| > 800 N"),
                          ("w-defl", w.defl, "deflection beyond the rattle limit")):
        ps.add_argument(f"--{name}", type=_num(name, lo=0.0), default=v, help=f"weight on {what}")
    ps.add_argument("--rattle", type=_num("rattle", positive=True), default=w.rattle,
                    help="suspension travel limit [m]")
    ps.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory ({DEFAULT_OUT})")
    ps.add_argument("--no-validate", action="store_true", help="skip the validation table")
    ps.add_argument("--no-progress", action="store_true", help="no progress bar")
    ps.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ps.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# Validation


def _metrics(p, K, roads_spec, duration):
    """{label: [metrics dict of each K]} on the roads of ``roads_spec``; K (N, 2, 6)."""
    from jaxsusp.roads import stack_roads
    from jaxsusp.simulate import simulate_batch

    from .tune import parse_roads

    labels, roads = zip(*parse_roads(roads_spec))
    m = simulate_batch(p, K, stack_roads(list(roads)), duration, road_batched=True)
    return {lab: [m.to_dict((i, j)) for j in range(K.shape[0])] for i, lab in enumerate(labels)}


def validate(K_before, K_after, eps, rho, train_roads, duration=5.0) -> list[dict]:
    """Rows {scenario, road, duration, plant, certified_before/after, <metric>_before/after}.

    Scenarios: training roads, held-out roads, a 20 s horizon and m_s ± 20 % (on road (25),
    with the certificate re-checked on the perturbed plant).
    """
    import numpy as np

    from jaxsusp.params import plant_params
    from jaxsusp.synthesis import certify

    K = np.stack([K_before, K_after])
    p0 = plant_params()
    cases = [("training", train_roads, duration, "nominal", p0),
             ("held-out", HELD_OUT_ROADS, duration, "nominal", p0),
             ("long horizon", LONG_ROADS, 20.0, "nominal", p0)]
    cases += [(f"m_s {f - 1:+.0%}", "paper", duration, f"ms={p0.ms * f:g}", plant_params(ms=p0.ms * f))
              for f in MS_FACTORS]
    rows = []
    for scenario, roads, dur, plant, p in cases:
        cert = [certify(k[0], k[1], eps, rho, p=p) for k in K] if plant != "nominal" else None
        for road, ms in _metrics(p, K, roads, dur).items():
            row = {"scenario": scenario, "road": road, "duration": dur, "plant": plant}
            if cert:
                row.update(certified_before=cert[0].feasible, certified_after=cert[1].feasible)
            for name in METRICS:
                row[f"{name}_before"], row[f"{name}_after"] = ms[0][name], ms[1][name]
            rows.append(row)
    return rows


def _fmt(v):
    if isinstance(v, bool) or v is None:
        return str(v)
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown(rows: list[dict]) -> str:
    """The validation table as Markdown (RMS change in percent added)."""
    head = ["scenario", "road", "T [s]", "plant", "RMS before", "RMS after", "change",
            "max |u| after [V]", "sat after", "max |F_a| after [N]", "max defl after [m]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        b, a = r["rms_accel_before"], r["rms_accel_after"]
        ch = f"{100 * (a / b - 1):+.1f} %" if (a is not None and b) else "n/a"
        cells = [r["scenario"], r["road"], _fmt(r["duration"]), r["plant"], _fmt(b), _fmt(a), ch,
                 _fmt(r["max_voltage_after"]), _fmt(r["saturation_fraction_after"]),
                 _fmt(r["max_force_after"]), _fmt(r["max_deflection_after"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Outputs


def plot_history(history: list[dict], labels: list[str], path: Path) -> None:
    """Loss and per-road RMS [m/s²] against the step, accepted steps only marked."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .checkpoint import write_atomic

    k = [h["step"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(k, [h["loss"] for h in history], "k.-")
    ax[0].set(xlabel="step", ylabel="training loss", title="loss (RMS + penalties)")
    for i, lab in enumerate(labels):
        ax[1].plot(k, [h["rms"][i] for h in history], ".-", label=lab)
    ax[1].set(xlabel="step", ylabel="RMS sprung accel [m/s²]", title="RMS per training road")
    ax[1].legend(fontsize=8)
    g = ax[1].twinx()
    g.plot(k, [h["gamma"] for h in history], "r--", lw=1)
    g.set_ylabel("certified γ", color="r")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def run(args) -> int:
    import numpy as np

    from jaxsusp.cli import emit
    from jaxsusp.controllers import gains_json, load_gains
    from jaxsusp.synthesis import certify, check_eps_rho

    from .checkpoint import nan_to_none, write_atomic, write_csv
    from .tune import TuneConfig, Weights, parse_roads, tune

    eps, rho = check_eps_rho(args.eps, args.rho)
    K0 = load_gains(args.start)
    parse_roads(args.roads)  # bad road names are input errors, before any work
    cfg = TuneConfig(eps, rho, steps=args.steps, lr=args.lr, gamma_budget=args.gamma_budget,
                     roads=args.roads, duration=args.duration,
                     weights=Weights(args.w_sat, args.w_force, args.w_defl, args.rattle))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out {out}: cannot create the directory ({e.strerror})") from None

    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps + 1, desc="tune", unit="step", leave=False)

    def on_step(k, info):
        if bar is not None:
            bar.set_postfix(loss=f"{info['loss']:.4f}", rms=f"{info['rms'][0]:.4f}",
                            gamma=f"{info['gamma']:.3g}", refresh=False)
            bar.update(1)

    t0 = time.perf_counter()
    res = tune(K0, cfg, on_step=on_step)
    if bar is not None:
        bar.close()
    result = {"certified": res.certified, "gamma": res.gamma, "K1": None, "K2": None,
              "from": args.start, "eps": eps, "rho": rho, "gamma_budget": cfg.gamma_budget,
              "gamma_start": res.gamma0, "steps": cfg.steps, "accepted": res.accepted,
              "rejected": res.rejected, "retracted": res.retracted, "steps_run": res.steps_run,
              "start_loss": res.start_loss, "best_loss": res.best_loss,
              "grad_time_s": res.grad_time, "step_time_s": res.step_time, "reason": res.reason,
              "train_roads": res.road_labels, "out": str(out)}
    K_after = res.K if res.certified else None
    if K_after is not None:
        # The reported certificate comes from the synthesis module, not the tuning loop.
        c = certify(K_after[0], K_after[1], eps, rho)
        result.update(certified=bool(c.feasible), gamma=c.gamma if c.feasible else None,
                      K1=K_after[0].tolist(), K2=K_after[1].tolist())
        write_atomic(out / "gains.json", json.dumps(gains_json(
            K_after, eps=eps, rho=rho, gamma=result["gamma"], certified=result["certified"],
            tuned_from=args.start, gamma_budget=cfg.gamma_budget), indent=2) + "\n")
    K_out = K_after if K_after is not None else K0
    paper = _paper_row(K0, K_out)
    result["before"] = {m: paper[f"{m}_before"] for m in METRICS}
    result["after"] = {m: paper[f"{m}_after"] for m in METRICS} if K_after is not None else None
    rows = [] if args.no_validate else validate(K0, K_out, eps, rho, cfg.roads, cfg.duration)
    if rows:
        header = list(dict.fromkeys(k for r in rows for k in r))  # m_s rows add columns
        write_csv(out / "validation.csv", header, [[r.get(k) for k in header] for r in rows])
        write_atomic(out / "validation.md", markdown(rows))
        result["validation"] = rows
    if res.history:
        plot_history(res.history, res.road_labels, out / "loss.png")
        cols = ["step", "loss", "gamma", "substeps", "certified", "retracted", "halvings"]
        write_csv(out / "history.csv", cols + [f"rms_{lab}" for lab in res.road_labels],
                  [[h[c] for c in cols] + h["rms"] for h in res.history])
    result["wall_s"] = time.perf_counter() - t0
    emit(nan_to_none(result), args.json, text=_text(result, rows))
    return 0


def _paper_row(K0, K1):
    import numpy as np

    from jaxsusp.params import plant_params

    ms = _metrics(plant_params(), np.stack([K0, K1]), "paper", 5.0)["paper"]
    return {f"{m}_{w}": ms[i][m] for m in METRICS for i, w in enumerate(("before", "after"))}


def _text(r: dict, rows: list[dict]) -> str:
    lines = [f"tune from {r['from']} at eps={r['eps']:g} rho={r['rho']:g}"
             f" (gamma budget {r['gamma_budget'] or 'none'}): certified={r['certified']}"
             + (f", gamma = {r['gamma']:.4g} (start {r['gamma_start']:.4g})" if r["certified"] else
                f" ({r['reason']})"),
             f"  {r['steps_run']} of {r['steps']} steps: {r['accepted']} kept, {r['rejected']} "
             f"without a certified point, {r['retracted']} retracted (loss rose); "
             f"{r['step_time_s']:.2f} s/step (gradient {r['grad_time_s']:.2f} s); "
             f"loss {r['start_loss']:.4g} -> {r['best_loss']:.4g}"]
    if r["K1"]:
        lines += [f"  K{i} = [" + ", ".join(f"{v:.6g}" for v in r[f"K{i}"]) + "]" for i in (1, 2)]
    if rows:
        lines += ["", markdown(rows)]
    lines.append(f"  files in {r['out']}")
    return "\n".join(lines)
