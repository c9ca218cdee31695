"""Which integrator each gain set takes: RK4 at the substep count its closed-loop spectra
ask for (:mod:`jaxsusp.stepsize`), the fixed-step Rosenbrock path beyond
:data:`RK4_SUBSTEP_LIMIT`, and for the stiffest diffrax's Kvaerno5 or a flag.  The batch
scheduler (:mod:`jaxsusp.simulate`) groups its members by this route.
"""

from __future__ import annotations

import jax
import numpy as np
from jaxtyping import Array, Float

from .controllers import Controller, IdealForce
from .metrics import DEFAULT_DT
from .params import PlantParams
from .solvers import RK4, Adaptive, Rosenbrock
from .stepsize import substeps_for

#: RK4 substep counts above this go to the Rosenbrock path.  Measured (experiments/
#: bench_sim.py, batches of 256 alike members, 5 s of road (25), 2 cores): per member, RK4 at
#: 12 substeps costs 5.4× RK4 at 3 (the median design's count), at 24 about 11.5× (more than
#: the 8× of its arithmetic): beyond 12, RK4 would break the bound of 10× the median member
#: that a batch promises.
RK4_SUBSTEP_LIMIT = 12
#: ROS2 substeps per sample interval on the stiff path: 125 µs steps.  Measured against
#: scipy (5 s of road (25)): RMS metrics within 2.3e-5…3.9e-5 for paper26/paper27 (RK4 gets
#: 1e-9; ROS2 is second order: 16 substeps gave 6e-6…1e-5 at twice the cost, 13× an
#: ordinary member), and within 2.5e-5 of Radau for a spool gain of −4e7 (1 s).
ROSENBROCK_SUBSTEPS = 8
#: RK4 sample intervals in which the spool displacement x6 changes sign are integrated again
#: at this many times their substeps (:class:`~jaxsusp.solvers.RK4` ``refine``), decided for
#: the whole batch.  Measured on road (25), 5 s, against scipy: a paper24-like set's RMS
#: acceleration 1.21e-6 off at 3 substeps, 3.1e-7 with 2 (2.1e-7 with 4, 1.6e-7 with 8: the
#: remainder is RK4's own); paper24 itself 1.0e-7 either way.
REFINE = 2
#: ... but only for RK4 counts below this: at 6 substeps and more the crossings' error is
#: small without the repeat.  Measured against scipy (DOP853, rtol 1e-10), 5 s of road (25),
#: 3 certified grid designs per count, RMS acceleration with the repeat | without: at 2–4
#: substeps up to 1.0e-6 | 1.6e-6, at 6 up to 5.8e-9 | 1.7e-8, at 8 8.1e-10 | 2.4e-9, at 12
#: 4.1e-9 | 3.5e-9.  A grid chunk of 800 diverse designs on the 7 train scenarios, whose
#: members cross somewhere in almost every interval, paid the repeat nearly everywhere: its
#: groups at 6, 8 and 12 substeps took 2.4, 3.7 and 4.5 s with it.
REFINE_BELOW = 6


def substeps_of(p: PlantParams, ctrl: Controller, dt: float) -> int:
    """Substeps for one controller: 1 for the ideal-force baselines, else see ``substeps_for``."""
    if isinstance(ctrl, IdealForce):
        return 1
    return int(substeps_for(p, np.asarray(ctrl.K)[None], dt)[0])


#: Route codes of :func:`route_of`, beside RK4's substep count (> 0).
ROS2, ADAPTIVE, FLAGGED = -100, -200, -300


def route_of(sub: np.ndarray, stiff: str) -> np.ndarray:
    """Per member: its RK4 substep count, or ``ROS2``/``ADAPTIVE``; ``FLAGGED`` for the
    unstable and non-finite (sub < 0).  ``stiff`` decides only for the members beyond
    :data:`~jaxsusp.stepsize.MAX_SUBSTEPS` (sub = 0); those between
    :data:`RK4_SUBSTEP_LIMIT` and it take ROS2 whatever ``stiff`` says, as RK4 integrated
    them before, so that ``stiff="flag"`` flags no more members than it used to."""
    code = {"implicit": ROS2, "adaptive": ADAPTIVE, "flag": FLAGGED}[stiff]
    return np.where(sub < 0, FLAGGED, np.where(sub == 0, code, np.where(sub > RK4_SUBSTEP_LIMIT, ROS2, sub)))


def solver_for(route: int, axes: tuple = ()):
    """The integrator of route code ``route`` (RK4's ``axes``: its batch's vmap axis names)."""
    if route == ROS2:
        return Rosenbrock(ROSENBROCK_SUBSTEPS)
    if route == ADAPTIVE:
        return Adaptive()
    return RK4(int(route), REFINE, axes, refine_below=REFINE_BELOW)


def solver_histogram(p: PlantParams, K: Float[Array, "N 2 6"], dt: float = DEFAULT_DT,
                     plant_batched: bool = False, stiff: str = "implicit") -> dict[str, int]:
    """How :func:`jaxsusp.simulate.simulate_batch` would integrate N gain sets: counts per path, e.g.
    ``{"rk4x3": 4000, "rk4x12": 90, "ros2x8": 6, "unstable": 2}`` (``rk4xS``: RK4 with S
    substeps per sample; ``ros2xS``: the stiff path; ``adaptive``: Kvaerno5; ``unstable``,
    ``nonfinite``, ``too_stiff``: flagged, not integrated)."""
    K = np.asarray(K, dtype=float)
    sub = batch_substeps(p, K, dt, plant_batched)
    route = route_of(sub, stiff)
    finite = np.all(np.isfinite(K), axis=(1, 2))
    fixed = {ROS2: f"ros2x{ROSENBROCK_SUBSTEPS}", ADAPTIVE: "adaptive", FLAGGED: "too_stiff"}
    names = ["nonfinite" if not ok else "unstable" if s < 0 else fixed.get(int(r), f"rk4x{r}")
             for ok, s, r in zip(finite, sub, route)]
    keys, counts = np.unique(names, return_counts=True)
    rk4 = sorted((int(k[4:]), str(k), int(c)) for k, c in zip(keys, counts) if k.startswith("rk4x"))
    rest = [(str(k), int(c)) for k, c in zip(keys, counts) if not k.startswith("rk4x")]
    return {k: c for _, k, c in rk4} | dict(rest)


def batch_substeps(p: PlantParams, K: np.ndarray, dt: float, plant_batched: bool = False) -> np.ndarray:
    """Substeps per gain set ``(N,)`` over every plant of a stack: the stiffest plant sets the
    step; unstable (−1) or too stiff (0) on any plant decides the member."""
    # numpy leaves: the plant matrices are then built by numpy arithmetic, not by one JAX
    # dispatch per scalar operation (0.17 s a search generation, 7 plants, before)
    p = jax.tree_util.tree_map(np.asarray, p)
    plants = ([jax.tree_util.tree_map(lambda v, i=i: v[i], p) for i in range(leading(p))]
              if plant_batched else [p])
    per_plant = np.array([substeps_for(q, K, dt) for q in plants])
    worst = per_plant.min(axis=0)
    return np.where(worst <= 0, worst, per_plant.max(axis=0))


def leading(tree) -> int | None:
    """The leading axis' length of ``tree``'s first leaf (a stack's size); None for scalars."""
    leaves = [np.shape(v) for v in jax.tree_util.tree_leaves(tree)]
    return leaves[0][0] if leaves and len(leaves[0]) else None
