"""``jaxsusp report RUN_DIR``: one self-contained HTML page for a search, grid or tune run.

The page holds, figures embedded as base64 PNG: the ranked table, the Pareto front, the
design-space heat map, train against validation, the chosen design's time histories on road
(25) and its transmissibility beside passive, skyhook and paper24, and its certificate with
the certificate's scope (what it guarantees; what is only measured per run).  A section that a
kind of run does not produce says so instead of being left out, so every page has the same
outline.  The chosen design is ``best.json`` (search), the best cell meeting the envelope
(grid) or ``gains.json`` (tune).
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import json
import math
import tempfile
from pathlib import Path

import numpy as np

from jaxsusp.errors import InputError

#: Section ids and titles, in page order (the tests check that each is present).
SECTIONS = (("summary", "Run"), ("ranked", "Ranked designs"), ("pareto", "Pareto front"),
            ("heatmap", "Design space"), ("validation", "Train against validation"),
            ("time-histories", "Time histories on road (25)"), ("transmissibility", "Transmissibility"),
            ("certificate", "Certificate and its scope"))
TOP = 20  #: rows of the ranked table
RANK_COLUMNS = ("eps", "rho", "delta", "gamma", "wk_rms_accel", "rms_tyre_ratio", "rms_accel",
                "worst_saturation", "worst_cert_violation", "max_force", "max_deflection", "status")


def register(sub) -> None:
    p = sub.add_parser("report", help="one self-contained HTML page for a search, grid or tune run")
    p.add_argument("run_dir", metavar="RUN_DIR", help="folder written by jaxsusp search, grid or tune")
    p.add_argument("--out", metavar="FILE.html", help="page to write (default RUN_DIR/report.html)")
    p.add_argument("--no-sine", action="store_true", help="transmissibility without the stepped-sine measurement")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run_kind(run_dir: Path) -> str:
    """search | grid | tune, from the files in ``run_dir``; :class:`InputError` if none fits."""
    if not run_dir.is_dir():
        raise InputError(f"RUN_DIR {run_dir}: no such directory")
    if (run_dir / "designs.csv").is_file() or (run_dir / "checkpoint.json").is_file():
        return "search"
    if (run_dir / "grid.csv").is_file():
        return "grid"
    if (run_dir / "history.csv").is_file() or (run_dir / "tune_checkpoint.json").is_file():
        return "tune"
    raise InputError(f"RUN_DIR {run_dir}: holds no search (designs.csv), grid (grid.csv) or tune (history.csv) run")


# --- reading the run ------------------------------------------------------------------------

def _csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _json(path: Path):
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot be read as JSON ({e})") from None


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _gains_of(row: dict) -> np.ndarray | None:
    try:
        return np.array([[float(row[f"K{i}_{j}"]) for j in range(1, 7)] for i in (1, 2)])
    except (KeyError, TypeError, ValueError):
        return None


def chosen_design(run_dir: Path, kind: str) -> dict | None:
    """{label, K (2, 6), eps, rho, source} of the run's chosen design, or None (and why)."""
    from jaxsusp.controllers import load_gains

    if kind in ("search", "tune"):
        name = "best.json" if kind == "search" else "gains.json"
        data = _json(run_dir / name)
        if data is None:
            return None
        return {"label": "search" if kind == "search" else "tuned", "K": load_gains(str(run_dir / name)),
                "eps": float(data["eps"]), "rho": float(data["rho"]), "gamma": data.get("gamma"), "source": name}
    ok = [r for r in _csv(run_dir / "grid.csv") if r.get("status") == "ok" and _gains_of(r) is not None]
    if not ok:
        return None
    best = min(ok, key=lambda r: _num(r.get("wk_rms_accel")))
    return {"label": "design", "K": _gains_of(best), "eps": _num(best["eps"]), "rho": _num(best["rho"]),
            "gamma": _num(best.get("gamma")),
            "source": "grid.csv: lowest mean W_k RMS among the cells that meet the envelope"}


# --- HTML pieces ----------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return "-" if v is None else ("yes" if v else "no")
    if isinstance(v, (int, float, np.floating)):
        x = float(v)
        return "-" if not math.isfinite(x) else f"{x:.4g}"
    x = _num(v)  # CSV cells are text: numbers among them are formatted like numbers
    return f"{x:.4g}" if math.isfinite(x) else html.escape(str(v))


def table(tid: str, header: list[str], rows: list[list]) -> str:
    """An HTML table with id ``tid``; cells formatted to 4 significant digits."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table id="{tid}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def figure(fid: str, png: bytes, caption: str) -> str:
    """An embedded PNG figure with id ``fid``."""
    src = base64.b64encode(png).decode()
    return (f'<figure id="{fid}"><img alt="{html.escape(caption)}" src="data:image/png;base64,{src}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def note(text: str) -> str:
    return f'<p class="note">{html.escape(text)}</p>'


def _png_of(draw) -> bytes:
    """Bytes of the PNG that ``draw(path)`` writes (the project's figure functions take paths)."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "figure.png"
        draw(path)
        return path.read_bytes()


# --- sections -------------------------------------------------------------------------------

def summary_section(run_dir: Path, kind: str, chosen: dict | None) -> str:
    meta = _json(run_dir / "metadata.json") or {}
    rows = [["kind", kind], ["folder", str(run_dir)], ["files", ", ".join(sorted(p.name for p in run_dir.iterdir()
                                                                              if p.is_file()))]]
    for key in ("seed", "started", "evaluations", "generations_done", "seconds_this_call", "argv"):
        if key in meta:
            rows.append([key, " ".join(meta[key]) if key == "argv" else meta[key]])
    if "versions" in meta:
        rows.append(["versions", ", ".join(f"{k} {v}" for k, v in meta["versions"].items() if v)])
    rows.append(["chosen design", "none" if chosen is None else
                 f"{chosen['source']}: eps={chosen['eps']:.4g}, rho={chosen['rho']:.3g}"])
    return table("run-table", ["", ""], rows)


def ranked_section(run_dir: Path, kind: str) -> str:
    if kind == "tune":
        rows = _csv(run_dir / "history.csv")
        cols = ["step", "loss", "gamma", "certified", "substeps"]
        body = table("ranked-table", cols, [[r.get(c, "") for c in cols] for r in rows])
        return note("A tuning run ranks nothing: its steps, in order.") + body
    rows = _csv(run_dir / ("designs.csv" if kind == "search" else "grid.csv"))
    ok = [r for r in rows if r.get("status") == "ok"]
    key = (lambda r: (_num(r.get("rank")), _num(r.get("wk_rms_accel")))) if kind == "search" else \
        (lambda r: _num(r.get("wk_rms_accel")))
    ok.sort(key=key)
    cols = (["rank"] if kind == "search" else []) + [c for c in RANK_COLUMNS if not rows or c in rows[0]]
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.get("status", "")] = counts.get(r.get("status", ""), 0) + 1
    text = (f"{len(rows)} designs evaluated: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
            + f". The {min(TOP, len(ok))} best that meet the envelope on every scenario, by "
            + ("NSGA-II rank, then mean W_k RMS." if kind == "search" else "mean W_k RMS."))
    return note(text) + table("ranked-table", cols, [[r.get(c, "") for c in cols] for r in ok[:TOP]])


def pareto_section(run_dir: Path, kind: str) -> str:
    if kind == "search" and (run_dir / "pareto.png").is_file():
        return figure("pareto-figure", (run_dir / "pareto.png").read_bytes(),
                      "comfort against road holding on the training set; open markers: the same designs on validation")
    if kind == "tune" and (run_dir / "loss.png").is_file():
        return (note("A tuning run has no front; its loss and per-scenario ride objective:")
                + figure("pareto-figure", (run_dir / "loss.png").read_bytes(), "tuning loss and certified γ per step"))
    return note(f"No Pareto front: a {kind} run does not produce one.")


def design_space_png(rows: list[dict]) -> bytes:
    """Every evaluated design of a search over ε × ρ_p, coloured by mean W_k RMS where ranked."""
    from jaxsusp.plotting import plt

    fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
    ok = [r for r in rows if r.get("status") == "ok"]
    other = [r for r in rows if r.get("status") != "ok"]
    if other:
        ax.scatter([_num(r["eps"]) for r in other], [_num(r["rho"]) for r in other], marker="x", c="0.6",
                   label=f"not ranked ({len(other)})")
    if ok:
        sc = ax.scatter([_num(r["eps"]) for r in ok], [_num(r["rho"]) for r in ok],
                        c=[_num(r["wk_rms_accel"]) for r in ok], cmap="viridis", edgecolors="k", label=f"ranked ({len(ok)})")
        fig.colorbar(sc, ax=ax, label="mean W_k RMS [m/s²]")
    ax.set(xscale="linear", yscale="log", xlabel="ε", ylabel="ρ_p", title="designs evaluated by the search")
    ax.legend(fontsize=8)
    from jaxsusp.io import save_figure

    return _png_of(lambda path: save_figure(fig, path))


def heatmap_section(run_dir: Path, kind: str) -> str:
    if kind == "grid" and (run_dir / "grid.png").is_file():
        extra = note("The same grid as a labelled array: grid.nc (xarray, dimensions eps and rho_p).") \
            if (run_dir / "grid.nc").is_file() else ""
        return figure("heatmap-figure", (run_dir / "grid.png").read_bytes(), "design space over ε × ρ_p") + extra
    if kind == "search":
        rows = _csv(run_dir / "designs.csv")
        if rows:
            return figure("heatmap-figure", design_space_png(rows), "every design the search evaluated, over ε × ρ_p")
    return note(f"No design-space map: a {kind} run evaluates one (ε, ρ_p) only.")


def validation_section(run_dir: Path, kind: str) -> str:
    from .validation import TABLE

    if kind == "search":
        data = _json(run_dir / "validation.json")
        if not data:
            return note("No validation set was run (validation.json absent).")
        header = ["controller", "γ"] + [f"{lab} train" for lab, _ in TABLE] + [f"{lab} valid." for lab, _ in TABLE] \
            + ["envelope train", "envelope valid."]
        rows = []
        for name, b in data["baselines"].items():
            t, v = b["train"], b.get("validation") or {}
            rows.append([name, None] + [t.get(k) for _, k in TABLE] + [v.get(k) for _, k in TABLE]
                        + [t.get("envelope_met"), v.get("envelope_met")])
        for i, r in enumerate(data["rows"]):
            d, t, v = r["design"], r["train"], r["validation"]
            rows.append([f"#{i + 1} eps={d['eps']:.3f} rho={d['rho']:.2e}", d.get("gamma")]
                        + [t.get(k) for _, k in TABLE] + [v.get(k) for _, k in TABLE]
                        + [t.get("envelope_met"), v.get("envelope_met")])
        return note(f"best.json: {data.get('rule', '')}") + table("validation-table", header, rows)
    rows = _csv(run_dir / "validation.csv")
    if kind == "tune" and rows:
        cols = list(rows[0])
        return note("Before and after tuning, per scenario of the training and validation sets.") + \
            table("validation-table", cols, [[r[c] for c in cols] for r in rows])
    return note(f"No train/validation comparison: a {kind} run ranks on one scenario set.")


def _controllers(chosen: dict | None) -> dict:
    import jax.numpy as jnp

    import jaxsusp as js

    ctrls = {"passive": js.Passive(), "skyhook": js.Skyhook(), "paper24": js.make_controller("fuzzy", "paper24")}
    if chosen is not None:
        ctrls[chosen["label"]] = js.FuzzyPDC(jnp.asarray(chosen["K"]), chosen["eps"])
    return ctrls


def time_history_section(chosen: dict | None, ctrls: dict) -> tuple[str, dict]:
    """The figure, and the chosen design's metrics on road (25) (for the certificate's section)."""
    import jaxsusp as js
    from jaxsusp.plotting import plot_time_histories

    p, road = js.plant_params(), js.paper_road()
    runs, metrics = {}, {}
    for label, c in ctrls.items():
        m, runs[label] = js.simulate(p, c, road, 5.0, record=True)
        metrics[label] = m.to_dict()
    png = _png_of(lambda path: plot_time_histories(runs, p, path, title="road (25), 5 s"))
    cols = ("rms_accel", "wk_rms_accel", "max_deflection", "rms_tyre_ratio", "max_force", "max_voltage",
            "saturation_fraction", "cert_violation", "valid")
    tab = table("time-history-table", ["controller", *cols], [[k, *(m[c] for c in cols)] for k, m in metrics.items()])
    return figure("time-histories-figure", png, "the chosen design beside passive, skyhook and paper24") + tab, metrics


def transmissibility_section(chosen: dict | None, ctrls: dict, sine: bool) -> str:
    import jaxsusp as js
    from jaxsusp.bode_plot import plot_bode
    from jaxsusp.commands.bode import mode_marks, transmissibility
    from jaxsusp.sine_response import sine_response

    p = js.plant_params()
    f = np.geomspace(0.1, 50.0, 200)
    res = transmissibility(p, ctrls, f)
    measured = {}
    if sine and chosen is not None:
        measured[chosen["label"]] = sine_response(p, ctrls[chosen["label"]], np.geomspace(0.5, 20.0, 12), [0.001, 0.025])
    png = _png_of(lambda path: plot_bode(f, res["magnitude"], path, measured, mode_marks(p),
                                         title="gains from road displacement"))
    rows = []
    for label, modes in res["modes"].items():
        for m in modes:
            if m["kind"] != "actuator":
                rows.append([label, m["kind"], m["natural_hz"], m["damped_hz"], m["decay_rate"], m["damping"]])
    tab = table("modes-table", ["controller", "mode", "natural [Hz]", "damped [Hz]", "decay rate [1/s]", "damping"], rows)
    return figure("transmissibility-figure", png, "linearised at x = 0 (lines) and stepped sines of the chosen "
                  "design at 1 and 25 mm (markers; open: the run left the model)") + tab


def certificate_section(chosen: dict | None, metrics: dict, run_dir: Path, kind: str) -> str:
    if chosen is None:
        return note("No chosen design, so no certificate to show.")
    from jaxsusp.synthesis import certify

    c = certify(chosen["K"][0], chosen["K"][1], chosen["eps"], chosen["rho"])
    recorded = chosen.get("gamma")
    if c.feasible and recorded is not None and c.gamma > recorded:
        # The design's own certificate is feasible for certify's problem, so Clarabel stopped
        # short (seen: 12.298 against a JAX design's 12.245); the JAX backend is asked too.
        alt = certify(chosen["K"][0], chosen["K"][1], chosen["eps"], chosen["rho"], backend="jax")
        c = alt if alt.feasible and alt.gamma < c.gamma else c
    d = c.as_dict()
    rows = [["certified (eigenvalues of the assembled LMIs checked)", c.feasible],
            ["certified by", d.get("solver")], ["ε", chosen["eps"]],
            ["ρ_p", chosen["rho"]],
            ["γ: smallest L2 gain (w to sprung acceleration) the LMIs certify for these gains",
             d.get("gamma") if c.feasible else None]]
    if not c.feasible:  # say why, rather than show an unverified γ
        rows.append(["certify status", f"{d.get('status')}: {d.get('reason') or 'no verified certificate'}"])
    rows += [[f"γ recorded in {chosen['source'].split(':')[0]} (the synthesis' own bound)", chosen.get("gamma")],
             ["guaranteed road energy ρ_p/γ² [m²/s]", d.get("guaranteed_road_energy")],
             ["ρ_p·Q₅₅ [N²] (force bound on the ellipsoid, squared)", d.get("ellipsoid_q55")],
             ["ellipsoid inside the ±800 N T-S region", d.get("ellipsoid_in_ts_region")]]
    m = metrics.get(chosen["label"], {})
    measured = [["road (25), 5 s: road energy ‖ż_r‖₂² [m²/s]", m.get("road_energy")],
                ["road (25): share outside the premises (|F_a| > 800 N or |u| > u_lim/ε)", m.get("cert_violation")],
                ["road (25): saturation fraction", m.get("saturation_fraction")]]
    data = _json(run_dir / "validation.json") if kind == "search" else None
    if data and data.get("rows"):
        row = min(data["rows"], key=lambda r: abs(r["design"]["eps"] - chosen["eps"])
                  + abs(math.log10(r["design"]["rho"] / chosen["rho"])))  # best.json's row
        measured.append(["validation set: worst share outside the premises",
                         row["validation"].get("worst_cert_violation")])
        measured.append(["validation set: worst saturation fraction", row["validation"].get("worst_saturation")])
    energy = d.get("guaranteed_road_energy")
    scope = ("Guaranteed, from x(0) = 0: while the road energy ‖ż_r‖₂² stays below ρ_p/γ²"
             + (f" = {energy:.3g} m²/s" if energy else "")
             + ", the state stays in the ellipsoid xᵀQ⁻¹x ≤ ρ_p, so |u| ≤ u_lim/ε and the saturated loop keeps"
             " the L2 gain γ. Real roads carry far more energy than that, so on them the premises (|F_a| within the"
             " T-S region, |u| within the sector) are only measured, run by run: the second table.")
    return (table("certificate-table", ["", ""], rows) + note(scope)
            + table("measured-scope-table", ["measured per run", ""], measured))


CSS = ("body{font-family:sans-serif;max-width:1300px;margin:auto;padding:1em}table{border-collapse:collapse;"
       "font-size:12px;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
       "th{background:#eee}img{max-width:100%}.note{color:#333;font-size:13px}")


def build_report(run_dir: str | Path, sine: bool = True) -> tuple[str, list[str]]:
    """(page HTML, section ids) of the run in ``run_dir``."""
    run_dir = Path(run_dir)
    kind = run_kind(run_dir)
    chosen = chosen_design(run_dir, kind)
    ctrls = _controllers(chosen)
    th, metrics = time_history_section(chosen, ctrls)
    body = {"summary": summary_section(run_dir, kind, chosen), "ranked": ranked_section(run_dir, kind),
            "pareto": pareto_section(run_dir, kind), "heatmap": heatmap_section(run_dir, kind),
            "validation": validation_section(run_dir, kind), "time-histories": th,
            "transmissibility": transmissibility_section(chosen, ctrls, sine),
            "certificate": certificate_section(chosen, metrics, run_dir, kind)}
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>jaxsusp {kind} run: {html.escape(run_dir.name)}"
             f"</title><style>{CSS}</style></head><body><h1>jaxsusp {kind} run {html.escape(str(run_dir))}</h1>"]
    parts += [f'<section id="{sid}"><h2>{html.escape(title)}</h2>{body[sid]}</section>' for sid, title in SECTIONS]
    parts.append("</body></html>")
    return "\n".join(parts), [sid for sid, _ in SECTIONS]


def run(args: argparse.Namespace) -> int:
    from jaxsusp.cli import emit
    from jaxsusp.io import write_atomic

    run_dir = Path(args.run_dir)
    out = Path(args.out) if args.out else run_dir / "report.html"
    if out.suffix.lower() != ".html":
        raise InputError(f"--out {out}: the file name must end in .html")
    run_kind(run_dir)  # bad input before any work
    from jaxsusp.io import prepare_out_dir

    prepare_out_dir(out.parent, what=f"--out {out}: folder")
    page, sections = build_report(run_dir, sine=not args.no_sine)
    write_atomic(out, page)
    result = {"report": str(out), "bytes": len(page.encode()), "sections": sections}
    emit(result, args.json, f"report: {out} ({len(page.encode()) / 1024:.0f} kB; sections: {', '.join(sections)})")
    return 0
