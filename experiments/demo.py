"""The main job on the built-in defaults: passive, skyhook and paper24 on road (25).

Prints the metrics table and writes results/demo/time_histories.png and metrics.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jaxsusp as js
from jaxsusp.plotting import plot_time_histories

OUT = Path("results/demo")
COLUMNS = ("rms_accel", "peak_accel", "rms_zs", "max_deflection", "max_force", "max_voltage", "saturation_fraction", "valid")


def main() -> int:
    p, road = js.plant_params(), js.paper_road()
    runs, table = {}, {}
    for label, ctrl in (("passive", js.Passive()), ("skyhook", js.Skyhook()), ("paper24", js.make_controller("fuzzy", "paper24"))):
        metrics, traj = js.simulate(p, ctrl, road, duration=5.0, record=True)
        runs[label], table[label] = traj, metrics.to_dict()
    OUT.mkdir(parents=True, exist_ok=True)
    plot_time_histories(runs, p, OUT / "time_histories.png", title="road (25), 5 s")
    tmp = OUT / "metrics.json.tmp"
    tmp.write_text(json.dumps(table, indent=2))
    tmp.replace(OUT / "metrics.json")
    print(f"{'controller':<10}" + "".join(f"{c:>20}" for c in COLUMNS))
    for label, row in table.items():
        print(f"{label:<10}" + "".join(f"{row[c]:>20.4g}" if not isinstance(row[c], bool) else f"{str(row[c]):>20}" for c in COLUMNS))
    print(f"figure: {OUT / 'time_histories.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
