"""Design-space maps over ε × log10 ρ_p, and the Pareto plot of a search.

:func:`run_grid` evaluates an ``n_eps × n_rho`` grid (default 40 × 40) with the same machinery
as the GA (solves fanned out, simulations batched), chunk by chunk, rewriting ``grid.csv``
after each chunk.  :func:`plot_grid` draws five panels — feasibility, γ, RMS acceleration,
saturation fraction, max force — on a log ρ_p axis, cells without a ranked design hatched,
the paper's three points and a search's Pareto set overlaid.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from jaxsusp.controllers import PRESETS
from jaxsusp.errors import InputError

from .checkpoint import records_table, write_csv
from .evaluate import OK, EvalSetup, evaluate_points
from .executors import SolvePool
from .solving import synthesize

GRID_EPS = (0.02, 0.98)  #: default ε range of the grid (cell centres)
GRID_LOG_RHO = (-8.0, 2.0)  #: default log10 ρ_p range of the grid (cell centres)
STATUS_CODES = {"ok": 0, "constrained": 1, "invalid": 2, "unverified": 3, "infeasible": 4, "error": 5, "timeout": 5,
                "crash": 5}
STATUS_LABELS = ("meets envelope", "misses envelope", "sim. invalid", "unverified", "infeasible", "solve failed")


def grid_axes(n_eps: int = 40, n_rho: int = 40, eps_range=GRID_EPS, log_rho_range=GRID_LOG_RHO):
    """Cell centres: ε ``(n_eps,)`` and log10 ρ_p ``(n_rho,)``, both evenly spaced."""
    for name, n in (("n-eps", n_eps), ("n-rho", n_rho)):
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise InputError(f"--{name} must be a positive integer, got {n}")
    lo, hi = eps_range
    if not (0.0 < lo <= hi < 1.0):
        raise InputError(f"eps range must satisfy 0 < low <= high < 1, got [{lo}, {hi}]")
    a, b = log_rho_range
    if not (math.isfinite(a) and math.isfinite(b) and a <= b):
        raise InputError(f"log10 rho range must be finite with low <= high, got [{a}, {b}]")
    return np.linspace(lo, hi, int(n_eps)), np.linspace(a, b, int(n_rho))


def grid_points(eps: np.ndarray, log_rho: np.ndarray) -> np.ndarray:
    """All (ε, ρ_p) pairs ``(n_eps·n_rho, 2)``, ε varying slowest."""
    E, L = np.meshgrid(eps, log_rho, indexing="ij")
    return np.column_stack([E.ravel(), 10.0 ** L.ravel()])


def run_grid(eps, log_rho, pool: SolvePool, setup: EvalSetup, out_csv: str | Path | None = None,
             synth=synthesize, options: dict | None = None, chunk: int = 800, on_solved=None,
             done: list[dict] | None = None, on_chunk=None) -> list[dict]:
    """Records of every grid point, in :func:`grid_points` order; ``grid.csv`` after each chunk.

    ``done``: the records of the first cells, from a checkpoint (the grid continues after
    them); ``on_chunk(records)`` is called after each chunk (the command checkpoints there).
    """
    pts = grid_points(eps, log_rho)
    records: list[dict] = list(done or [])
    if len(records) > len(pts) or any(
            not (math.isclose(r["eps"], e, rel_tol=1e-9) and math.isclose(r["rho"], rho, rel_tol=1e-9))
            for r, (e, rho) in zip(records, pts)):
        raise InputError("the checkpoint's cells are not this grid's (axes differ)")
    for start in range(len(records), len(pts), chunk):
        recs = evaluate_points(pts[start:start + chunk], pool, setup, synth, options, on_solved)
        for r in recs:  # the GA's constraint vector; the g_<name> columns carry its values
            r.pop("G", None)
        records += recs
        if out_csv is not None:
            write_csv(out_csv, *records_table(records))
        if on_chunk is not None:
            on_chunk(records)
    return records


def _field(records, name, shape) -> np.ndarray:
    v = np.array([r[name] if r["status"] in (OK, "constrained") else np.nan for r in records], dtype=float)
    return v.reshape(shape)


def _edges(c: np.ndarray) -> np.ndarray:
    """Cell edges ``(n+1,)`` around evenly spaced centres ``c`` ``(n,)``."""
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    h = np.diff(c)
    return np.concatenate([[c[0] - h[0] / 2], c[:-1] + h / 2, [c[-1] + h[-1] / 2]])


def _overlay(ax, pareto) -> None:
    for name, pr in PRESETS.items():
        ax.plot(pr["eps"], pr["rho"], "w*", ms=11, mec="k")
        ax.annotate(name, (pr["eps"], pr["rho"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if pareto:
        ax.plot([r["eps"] for r in pareto], [r["rho"] for r in pareto], "o", mfc="none", mec="m",
                ms=6, label="GA Pareto")


def plot_grid(records: list[dict], eps, log_rho, path: str | Path, pareto=None, title: str = "") -> Path:
    """One figure, five panels over ε × ρ_p (log axis); returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap

    shape = (len(eps), len(log_rho))
    xe, ye = _edges(np.asarray(eps)), 10.0 ** _edges(np.asarray(log_rho))
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5), constrained_layout=True)
    status = np.array([STATUS_CODES.get(r["status"], 5) for r in records], float).reshape(shape)
    cmap = ListedColormap(["#2ca02c", "#1f77b4", "#ff7f0e", "#bcbd22", "#7f7f7f", "#d62728"])
    ax = axes.flat[0]
    m = ax.pcolormesh(xe, ye, status.T, cmap=cmap, norm=BoundaryNorm(np.arange(-0.5, 6.5), 6))
    cb = fig.colorbar(m, ax=ax, ticks=range(6))
    cb.ax.set_yticklabels(STATUS_LABELS, fontsize=7)
    ax.set_title("feasibility")
    panels = (("gamma", "γ (certified L2 gain)"), ("wk_rms_accel", "W_k RMS accel. [m/s²], mean"),
              ("saturation_fraction", "saturation fraction"), ("max_force", "max |F_a| [N]"))
    for ax, (name, label) in zip(axes.flat[1:], panels):
        ax.set_facecolor("0.85")
        ax.add_patch(matplotlib.patches.Rectangle((xe[0], ye[0]), xe[-1] - xe[0], ye[-1] - ye[0],
                                                  fill=False, hatch="xx", color="0.6", lw=0, zorder=0))
        m = ax.pcolormesh(xe, ye, _field(records, name, shape).T, cmap="viridis", zorder=1)
        fig.colorbar(m, ax=ax)
        ax.set_title(label + "  (hatched: no valid design)")
    for ax in axes.flat[:5]:
        ax.set_yscale("log")
        ax.set_xlabel("ε")
        ax.set_ylabel("ρ_p")
        _overlay(ax, pareto)
    axes.flat[5].axis("off")
    axes.flat[5].text(0.0, 0.5, _summary(records), family="monospace", fontsize=9, va="center")
    if title:
        fig.suptitle(title)
    from jaxsusp.io import save_figure

    return save_figure(fig, path)


def _summary(records) -> str:
    counts: dict[str, int] = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return "cells by status\n" + "\n".join(f"  {k:<11} {v:5d}" for k, v in sorted(counts.items()))


def read_pareto_csv(path: str | Path) -> list[dict]:
    """Rank-0 ``ok`` rows (eps, rho) of a search's designs.csv, for the overlay."""
    path = Path(path)
    if path.is_dir():
        path = path / "designs.csv"
    if not path.is_file():
        raise InputError(f"--search: {path} does not exist")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return [{"eps": float(r["eps"]), "rho": float(r["rho"])} for r in rows
            if r.get("status") == OK and r.get("rank") == "0"]
