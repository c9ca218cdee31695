"""The main job on the built-in defaults (``make demo``).

1. ``jaxsusp search`` on the ``train`` scenario set (ISO 8608 A–C at 8–30 m/s, road (25), a
   bump; unladen, nominal and laden cars) into results/search/: NSGA-II over (ε, ρ_p, δ),
   comfort (W_k RMS) against road holding, under the operating envelope; every non-dominated
   design re-simulated on the held-out ``validation`` set; ``best.json`` by the documented
   rule (search/validation.py).
2. The train and validation tables side by side against passive, skyhook and paper24, the
   per-scenario validation table, and the certificate's scope of the best design.
3. results/demo/time_histories.png: the best design against the baselines on road (25).
4. results/demo/report.html: the run on one self-contained page (``jaxsusp report``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jaxsusp as js

js.configure()  # float64 and one XLA host device per core, before any array
from jaxsusp.cli import main as cli  # noqa: E402
from jaxsusp.plotting import plot_time_histories  # noqa: E402
from jaxsusp.synthesis import certify  # noqa: E402

SEARCH = Path("results/search")
OUT = Path("results/demo")


def main(argv=None) -> int:
    t0 = time.perf_counter()
    args = ["search", "--out", str(SEARCH), "--overwrite", *(argv or [])]
    rc = cli(args)
    if rc != 0:
        return rc
    print((SEARCH / "validation.md").read_text())
    best_file = SEARCH / "best.json"
    if not best_file.exists():
        print("no design met the envelope on every validation scenario: see results/search/validation.md")
        return cli(["report", str(SEARCH), "--out", str(OUT / "report.html")])
    best = json.loads(best_file.read_text())
    K = js.load_gains(str(best_file))
    c = certify(K[0], K[1], best["eps"], best["rho"])  # a second, independent look at the file
    scope = c.as_dict()
    print(f"best.json: eps={best['eps']:.4g} rho={best['rho']:.3g} delta={best['delta']:.3g} "
          f"gamma={best['gamma']:.4g} (certify again: certified={c.feasible}, gamma={c.gamma:.4g})")
    energy = scope.get("guaranteed_road_energy")
    print(f"  certificate scope: invariance guaranteed for road energy ||w||^2 <= rho/gamma^2 = "
          f"{'n/a' if energy is None else f'{energy:.3g}'} m^2/s (road (25) carries 0.144 in 5 s); "
          f"ellipsoid inside the T-S region: {scope.get('ellipsoid_in_ts_region')}. On the roads "
          "above, validity is measured per run (certificate-validity column).")
    p, road = js.plant_params(), js.paper_road()
    rows = {"passive": js.Passive(), "skyhook": js.Skyhook(), "paper24": js.make_controller("fuzzy", "paper24"),
            "search": js.FuzzyPDC(K, best["eps"])}
    runs = {label: js.simulate(p, ctrl, road, 5.0, record=True)[1] for label, ctrl in rows.items()}
    OUT.mkdir(parents=True, exist_ok=True)
    plot_time_histories(runs, p, OUT / "time_histories.png", title="road (25), 5 s")
    print(f"figures: {SEARCH / 'pareto.png'}, {OUT / 'time_histories.png'}; demo took {time.perf_counter() - t0:.0f} s")
    # One page for the whole run (figures embedded): `jaxsusp report` prints its path.
    return cli(["report", str(SEARCH), "--out", str(OUT / "report.html")])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
