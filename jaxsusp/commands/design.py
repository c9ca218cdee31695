"""``jaxsusp design --eps E --rho R [--criterion C] [--delta D] [--solver S] [--backend B]
[--ellipsoid-in-region] [--json]``.

Prints the design (keys eps, rho, status, feasible, gamma, K1, K2, verified, plus extras such
as the certificate's scope: guaranteed_road_energy, ellipsoid_q55, ellipsoid_in_ts_region);
the JSON is also a valid gains file when feasible.  An infeasible (ε, ρ_p) is a result (exit 0,
``"feasible": false`` and the solvers' reasons), bad input exit 2.
"""

from __future__ import annotations


from ..parsing import number_type

#: Help of --backend, shared by design and certify.
BACKEND_HELP = ("LMI backend: cvxpy (Clarabel, then SCS) or jax (the batched barrier method, "
                "cvxpy for what it does not verify; compiles once per process and cache)")


def add_backend_option(parser) -> None:
    """``--backend cvxpy|jax`` (default cvxpy): who solves the LMIs; every answer is verified."""
    from ..lmi_backends import BACKENDS

    parser.add_argument("--backend", default="cvxpy", choices=list(BACKENDS), help=BACKEND_HELP)

#: Largest stage-2 budget accepted: γ ≤ 101·γ* is already no budget; 1e308 made Clarabel panic.
MAX_DELTA = 100.0


def register(subparsers) -> None:
    from ..synthesis import CRITERIA, DEFAULT_CRITERION, DEFAULT_DELTA

    ps = subparsers.add_parser("design", help="fuzzy H-infinity design by LMIs (19), (23)")
    ps.add_argument("--eps", required=True, type=number_type("--eps"), help="saturation sector, in (0, 1)")
    ps.add_argument("--rho", required=True, type=number_type("--rho"), help="ellipsoid level rho_p > 0")
    ps.add_argument("--criterion", default=DEFAULT_CRITERION,
                    choices=["min_gamma", *CRITERIA], help="stage-2 selection criterion")
    ps.add_argument("--delta", type=number_type("--delta", lo=0.0, hi=MAX_DELTA), default=DEFAULT_DELTA,
                    help="stage-2 budget: gamma <= (1+delta) gamma*")
    ps.add_argument("--solver", default="auto", choices=["auto", "clarabel", "scs"])
    add_backend_option(ps)
    ps.add_argument("--ellipsoid-in-region", action="store_true",
                    help="also require the invariant ellipsoid inside the T-S region "
                         "(rho_p*Q55 <= force_region^2)")
    ps.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ps.set_defaults(func=run)


def run(args) -> int:
    from ..cli import emit
    from ..synthesis import check_eps_rho, design

    eps, rho = check_eps_rho(args.eps, args.rho)
    r = design(eps, rho, criterion=args.criterion, delta=args.delta,
               solver=args.solver, ellipsoid_in_region=args.ellipsoid_in_region,
               backend=args.backend)
    emit(r.as_dict(), args.json, text=str(r))
    return 0
