"""After a search: every non-dominated design re-simulated on the held-out validation set,
the train-against-validation table, the rule that picks ``best.json``, and the front figure.

The rule for ``best.json`` (documented in README): among the non-dominated designs of the
training ranking, keep those that meet every envelope constraint on every validation scenario;
of these, take the one with the lowest mean validation value of the first objective (W_k RMS
for the comfort ranking, RMS acceleration for the mission's), ties broken by the second.  If
no non-dominated design meets the envelope on validation, there is no best design, and the
run says which constraint failed on which scenario.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .baselines import baseline_summaries, gains_summaries
from .evaluate import OBJECTIVE_SETS, EvalSetup

#: Columns of the train/validation table: (label, summary key).
TABLE = (("W_k RMS", "wk_rms_accel"), ("RMS accel", "rms_accel"), ("tyre ratio", "rms_tyre_ratio"),
         ("worst sat", "worst_saturation"), ("worst cert viol", "worst_cert_violation"),
         ("max |F_a|", "max_force"), ("max travel", "max_deflection"))


def validate_front(pareto: list[dict], train: EvalSetup, valid: EvalSetup) -> list[dict]:
    """One row per non-dominated design: {design, train: summary, validation: summary}."""
    if not pareto:
        return []
    K = np.stack([r["K"] for r in pareto])
    eps = np.array([r["eps"] for r in pareto])
    tr, va = gains_summaries(K, eps, train), gains_summaries(K, eps, valid)
    return [{"design": r, "train": t, "validation": v} for r, t, v in zip(pareto, tr, va)]


def baselines(train: EvalSetup, valid: EvalSetup | None) -> dict[str, dict]:
    """{name: {"train": summary, "validation": summary | None}} for passive, skyhook, paper24."""
    tr = baseline_summaries(train)
    va = baseline_summaries(valid) if valid is not None else {}
    return {k: {"train": tr[k], "validation": va.get(k)} for k in tr}


def choose_best(rows: list[dict], objectives: str) -> tuple[dict | None, str]:
    """(row, why) by the module's rule; (None, why not) when nothing qualifies."""
    a, b = OBJECTIVE_SETS[objectives]
    ok = [r for r in rows if r["validation"]["envelope_met"]]
    if ok:
        best = min(ok, key=lambda r: (r["validation"][a], r["validation"][b]))
        return best, (f"lowest mean validation {a} among the {len(ok)} of {len(rows)} non-dominated "
                      "designs that meet the envelope on every validation scenario")
    if not rows:
        return None, "no design was ranked on the training set"
    fails = {}
    for r in rows:
        for name, s in r["validation"]["scenarios"].items():
            for f in s["fails"]:
                fails[(f, name)] = fails.get((f, name), 0) + 1
    worst = sorted(fails.items(), key=lambda kv: -kv[1])[:4]
    return None, ("no non-dominated design meets the envelope on every validation scenario; binding: "
                  + "; ".join(f"{f} on {s} ({n} of {len(rows)} designs)" for (f, s), n in worst))


def design_label(r: dict) -> str:
    return f"eps={r['eps']:.3f} rho={r['rho']:.2e} delta={r['delta']:.2f}"


def table_rows(rows: list[dict], base: dict[str, dict]) -> list[dict]:
    """Flat rows: controller, set, and the TABLE columns (train and validation side by side)."""
    out = []
    for name, b in base.items():
        for which in ("train", "validation"):
            if b[which] is not None:
                out.append({"controller": name, "set": which, "gamma": math.nan,
                            **{k: b[which][k] for _, k in TABLE}, "envelope_met": b[which]["envelope_met"]})
    for i, r in enumerate(rows):
        for which in ("train", "validation"):
            out.append({"controller": f"#{i + 1} {design_label(r['design'])}", "set": which,
                        "gamma": r["design"]["gamma"], **{k: r[which][k] for _, k in TABLE},
                        "envelope_met": r[which]["envelope_met"]})
    return out


def markdown(flat: list[dict]) -> str:
    """Train and validation side by side: one line per controller."""
    by = {}
    for row in flat:
        by.setdefault(row["controller"], {})[row["set"]] = row
    head = ["controller", "γ"] + [f"{lab} train / valid." for lab, _ in TABLE] + ["envelope train / valid."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, sets in by.items():
        t, v = sets.get("train"), sets.get("validation")
        g = t["gamma"] if t else math.nan
        cells = [name, "" if not math.isfinite(g) else f"{g:.3f}"]
        for _, k in TABLE:
            cells.append(" / ".join("-" if s is None else f"{s[k]:.4g}" for s in (t, v)))
        cells.append(" / ".join("-" if s is None else ("yes" if s["envelope_met"] else "no") for s in (t, v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def scenario_markdown(best: dict | None, base: dict[str, dict], which: str = "validation") -> str:
    """Per-scenario W_k RMS of the baselines and the chosen design, with the constraint verdicts."""
    cols = list(base) + (["best"] if best else [])
    summ = {k: base[k][which] for k in base}
    if best:
        summ["best"] = best[which]
    names = list(next(iter(summ.values()))["scenarios"])
    head = ["scenario"] + [f"W_k {c}" for c in cols] + (["best sat", "best cert viol", "best fails"] if best else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        cells = [n] + [f"{summ[c]['scenarios'][n]['wk_rms_accel']:.4g}" for c in cols]
        if best:
            s = summ["best"]["scenarios"][n]
            cells += [f"{s['saturation_fraction']:.4f}", f"{s['cert_violation']:.4f}", ", ".join(s["fails"]) or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_front(records: list[dict], rows: list[dict], base: dict[str, dict], objectives: str,
               path: str | Path) -> Path:
    """The Pareto front (first objective against the second, training set), coloured by γ,
    validation values of the same designs as open markers, baselines marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxsusp.io import save_figure

    a, b = OBJECTIVE_SETS[objectives]
    ranked = [r for r in records if r["status"] == "ok"]
    fig, ax = plt.subplots(figsize=(7.5, 5.2), constrained_layout=True)
    ax.scatter([r[a] for r in ranked], [r[b] for r in ranked], s=10, c="0.75", label=f"ranked designs ({len(ranked)})")
    if rows:
        g = [r["design"]["gamma"] for r in rows]
        sc = ax.scatter([r["train"][a] for r in rows], [r["train"][b] for r in rows], c=g, cmap="viridis",
                        s=40, edgecolors="k", label=f"non-dominated, train ({len(rows)})", zorder=3)
        ax.scatter([r["validation"][a] for r in rows], [r["validation"][b] for r in rows], s=40, marker="D",
                   facecolors="none", edgecolors=sc.cmap(sc.norm(np.asarray(g))), label="same designs, validation",
                   zorder=3)
        fig.colorbar(sc, ax=ax, label="certified γ")
    for name, s in base.items():
        for which, mk in (("train", "*"), ("validation", "P")):
            if s[which] is not None:
                ax.plot(s[which][a], s[which][b], mk, color="C3", ms=11, mec="k")
                ax.annotate(f"{name} ({which[:5]})", (s[which][a], s[which][b]), xytext=(4, 4),
                            textcoords="offset points", fontsize=7)
    ax.set_xlabel({"wk_rms_accel": "ISO 2631-1 W_k RMS acceleration [m/s²]",
                   "rms_accel": "RMS sprung acceleration [m/s²]"}[a] + " (mean over scenarios)")
    ax.set_ylabel({"rms_tyre_ratio": "RMS dynamic tyre load / static load",
                   "saturation_fraction": "saturation fraction"}[b] + " (mean)")
    ax.legend(fontsize=7)
    ax.set_title("comfort against road holding" if objectives == "comfort" else "RMS acceleration against saturation")
    return save_figure(fig, path)
