"""What binds: the best comfort a run found under each envelope constraint alone and under all.

A search ranks certified designs under hard constraints.  When its best design is not much
better than a baseline, the question is which constraint stops it.  :func:`frontier` answers
from the records a run already holds (every evaluation, training set): for each constraint
alone, for none and for all together, the lowest value of the first objective among the
certified designs with finite metrics that meet that subset, and, for the designs better than
the best one meeting everything, the constraints they fail and on which scenario.

It measures the designs the search visited, nothing more: a frontier of the certified family
as sampled, not a bound on what any controller could do.
"""

from __future__ import annotations

import math

#: Statuses whose metrics are finite: ranked, constrained, and invalid runs that are only a
#: tyre lift-off (search.evaluate marks those ``finite``).
_FINITE = ("ok", "constrained")


def _finite(r: dict) -> bool:
    return r.get("status") in _FINITE or bool(r.get("finite"))


def _meets(r: dict, names: list[str]) -> bool:
    return all(r.get(f"g_{n.replace(' ', '_')}", math.inf) <= 0.0 for n in names)


def frontier(records: list[dict], names: list[str], objective: str = "wk_rms_accel") -> dict:
    """{"rows": [{"constraints", "designs", "best", "record"}], "binding": [(what, count)]}.

    ``names``: the envelope's constraint names (``Envelope.names()``); each record carries
    ``g_<name>`` (its worst margin over the scenarios, ≤ 0 met) and ``at_<name>`` (where).
    A tyre lift-off also makes a run invalid; such runs are counted with their margins.
    """
    pool = [r for r in records if _finite(r) and math.isfinite(r.get(objective, math.nan))]
    subsets = [("none", [])] + [(n, [n]) for n in names] + ([("all", list(names))] if len(names) > 1 else [])
    rows = []
    for label, sub in subsets:
        ok = [r for r in pool if _meets(r, sub)]
        best = min(ok, key=lambda r: r[objective], default=None)
        rows.append({"constraints": label, "designs": len(ok),
                     "best": None if best is None else float(best[objective]), "record": best})
    floor = rows[-1]["best"] if rows and rows[-1]["best"] is not None else math.inf
    counts: dict[str, int] = {}
    for r in pool:
        if r[objective] < floor:
            for n in names:
                if r.get(f"g_{n.replace(' ', '_')}", math.inf) > 0.0:
                    key = f"{n} on {r.get('at_' + n.replace(' ', '_'), '?')}"
                    counts[key] = counts.get(key, 0) + 1
    binding = sorted(counts.items(), key=lambda kv: -kv[1])
    return {"rows": rows, "binding": binding,
            "better_than_feasible": sum(1 for r in pool if r[objective] < floor)}


def frontier_markdown(front: dict, reference: float | None = None, label: str = "paper24",
                      objective: str = "W_k RMS") -> str:
    """The frontier as a markdown table, relative to ``reference`` (a baseline's value)."""
    lines = [f"| constraints met | designs | best mean {objective} (train) |"
             + (f" vs {label} |" if reference else ""),
             "|---|---|---|" + ("---|" if reference else "")]
    for row in front["rows"]:
        b = row["best"]
        cells = [row["constraints"], str(row["designs"]), "-" if b is None else f"{b:.4g}"]
        if reference:
            cells.append("-" if b is None else f"{100 * (b / reference - 1):+.1f} %")
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    n = front["better_than_feasible"]
    if n:
        text += (f"\n{n} certified designs rode better than the best one meeting every constraint; "
                 "they fail: " + "; ".join(f"{k} ({v})" for k, v in front["binding"][:6]) + "\n")
    return text


def frontier_json(front: dict, keys=("eps", "rho", "delta", "gamma")) -> dict:
    """JSON-ready: the rows with the best design's (ε, ρ_p, δ, γ) instead of the whole record."""
    rows = [{k: v for k, v in row.items() if k != "record"}
            | {"design": None if row["record"] is None else
               {k: float(row["record"][k]) for k in keys if k in row["record"]}}
            for row in front["rows"]]
    return {"rows": rows, "binding": [{"failed": k, "designs": v} for k, v in front["binding"]],
            "better_than_feasible": front["better_than_feasible"]}
