"""``jaxsusp simulate``: metrics of one controller on one road (docs/cli.md)."""

from __future__ import annotations

import argparse

from ..parsing import number_type


def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate one controller on one road and print metrics")
    p.add_argument("--controller", default="fuzzy", help="passive | skyhook | fuzzy (default fuzzy)")
    p.add_argument("--gains", default="paper24", help="paper24|paper26|paper27|FILE.json (fuzzy only)")
    p.add_argument("--road", default="paper",
                   help="paper | iso-A..iso-H[:seed][@speed] | bump[:height[:length]][@speed] (default paper)")
    p.add_argument("--speed", type=number_type("--speed", positive=True), default=None,
                   help="vehicle speed [m/s] of a road that names none (ISO default 20, bump 10)")
    p.add_argument("--seed", type=number_type("--seed", lo=0, integer=True), default=0,
                   help="seed of an ISO road that names none")
    p.add_argument("--duration", type=number_type("--duration", positive=True), default=5.0,
                   help="horizon [s] (default 5; at most 3.6e6 samples, refused up front beyond)")
    p.add_argument("--dt", type=number_type("--dt", positive=True), default=1e-3,
                   help="sample interval of metrics [s]")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a plant parameter")
    p.add_argument("--plot", metavar="FILE.png", help="time histories against passive and skyhook")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..cli import emit
    from ..controllers import make_controller
    from ..params import plant_params
    from ..parsing import parse_assignments
    from ..roads import parse_road_spec
    from ..simulate import simulate

    if args.plot:
        from ..plotting import check_figure_path

        check_figure_path(args.plot)
    plant = plant_params(parse_assignments(args.set))
    ctrl = make_controller(args.controller, args.gains)
    spec = parse_road_spec(args.road, seed=args.seed, speed=args.speed)
    road = spec.build()
    metrics, traj = simulate(plant, ctrl, road, args.duration, args.dt, record=bool(args.plot))
    label = args.gains if args.controller == "fuzzy" else args.controller
    result = {"controller": args.controller, "label": label, "road": args.road, "road_spec": spec.label,
              "duration": args.duration, **metrics.to_dict()}
    if args.plot:
        runs = {}
        for base in ("passive", "skyhook"):
            if base != args.controller:
                runs[base] = simulate(plant, make_controller(base), road, args.duration, args.dt, record=True)[1]
        if traj is not None:
            runs[label] = traj
        from ..plotting import plot_time_histories

        result["plot"] = str(plot_time_histories(runs, plant, args.plot, title=f"{label} on road {spec.label}"))
    width = max(len(k) for k in result)
    emit(result, args.json, "\n".join(f"{k:<{width}}  {v}" for k, v in result.items()))
    return 0
