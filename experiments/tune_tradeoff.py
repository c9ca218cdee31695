"""Ride against the γ budget: certified tuning from paper24 at (0.516, 3.98e-5).

Budgets 1.05, 1.3 and 2 × γ* (γ* from stage 1 of the synthesis) and unbounded; each run is
:func:`jaxsusp.tune.tune` with the default loss and training roads.  For every result the
certificate is re-checked with :func:`jaxsusp.synthesis.certify`, and the ride is measured by
the core simulator (:func:`jaxsusp.simulate.simulate_batch`) on road (25) over 5 s.
Writes ``results/tune/tradeoff.csv`` and ``.png`` and prints the table.
``--steps`` (default 60) and ``--quick`` (10 steps, 2 s training horizon) trade time for depth.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

import jaxsusp

jaxsusp.configure()  # float64 and one XLA host device per core, before any array
from jaxsusp.controllers import load_gains
from jaxsusp.params import plant_params
from jaxsusp.roads import paper_road
from jaxsusp.simulate import simulate_batch
from jaxsusp.synthesis import certify, design
from jaxsusp.tune import TuneConfig, tune  # noqa: E402

EPS, RHO = 0.516, 3.98e-5
FACTORS = (1.05, 1.3, 2.0, None)  #: budgets as multiples of γ*; None: unbounded
OUT = Path("results/tune")


def ride(K: np.ndarray) -> dict:
    """Road (25), 5 s metrics of gains K (2, 6) from the core simulator."""
    m = simulate_batch(plant_params(), K[None], paper_road(), 5.0)
    return {k: m.to_dict(0)[k] for k in ("rms_accel", "max_voltage", "saturation_fraction",
                                          "max_force", "max_deflection")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    steps, duration = (10, 2.0) if a.quick else (a.steps, 5.0)
    gamma_star = design(EPS, RHO, criterion="min_gamma").gamma
    K0 = load_gains("paper24")
    base = ride(K0)
    rows = [{"budget": "paper24 (start)", "budget_gamma": None, "gamma": certify(*K0, EPS, RHO).gamma,
             **base, "rms_change": 0.0, "steps_run": 0, "seconds": 0.0}]
    for f in FACTORS:
        b = None if f is None else f * gamma_star
        t = time.perf_counter()
        r = tune(K0, TuneConfig(EPS, RHO, steps=steps, duration=duration, gamma_budget=b, objective="rms"))
        sec = time.perf_counter() - t
        K = r.K if r.certified else K0
        c = certify(K[0], K[1], EPS, RHO)  # independent of the tuning loop
        assert c.feasible and (b is None or c.gamma <= b * (1 + 1e-9)), "uncertified output"
        m = ride(K)
        rows.append({"budget": "unbounded" if f is None else f"{f:g} x gamma*", "budget_gamma": b,
                     "gamma": c.gamma, **m, "rms_change": m["rms_accel"] / base["rms_accel"] - 1,
                     "steps_run": r.steps_run, "seconds": sec})
        print(f"  {rows[-1]['budget']}: gamma {c.gamma:.3f}, RMS {m['rms_accel']:.4f} "
              f"({100 * rows[-1]['rms_change']:+.1f} %), {sec:.0f} s", flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "tradeoff.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, gamma_star, OUT / "tradeoff.png")
    print(f"gamma* = {gamma_star:.4f} at eps={EPS}, rho={RHO}; road (25), 5 s")
    print("| budget | gamma | RMS accel [m/s²] | change | max |u| [V] | sat | max |F_a| [N] | max defl [m] |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['budget']} | {r['gamma']:.3f} | {r['rms_accel']:.4f} | {100 * r['rms_change']:+.1f} % | "
              f"{r['max_voltage']:.3f} | {r['saturation_fraction']:.4f} | {r['max_force']:.0f} | "
              f"{r['max_deflection']:.4f} |")


def plot(rows, gamma_star, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    g = [r["gamma"] for r in rows]
    ax.plot(g[1:], [r["rms_accel"] for r in rows[1:]], "o-", label="tuned (certified)")
    ax.plot(g[:1], [rows[0]["rms_accel"]], "ks", label="paper24")
    for r in rows[1:]:
        ax.annotate(r["budget"], (r["gamma"], r["rms_accel"]), fontsize=8,
                    textcoords="offset points", xytext=(4, 4))
    ax.axvline(gamma_star, color="grey", ls=":", label="γ*")
    ax.set(xlabel="certified γ", ylabel="RMS sprung accel, road (25) [m/s²]",
           title="ride vs certified L2 gain")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
