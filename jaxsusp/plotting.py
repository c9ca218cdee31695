"""Paper-style time-history figures (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .params import PlantParams  # noqa: E402
from .rollout import Trajectory  # noqa: E402

#: One colour per controller label, used by every figure of the project.
COLORS = {
    "passive": "#7f7f7f", "skyhook": "#1f77b4", "paper24": "#d62728", "paper26": "#2ca02c",
    "paper27": "#9467bd", "fuzzy": "#d62728", "design": "#ff7f0e", "search": "#8c564b",
    "tuned": "#e377c2",
}


def color(label: str) -> str:
    return COLORS.get(label, COLORS.get(label.split(":")[0], "#17becf"))


def plot_time_histories(
    runs: dict[str, Trajectory], p: PlantParams, path: str | Path, title: str = ""
) -> Path:
    """Six panels (acceleration, z_s, F_a, u, f, memberships) for labelled runs; writes ``path``.

    Ideal-force runs (passive, skyhook) appear in the mechanical panels only.  The saturation
    limit ±u_lim, the T-S force bound and [f_min, f_max] are drawn dashed.
    """
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex=True)
    ax = dict(zip(["acc", "zs", "force", "u", "f", "h"], axes.ravel()))
    for label, tr in runs.items():
        t = np.asarray(tr.t)
        s = tr.sample
        c = color(label)
        ax["acc"].plot(t, np.asarray(s.accel), color=c, lw=1, label=label)
        ax["zs"].plot(t, 1e3 * np.asarray(s.zs), color=c, lw=1, label=label)
        ax["force"].plot(t, np.asarray(s.force), color=c, lw=1, label=label)
        if np.any(np.asarray(s.voltage) != 0):
            ax["u"].plot(t, np.clip(np.asarray(s.voltage), -p.ulim, p.ulim), color=c, lw=1, label=f"{label} sat(u)")
            ax["u"].plot(t, np.asarray(s.voltage), color=c, lw=0.5, alpha=0.4, ls=":", label=f"{label} u")
            ax["f"].plot(t, np.asarray(s.f), color=c, lw=1, label=label)
            ax["h"].plot(t, np.asarray(s.h1), color=c, lw=1, label=f"{label} h1")
            ax["h"].plot(t, 1 - np.asarray(s.h1), color=c, lw=1, ls="--", label=f"{label} h2")
    for y in (-p.ulim, p.ulim):
        ax["u"].axhline(y, color="k", ls="--", lw=0.8)
    for y in (-p.force_region, p.force_region):
        ax["force"].axhline(y, color="k", ls="--", lw=0.8)
    for y in (p.fmin, p.fmax):
        ax["f"].axhline(y, color="k", ls="--", lw=0.8)
    labels = {
        "acc": "sprung acceleration [m/s²]", "zs": "sprung displacement [mm]",
        "force": "actuator force [N]", "u": "valve voltage [V]",
        "f": "f(x5, x6) [√Pa]", "h": "membership grade [-]",
    }
    for key, a in ax.items():
        a.set_ylabel(labels[key])
        a.grid(alpha=0.3)
        if a.lines:
            a.legend(fontsize=7, loc="upper right")
    for a in axes[-1]:
        a.set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    from .io import save_figure

    return save_figure(fig, check_figure_path(path))


def check_figure_path(path: str | Path) -> Path:
    """A path a PNG figure can be written to, or :class:`InputError` saying why not (checked
    before any work, so a long run never fails at its last step)."""
    from .errors import InputError

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"figure {path}: the file name must end in .png")
    if path.is_dir():
        raise InputError(f"figure {path}: is a directory; give a file name such as {path / 'plot.png'}")
    for anc in path.parents:  # a file on the way is named as such, not as "cannot write"
        if anc.exists():
            if not anc.is_dir():
                raise InputError(f"figure {path}: {anc} is a file, not a directory")
            break
    from .io import prepare_out_dir

    prepare_out_dir(path.parent, what=f"figure {path}: folder")
    return path
