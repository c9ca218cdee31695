"""Does bounding the tyre load in the LMIs move the comfort frontier of a search?

A search's "What binds" table (``validation.md``) says which envelope constraint caps the
training comfort of the certified (ε, ρ_p, δ) log-det family.  This script widens the family
along the road-holding axis and measures again: at N certified designs of a search run that
ride better on its training set than its best design inside the envelope, stage 2 adds a second (19) on
the same Q with the dynamic tyre load over the static load, k_t·x2/((m_s + m_u)·g), as the
performance output and its L2 gain γ_t² capped:

1. γ_t,min: min γ_t² under stage 1's constraints and γ ≤ (1 + δ)·γ* (the design's own δ);
2. for each factor c: max log det Q with γ_t ≤ c·γ_t,min.

The N designs are those of the run that ride better than its best design inside the envelope,
evenly spaced in comfort.  Every design goes through the engine's independent verification; each is simulated on the
run's training set and judged by the search's own envelope test.  Prints and writes
``OUT.md`` and ``OUT.json`` (default ``results/frontier_tyre_cap``): the best training comfort
under each constraint alone and under all, per factor, beside the run's log-det designs.

    .venv/bin/python experiments/frontier_tyre_cap.py [--run results/search] [--n 6]
        [--factors 1.05 1.5 3 10] [--quick]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import cvxpy as cp
import numpy as np

import jaxsusp

jaxsusp.configure()  # float64 and one XLA host device per core, before any array
from jaxsusp import synthesis  # noqa: E402
from jaxsusp.envelope import Envelope, envelope_margins  # noqa: E402
from jaxsusp.io import write_atomic, write_json  # noqa: E402
from jaxsusp.lmi import blkdiag, phi19_expr  # noqa: E402
from jaxsusp.params import plant_params, static_tyre_load  # noqa: E402
from jaxsusp.scenarios import load_scenarios, simulate_scenarios  # noqa: E402
from jaxsusp.tune_checkpoint import scenario_set_from_data  # noqa: E402
from search.frontier import frontier  # noqa: E402

CERTIFIED = ("ok", "constrained", "invalid")  #: record statuses with verified gains


def tyre_blocks(E, g_t):
    """(19) at both vertices with the tyre-load ratio as output and γ_t² = ``g_t``."""
    p = E.plant
    C = np.zeros((1, 6))
    C[0, 1] = float(p.kt) / float(static_tyre_load(p))
    C = C * E.sc.T[None, :]  # the engine's scaled coordinates
    mu = cp.Variable(nonneg=True)
    W = blkdiag(E.Wt, np.eye(3))
    return [phi19_expr(A, E.sc.B1, E.sc.B2, C, E.Q, Y, E.par.a * Y, mu, g_t, E.par.b) << -E.eta * W
            for A, Y in zip(E.sc.A, E.Y)]


def register(factor_of: dict) -> None:
    """The two stage-2 criteria of this experiment, in the synthesis's criteria registry."""
    def tyre_min(E):
        g = cp.Variable(nonneg=True)
        factor_of["g"] = g
        return cp.Minimize(g), tyre_blocks(E, g)

    cap = factor_of["cap"] = cp.Parameter(nonneg=True, value=1.0)  # set before each solve

    def tyre_cap(E):
        return cp.Maximize(cp.log_det(E.Q)), tyre_blocks(E, cap)

    synthesis.CRITERIA.update(tyre_min=tyre_min, tyre_cap=tyre_cap)


def run_designs(path: Path, n: int) -> list[dict]:
    """``n`` of the run's certified designs that ride better on its training set than its best
    design inside the envelope (the designs the envelope turned down), evenly spaced in that
    comfort ranking."""
    with open(path / "designs.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] in CERTIFIED and r["wk_rms_accel"] not in ("", "nan")]
    rows.sort(key=lambda r: float(r["wk_rms_accel"]))
    best_ok = min((float(r["wk_rms_accel"]) for r in rows if r["status"] == "ok"), default=np.inf)
    better = [r for r in rows if float(r["wk_rms_accel"]) < best_ok]
    idx = np.unique(np.linspace(0, len(better) - 1, min(n, len(better))).round().astype(int))
    return [better[i] for i in idx] if better else []


def records(wk: np.ndarray, g: np.ndarray, names: list[str], sset) -> list[dict]:
    """One record per design in :func:`search.frontier.frontier`'s form: the mean W_k, and per
    constraint the worst margin over the scenarios (``g_<name>``) and where (``at_<name>``)."""
    out = []
    for j in range(len(wk)):
        r = {"wk_rms_accel": float(wk[j]), "finite": bool(np.all(np.isfinite(g[:, :, j])))}
        for c, name in enumerate(names):
            key = name.replace(" ", "_")
            s = int(np.nanargmax(g[c, :, j])) if np.any(np.isfinite(g[c, :, j])) else 0
            r[f"g_{key}"], r[f"at_{key}"] = float(g[c, s, j]), sset.names[s]
        out.append(r)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/search", help="a search run directory (designs.csv, metadata.json)")
    ap.add_argument("--n", type=int, default=6, help="designs, the best by training comfort")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.05, 1.5, 3.0, 10.0])
    ap.add_argument("--quick", action="store_true", help="2 designs, factors 1.5 and 3")
    ap.add_argument("--out", default="results/frontier_tyre_cap")
    args = ap.parse_args()
    n, factors = (2, [1.5, 3.0]) if args.quick else (args.n, args.factors)
    run = Path(args.run)
    meta = json.loads((run / "metadata.json").read_text())
    sset = scenario_set_from_data(meta["scenarios"]) if "scenarios" in meta else load_scenarios("train")
    env = Envelope(**meta["config"]["envelope"]) if "config" in meta else Envelope()
    names = env.names()
    refs: dict = {}
    register(refs)
    p = plant_params()
    problem = synthesis.DesignProblem(p)
    K, eps, labels = [], [], []
    for r in run_designs(run, n):
        e, rho, delta = float(r["eps"]), float(r["rho"]), float(r["delta"])
        base = problem.design(e, rho, delta=delta)  # the run's own design, re-made
        if base.K is None:
            continue
        K.append(base.K), eps.append(e), labels.append((0.0, e, rho, delta, None))
        lo = problem.design(e, rho, criterion="tyre_min", delta=delta)
        if lo.K is None or lo.criterion != "tyre_min" or refs["g"].value is None:
            continue
        g_min = float(refs["g"].value)
        for c in factors:
            refs["cap"].value = c * g_min
            d = problem.design(e, rho, criterion="tyre_cap", delta=delta)
            if d.K is not None and d.criterion == "tyre_cap":  # a failed stage 2 keeps stage 1 (min_gamma)
                K.append(d.K), eps.append(e), labels.append((c, e, rho, delta, g_min))
    m = simulate_scenarios(sset, np.stack(K), eps=np.array(eps), stiff="implicit")
    g = envelope_margins(m, sset, env)
    wk = np.mean(np.asarray(m.wk_rms_accel), axis=0)
    families = sorted({lab[0] for lab in labels})  # 0: the run's log-det designs; c: γ_t ≤ c·γ_t,min
    recs = records(wk, g, names, sset)
    table = {f: {row["constraints"]: row["best"]
                 for row in frontier([r for r, lab in zip(recs, labels) if lab[0] == f], names)["rows"]}
             for f in families}
    designs = [{"tyre_cap_factor": lab[0] or None, "eps": lab[1], "rho": lab[2], "delta": lab[3], "tyre_gain_min": lab[4],
                "wk_rms_accel": float(wk[i]), "fails": [nm for c, nm in enumerate(names) if np.any(g[c, :, i] > 0)]}
               for i, lab in enumerate(labels)]
    cols = ["none", *names, "all"]
    md = [f"Best training mean W_k [m/s²] of {len(labels)} certified designs from {n} points of {run} "
          f"on {sset.name}, under each envelope constraint alone and all together (– : no design meets it).", "",
          "| family | designs | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for f in families:
        cnt = sum(lab[0] == f for lab in labels)
        label = "log det (the run's)" if f == 0 else f"γ_t ≤ {f:g}·γ_t,min"
        md.append(f"| {label} | {cnt} | " + " | ".join("–" if table[f][c] is None else f"{table[f][c]:.3f}"
                                                  for c in cols) + " |")
    text = "\n".join(md) + "\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out.with_suffix(".md"), text)
    write_json(out.with_suffix(".json"), {"run": str(run), "scenarios": sset.names,
                                          "frontier": {("log det" if f == 0 else f"tyre cap {f:g}"): v
                                                       for f, v in table.items()},
                                          "designs": designs})


if __name__ == "__main__":
    main()
