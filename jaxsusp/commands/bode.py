"""``jaxsusp bode``: gains from road displacement to each output, linearised and measured.

``--json`` prints one object: ``frequency_hz``, ``magnitude`` {controller: {output: array}},
``units``, ``modes`` {controller: [...]}, and, unless ``--amplitudes none``, ``measured``
{controller: {amplitude_m, frequency_hz, <output>: (A, F) arrays, saturation_fraction, valid}}
from stepped sines through the nonlinear simulator (fuzzy controllers only: the ideal-force
baselines are linear, so their measured gains are the linear ones).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..parsing import number_type, parse_number

DEFAULT_SINE = "16 log-spaced points on 0.5-20 Hz"


def register(sub) -> None:
    p = sub.add_parser("bode", help="transmissibility: gains from road displacement, linear and measured")
    p.add_argument("--gains", action="append", metavar="NAME|FILE.json",
                   help="fuzzy gains (repeatable): paper24|paper26|paper27 or a gains file (default paper24)")
    p.add_argument("--baselines", default="passive,skyhook", metavar="LIST",
                   help="comma-separated ideal-force baselines to add: passive, skyhook, or none (default both)")
    p.add_argument("--f-range", type=number_type("--f-range", positive=True), nargs=2, default=(0.1, 50.0),
                   metavar=("LO", "HI"), help="frequency range [Hz] of the linear curves (default 0.1 50)")
    p.add_argument("--points", type=number_type("--points", lo=2, hi=100000, integer=True), default=300,
                   help="log-spaced frequencies of the linear curves (default 300)")
    p.add_argument("--freqs", metavar="LIST", help="explicit frequencies [Hz] instead of --f-range/--points")
    p.add_argument("--amplitudes", default="0.001,0.025", metavar="LIST|none",
                   help="road amplitudes [m] of the stepped sines (default 0.001,0.025; none: linear only)")
    p.add_argument("--sine-freqs", metavar="LIST", help=f"stepped-sine frequencies [Hz] (default {DEFAULT_SINE})")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a plant parameter")
    p.add_argument("--plot", metavar="FILE.png", help="write the transmissibility figure")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def parse_list(text: str | None, what: str, positive: bool = True) -> np.ndarray | None:
    """A comma-separated list of numbers (None for None or ``none``); :class:`InputError` else."""
    if text is None or str(text).strip().lower() == "none":
        return None
    items = [t for t in str(text).replace(" ", "").split(",") if t]
    if not items:
        raise InputError(f"{what}: give a comma-separated list of numbers")
    return np.array([parse_number(t, what, positive=positive) for t in items], float)


def controllers(gains: list[str], baselines: str) -> dict:
    """{label: Controller}: the named baselines, then each gains spec (label: preset or file stem)."""
    from ..controllers import make_controller

    out = {}
    for name in [b.strip() for b in str(baselines).split(",") if b.strip() and b.strip().lower() != "none"]:
        if name not in ("passive", "skyhook"):
            raise InputError(f"--baselines: unknown baseline {name!r}: use passive, skyhook or none")
        out[name] = make_controller(name)
    for spec in gains:
        label = spec if not spec.endswith(".json") else Path(spec).stem
        if label in out:
            label = spec
        out[label] = make_controller("fuzzy", spec)
    return out


def mode_marks(p) -> dict[str, float]:
    """{"body": Hz, "wheel hop": Hz}: natural frequencies of the passive car's two modes."""
    from ..controllers import Passive
    from ..linear import closed_loop, modes

    return {m.kind: m.natural_hz for m in modes(closed_loop(p, Passive()))}


def transmissibility(p, ctrls: dict, f_hz, amplitudes=None, sine_hz=None) -> dict:
    """Linear gains, modes and (for valve controllers, if ``amplitudes``) stepped-sine gains.

    Returns {"frequency_hz": (F,), "magnitude": {label: {output: (F,)}}, "modes": {label: [..]},
    "measured": {label: SineResponse}}.
    """
    from ..controllers import ValveController
    from ..linear import closed_loop, displacement_gains, modes
    from ..sine_response import sine_response

    out = {"frequency_hz": np.asarray(f_hz, float), "magnitude": {}, "modes": {}, "measured": {}}
    for label, c in ctrls.items():
        sys = closed_loop(p, c, name=label)
        out["magnitude"][label] = displacement_gains(sys, f_hz)
        out["modes"][label] = [{"kind": m.kind, "natural_hz": m.natural_hz, "damped_hz": m.damped_hz,
                                "decay_rate": m.decay_rate, "damping": m.damping} for m in modes(sys)]
        if amplitudes is not None and isinstance(c, ValveController):
            out["measured"][label] = sine_response(p, c, sine_hz, amplitudes)
    return out


def _jsonable(res: dict) -> dict:
    from ..linear import GAIN_UNITS

    measured = {}
    for label, r in res["measured"].items():
        measured[label] = {"amplitude_m": r.amplitude.tolist(), "frequency_hz": r.frequency_hz.tolist(),
                           **{k: v.tolist() for k, v in r.gains.items()},
                           "saturation_fraction": r.saturation_fraction.tolist(), "valid": r.valid.tolist()}
    return {"frequency_hz": res["frequency_hz"].tolist(),
            "magnitude": {lab: {k: v.tolist() for k, v in g.items()} for lab, g in res["magnitude"].items()},
            "units": GAIN_UNITS, "input": "road displacement z_r [m]", "modes": res["modes"], "measured": measured}


def run(args: argparse.Namespace) -> int:
    from ..cli import emit
    from ..io import nan_to_none
    from ..params import plant_params
    from ..parsing import parse_assignments

    if args.plot:
        from ..plotting import check_figure_path

        check_figure_path(args.plot)
    lo, hi = args.f_range
    if not lo < hi:
        raise InputError(f"--f-range must satisfy LO < HI, got {lo:g} {hi:g}")
    f = parse_list(args.freqs, "--freqs")
    f = np.geomspace(lo, hi, args.points) if f is None else f
    amps = parse_list(args.amplitudes, "--amplitudes")
    sine = parse_list(args.sine_freqs, "--sine-freqs")
    sine = np.geomspace(0.5, 20.0, 16) if sine is None else sine
    plant = plant_params(parse_assignments(args.set))
    ctrls = controllers(args.gains or ["paper24"], args.baselines)
    if not ctrls:
        raise InputError("no controller: give --gains or --baselines")
    res = transmissibility(plant, ctrls, f, amps, sine)
    result = _jsonable(res)
    if args.plot:
        from ..bode_plot import plot_bode

        result["plot"] = str(plot_bode(f, res["magnitude"], args.plot, res["measured"], mode_marks(plant),
                                       title="gains from road displacement"))
    emit(nan_to_none(result), args.json, _text(res, result.get("plot")))
    return 0


def _text(res: dict, plot: str | None) -> str:
    """Gains at a few frequencies, one line per controller and output."""
    f = res["frequency_hz"]
    pick = sorted({int(np.argmin(np.abs(f - x))) for x in (1.0, 5.0, 10.0) if f.min() <= x <= f.max()} or {0})
    lines = ["gain from road displacement at " + ", ".join(f"{f[i]:.3g} Hz" for i in pick)]
    for label, g in res["magnitude"].items():
        for k, v in g.items():
            lines.append(f"  {label:<10} {k:<10} " + "  ".join(f"{v[i]:.5g}" for i in pick))
    for label, r in res["measured"].items():
        lines.append(f"  {label}: stepped sines at {', '.join(f'{a:g}' for a in r.amplitude)} m measured "
                     f"on {r.frequency_hz.size} frequencies ({int((~r.valid).sum())} runs left the model)")
    if plot:
        lines.append(f"figure: {plot}")
    return "\n".join(lines)
