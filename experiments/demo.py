"""The main job on the built-in defaults (``make demo``).

1. ``jaxsusp search`` on its defaults into results/search/ (ranked table beside passive,
   skyhook and paper24);
2. ``jaxsusp tune`` refines the search's best design at its (ε, ρ_p); when the tuned gains are
   certified (checked again here by ``certify``) and ride better on road (25), they become
   results/search/best.json (the search's own best is kept as best_search.json);
3. the final table, and results/demo/time_histories.png of the baselines against the result.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jaxsusp as js
from jaxsusp.cli import main as cli
from jaxsusp.plotting import plot_time_histories
from jaxsusp.synthesis import certify
from search.checkpoint import write_json

SEARCH = Path("results/search")
OUT = Path("results/demo")
COLUMNS = ("rms_accel", "peak_accel", "rms_zs", "max_force", "max_voltage", "saturation_fraction", "valid")


def refine(best: dict, steps: int) -> dict | None:
    """Tune the search's best; the tuned gains if certified and better on road (25)."""
    tuned_dir = SEARCH / "tuned"
    rc = cli(["tune", "--from", str(SEARCH / "best.json"), "--eps", repr(best["eps"]), "--rho", repr(best["rho"]),
              "--steps", str(steps), "--out", str(tuned_dir), "--no-validate"])
    gains = tuned_dir / "gains.json"
    if rc != 0 or not gains.exists():
        print("tuning produced no certified gains; keeping the search's best")
        return None
    K = js.load_gains(str(gains))
    c = certify(K[0], K[1], best["eps"], best["rho"])
    m, _ = js.simulate(js.plant_params(), js.FuzzyPDC(K), js.paper_road())
    if not (c.feasible and bool(m.valid) and float(m.rms_accel) < best["rms_accel"]):
        print(f"tuned gains not kept (certified={c.feasible}, rms {float(m.rms_accel):.4f} vs {best['rms_accel']:.4f})")
        return None
    md = m.to_dict()
    return {"K1": K[0].tolist(), "K2": K[1].tolist(), "eps": best["eps"], "rho": best["rho"], "gamma": c.gamma,
            "certified": True, "tuned": True, **{k: md[k] for k in ("rms_accel", "saturation_fraction", "max_force", "ts_violation")}}


def main(argv=None) -> int:
    t0 = time.perf_counter()
    rc = cli(["search", "--out", str(SEARCH), "--overwrite"])
    if rc != 0:
        return rc
    best = json.loads((SEARCH / "best.json").read_text())
    tuned = refine(best, steps=int(argv[0]) if argv else 40)
    if tuned is not None:
        write_json(SEARCH / "best_search.json", best)
        write_json(SEARCH / "best.json", tuned)
    p, road = js.plant_params(), js.paper_road()
    rows = {"passive": js.Passive(), "skyhook": js.Skyhook(), "paper24": js.make_controller("fuzzy", "paper24"),
            "search": js.FuzzyPDC(js.load_gains(str(SEARCH / "best_search.json" if tuned else SEARCH / "best.json")))}
    if tuned is not None:
        rows["tuned"] = js.FuzzyPDC(js.load_gains(str(SEARCH / "best.json")))
    table, runs = {}, {}
    for label, ctrl in rows.items():
        m, traj = js.simulate(p, ctrl, road, 5.0, record=True)
        table[label], runs[label] = m.to_dict(), traj
    OUT.mkdir(parents=True, exist_ok=True)
    plot_time_histories(runs, p, OUT / "time_histories.png", title="road (25), 5 s")
    write_json(OUT / "metrics.json", table)
    print(f"\n{'road (25), 5 s':<14}" + "".join(f"{c:>20}" for c in COLUMNS))
    for label, row in table.items():
        print(f"{label:<14}" + "".join(f"{str(row[c]):>20}" if isinstance(row[c], bool) else f"{row[c]:>20.4g}" for c in COLUMNS))
    final = json.loads((SEARCH / "best.json").read_text())
    print(f"\nresults/search/best.json: eps={final['eps']:.4g} rho={final['rho']:.3g} gamma={final['gamma']:.4g} "
          f"certified={final['certified']} tuned={final.get('tuned', False)}")
    print(f"figure: {OUT / 'time_histories.png'}; demo took {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
