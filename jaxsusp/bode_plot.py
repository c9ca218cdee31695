"""Transmissibility figure: gains from road displacement, linearised and measured."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .linear import GAIN_UNITS, OUTPUT_LABELS, OUTPUTS
from .plotting import check_figure_path, color, plt

#: Marker per measured amplitude (in the order given).
MARKERS = ("o", "s", "^", "D", "v")


def plot_bode(frequency_hz, linear: dict[str, dict[str, np.ndarray]], path: str | Path,
              measured: dict | None = None, marks: dict[str, float] | None = None, title: str = "") -> Path:
    """Five log-log panels (one per output of :data:`jaxsusp.linear.OUTPUTS`); writes ``path``.

    ``linear``: {controller label: {output: |y/z_r| (F,)}} drawn as lines; ``measured``:
    {label: :class:`jaxsusp.sine_response.SineResponse`} drawn as markers of the same colour,
    one marker per road amplitude (open where the run left the model or lifted the tyre);
    ``marks``: {name: frequency [Hz]} drawn as vertical lines (the body and wheel-hop modes).
    """
    f = np.asarray(frequency_hz, float)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
    panels = dict(zip(OUTPUTS, axes.ravel()))
    for label, g in linear.items():
        for name, ax in panels.items():
            y = np.asarray(g[name], float)
            if np.any(y > 0):
                ax.loglog(f, y, color=color(label), lw=1.4, label=f"{label} (linear)")
    for label, r in (measured or {}).items():
        for i, a in enumerate(r.amplitude):
            mk = MARKERS[i % len(MARKERS)]
            for name, ax in panels.items():
                y = r.gains[name][i]
                if not np.any(y > 0):
                    continue
                ok = r.valid[i]
                ax.loglog(r.frequency_hz[ok], y[ok], mk, color=color(label), ms=4, ls="none",
                          label=f"{label} sim., {1e3 * a:g} mm")
                if np.any(~ok):
                    ax.loglog(r.frequency_hz[~ok], y[~ok], mk, mfc="none", color=color(label), ms=4, ls="none")
    for name, ax in panels.items():
        for mode, fm in (marks or {}).items():
            ax.axvline(fm, color="k", ls=":", lw=0.8)
            ax.annotate(mode, (fm, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -10),
                        textcoords="offset points", fontsize=7)
        ax.set_xlabel("road frequency [Hz]")
        ax.set_ylabel(f"|{name} / z_r| [{GAIN_UNITS[name]}]")
        ax.set_title(OUTPUT_LABELS[name].split(" [")[0] + " per road displacement", fontsize=9)
        ax.grid(alpha=0.3, which="both")
    handles, names = [], []
    for ax in panels.values():
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    legend_ax = axes.ravel()[-1]
    legend_ax.axis("off")
    legend_ax.legend(handles, names, loc="center", fontsize=8,
                     title="lines: linearised at x = 0; markers: stepped sines\n(open: run left the model)")
    if title:
        fig.suptitle(title)
    from .io import save_figure

    return save_figure(fig, check_figure_path(path))
