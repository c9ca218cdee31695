"""Reproduce Du & Zhang, figure by figure, and check the paper's claims about road (25).

Writes into ``--out`` (default results/paper/): fig03_acceleration.png … fig08_membership.png
(paper24 against passive and skyhook), fig09_paper26.png and fig10_paper27.png (sprung
displacement and voltage), metrics.csv / metrics.md (passive, skyhook, paper24/26/27 and this
tool's own designs: synthesis default, search best and tuned gains where their result files
exist), and claims.md / claims.json (each claim beside the measured numbers).

    python experiments/paper.py [--duration 5] [--out results/paper]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import jaxsusp as js
import matplotlib.pyplot as plt
import numpy as np

from jaxsusp.plotting import color

ROAD = "road (25)"
TABLE_COLUMNS = ("rms_accel", "peak_accel", "rms_zs", "peak_zs", "max_deflection", "rms_tyre_load",
                 "max_force", "max_voltage", "saturation_fraction", "ts_violation", "valid")
#: The plant of every run here (Tables 1–2 defaults); limits and T-S bounds in figures come from it.
js.configure()  # float64 and one XLA host device per core, before any array
PLANT = js.plant_params()
#: Result files of the tool's own designs, used when present: label -> (path, eps, rho).
OWN_DESIGNS = {"search": Path("results/search/best.json"), "tuned": Path("results/tune/paper24/gains.json")}


def own_designs() -> dict[str, np.ndarray]:
    """The synthesis default at the paper's (ε, ρ_p) and any search / tuning results on disk."""
    from jaxsusp.synthesis import design

    out = {}
    d = design(js.PRESETS["paper24"]["eps"], js.PRESETS["paper24"]["rho"])
    if d.feasible:
        out["design"] = d.K
    for label, path in OWN_DESIGNS.items():
        if path.exists():
            try:
                out[label] = js.load_gains(str(path))
            except js.InputError as e:
                print(f"skipping {label}: {e}", file=sys.stderr)
    return out


def simulate_all(duration: float) -> tuple[dict, dict]:
    p, road = PLANT, js.paper_road()
    ctrls = {"passive": js.Passive(), "skyhook": js.Skyhook()}
    ctrls.update({n: js.make_controller("fuzzy", n) for n in ("paper24", "paper26", "paper27")})
    ctrls.update({n: js.FuzzyPDC(K) for n, K in own_designs().items()})
    metrics, trajs = {}, {}
    for label, c in ctrls.items():
        m, tr = js.simulate(p, c, road, duration, record=True)
        metrics[label], trajs[label] = m.to_dict(), tr
    return metrics, trajs


def _series(tr, name):
    s = tr.sample
    return {"accel": s.accel, "zs": 1e3 * np.asarray(s.zs), "force": s.force,
            "voltage": np.clip(np.asarray(s.voltage), -PLANT.ulim, PLANT.ulim), "raw_voltage": s.voltage,
            "f": s.f, "h1": s.h1}[name]


def figure(path, trajs, labels, panels, title):
    """One figure: a panel per (series, y label, reference lines) for the labelled runs."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 3.8), squeeze=False)
    for ax, (name, ylabel, hlines) in zip(axes[0], panels):
        for label in labels:
            tr = trajs[label]
            if name in ("voltage", "f", "h1") and not np.any(np.asarray(tr.sample.voltage)):
                continue  # ideal-force baselines have no valve
            ax.plot(tr.t, _series(tr, name), color=color(label), lw=1,
                    label=f"{label} h1" if name == "h1" else label)
            if name == "voltage":
                ax.plot(tr.t, tr.sample.voltage, color=color(label), lw=0.6, ls=":", alpha=0.6,
                        label=f"{label} u before saturation")
            if name == "h1":
                ax.plot(tr.t, 1 - np.asarray(tr.sample.h1), color=color(label), lw=1, ls="--", label=f"{label} h2")
        for y, text in hlines:
            ax.axhline(y, color="k", ls="--", lw=0.8)
            ax.annotate(text, (0.01, y), xycoords=("axes fraction", "data"), fontsize=7, va="bottom")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{title} — {ROAD}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(out: Path, trajs: dict) -> list[Path]:
    base = ["passive", "skyhook", "paper24"]
    u = [(PLANT.ulim, "+u_lim"), (-PLANT.ulim, "−u_lim")]
    fb = [(PLANT.fmin, "f_min"), (PLANT.fmax, "f_max")]
    ts = [(PLANT.force_region, "T-S bound"), (-PLANT.force_region, "")]
    specs = [
        ("fig03_acceleration.png", base, [("accel", "sprung acceleration [m/s²]", [])], "Fig. 3"),
        ("fig04_displacement.png", base, [("zs", "sprung displacement [mm]", [])], "Fig. 4"),
        ("fig05_force.png", base, [("force", "actuator force [N]", ts)], "Fig. 5"),
        ("fig06_voltage.png", ["paper24"], [("voltage", "valve voltage [V]", u)], "Fig. 6"),
        ("fig07_nonlinearity.png", ["paper24"], [("f", "f(x5, x6) [√Pa]", fb)], "Fig. 7"),
        ("fig08_membership.png", ["paper24"], [("h1", "membership grade h1, h2 [-]", [])], "Fig. 8"),
        ("fig09_paper26.png", ["passive", "skyhook", "paper26"],
         [("zs", "sprung displacement [mm]", []), ("voltage", "valve voltage [V]", u)], "Fig. 9: ε = 0.9, ρ_p = 1e-5"),
        ("fig10_paper27.png", ["passive", "skyhook", "paper27"],
         [("zs", "sprung displacement [mm]", []), ("voltage", "valve voltage [V]", u)], "Fig. 10: ε = 0.1, ρ_p = 1e-5"),
    ]
    return [figure(out / name, trajs, labels, panels, title) for name, labels, panels, title in specs]


def claims(m: dict) -> list[dict]:
    """The paper's claims (its Section 5, Figures 3–10), each with the numbers that decide it."""
    def row(claim, holds, numbers, why=""):
        return {"claim": claim, "holds": bool(holds), "measured": numbers, "note": why}

    a = {k: m[k]["rms_accel"] for k in ("passive", "skyhook", "paper24")}
    z = {k: m[k]["rms_zs"] for k in ("skyhook", "paper24", "paper26", "paper27")}
    zp = {k: m[k]["peak_zs"] for k in ("skyhook", "paper24", "paper26", "paper27")}
    p24, p26, p27 = m["paper24"], m["paper26"], m["paper27"]
    ulim, fmin, fmax = PLANT.ulim, PLANT.fmin, PLANT.fmax
    return [
        row("(24) gives lower sprung acceleration than skyhook, skyhook lower than passive",
            a["paper24"] < a["skyhook"] < a["passive"],
            f"RMS accel paper24 {a['paper24']:.3f}, skyhook {a['skyhook']:.3f}, passive {a['passive']:.3f} m/s²"),
        row("(24) gives less sprung displacement than skyhook",
            z["paper24"] < z["skyhook"] and zp["paper24"] < zp["skyhook"],
            f"RMS z_s paper24 {1e3 * z['paper24']:.2f} vs skyhook {1e3 * z['skyhook']:.2f} mm; "
            f"peak {1e3 * zp['paper24']:.2f} vs {1e3 * zp['skyhook']:.2f} mm"),
        row("(26) gives more sprung displacement than skyhook",
            z["paper26"] > z["skyhook"],
            f"RMS z_s paper26 {1e3 * z['paper26']:.2f} vs skyhook {1e3 * z['skyhook']:.2f} mm"),
        row("(26) keeps the voltage well inside the limit",
            p26["max_voltage"] < 0.8 * ulim and p26["saturation_fraction"] == 0,
            f"max abs(u) {p26['max_voltage']:.2f} V of {ulim:g} V, saturated {100 * p26['saturation_fraction']:.1f} % of the time"),
        row("(27) performs close to skyhook (sprung displacement)",
            abs(z["paper27"] / z["skyhook"] - 1) < 0.25,
            f"RMS z_s paper27 {1e3 * z['paper27']:.2f} vs skyhook {1e3 * z['skyhook']:.2f} mm "
            f"({100 * (z['paper27'] / z['skyhook'] - 1):+.0f} %)", "'close' read as within 25 %"),
        row("(27) has a highly saturated voltage",
            p27["saturation_fraction"] > 0.1,
            f"max abs(u) {p27['max_voltage']:.2f} V, saturated {100 * p27['saturation_fraction']:.1f} % of the time",
            "" if p27["saturation_fraction"] > 0.1 else
            f"our simulation of (27) on road (25) never reaches u_lim: saturating would take "
            f"{ulim / p27['max_voltage']:.2f}x the voltage we compute; the paper's Fig. 10 shows heavy "
            f"saturation, which our model of (1)–(4) does not reproduce (model not bent to fit)"),
        row(f"with (24), f stays inside [{fmin:g}, {fmax:g}]",
            fmin <= p24["f_min"] and p24["f_max"] <= fmax,
            f"f in [{p24['f_min']:.0f}, {p24['f_max']:.0f}]"),
        row("with (24), both memberships move",
            p24["h1_max"] - p24["h1_min"] > 0.2,
            f"h1 in [{p24['h1_min']:.2f}, {p24['h1_max']:.2f}], h2 = 1 − h1"),
    ]


def write_tables(out: Path, metrics: dict, rows: list[dict]) -> list[Path]:
    csv_path, md_path = out / "metrics.csv", out / "metrics.md"
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("controller",) + TABLE_COLUMNS)
        for label, m in metrics.items():
            w.writerow((label,) + tuple(m[c] for c in TABLE_COLUMNS))
    lines = ["| controller | " + " | ".join(TABLE_COLUMNS) + " |", "|---" * (len(TABLE_COLUMNS) + 1) + "|"]
    for label, m in metrics.items():
        cells = [str(m[c]) if isinstance(m[c], bool) else ("—" if m[c] is None else f"{m[c]:.4g}") for c in TABLE_COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    md_path.write_text("\n".join(lines) + "\n")
    claims_md = out / "claims.md"
    text = ["| claim (paper, Section 5) | holds | measured | note |", "|---|---|---|---|"]
    text += [f"| {r['claim']} | {'yes' if r['holds'] else '**no**'} | {r['measured']} | {r['note']} |" for r in rows]
    claims_md.write_text("\n".join(text) + "\n")
    (out / "claims.json").write_text(json.dumps(rows, indent=2))
    return [csv_path, md_path, claims_md, out / "claims.json"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="horizon [s] (default 5, as the paper)")
    ap.add_argument("--out", default="results/paper")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics, trajs = simulate_all(args.duration)
    files = write_figures(out, trajs)
    rows = claims(metrics)
    files += write_tables(out, metrics, rows)
    print((out / "metrics.md").read_text())
    print((out / "claims.md").read_text())
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
