"""``jaxsusp certify --gains NAME|FILE.json --eps E --rho R [--solver S] [--backend B] [--json]``.

Keys certified and gamma (the smallest certified L2 gain with the gains fixed, with the
deliberate 1e-6 margin at which it was verified), plus extras, among them the certificate's
scope (guaranteed_road_energy, ellipsoid_q55, ellipsoid_in_ts_region).  Not certified is a
result (exit 0); bad input exits 2.
"""

from __future__ import annotations

from ..parsing import number_type
from .design import add_backend_option

#: Keys of the design JSON that certify repeats.
_KEYS = ("eps", "rho", "status", "solver", "solver_status", "solve_time", "reason", "margins",
         "guaranteed_road_energy", "ellipsoid_q55", "ellipsoid_in_ts_region")


def register(subparsers) -> None:
    ps = subparsers.add_parser("certify", help="certify fixed gains against LMIs (19), (23)")
    ps.add_argument("--gains", required=True, help="paper24|paper26|paper27 or a gains file")
    ps.add_argument("--eps", required=True, type=number_type("--eps"), help="saturation sector, in (0, 1)")
    ps.add_argument("--rho", required=True, type=number_type("--rho"), help="ellipsoid level rho_p > 0")
    ps.add_argument("--solver", default="auto", choices=["auto", "clarabel", "scs"])
    add_backend_option(ps)
    ps.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ps.set_defaults(func=run)


def run(args) -> int:
    from ..cli import emit
    from ..controllers import load_gains
    from ..synthesis import certify, check_eps_rho

    eps, rho = check_eps_rho(args.eps, args.rho)
    K = load_gains(args.gains)
    r = certify(K[0], K[1], eps, rho, solver=args.solver, backend=args.backend)
    d = r.as_dict()
    out = {"certified": r.feasible, "gamma": r.gamma if r.feasible else None,
           "gains": args.gains, **{k: d[k] for k in _KEYS}}
    text = (f"certify {args.gains} at eps={r.eps:g} rho={r.rho:g}: certified={r.feasible}"
            + (f", gamma = {r.gamma:.6g}, road energy <= {d['guaranteed_road_energy']:.3g} m^2/s"
               if r.feasible else f" ({r.status}; {r.reason})"))
    emit(out, args.json, text=text)
    return 0
