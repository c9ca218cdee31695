"""The same closed loop integrated by diffrax (adaptive step), for comparison and stiff cases.

The fixed-step RK4 path of :mod:`jaxsusp.simulate` is the fast default; this one uses
diffrax's adaptive solvers, an implicit one (Kvaerno5) for stiff gains, or an explicit one
(Tsit5).  The vector field is the very same :func:`jaxsusp.dynamics.vector_field`; the states
are saved on the sample grid and folded into the same metrics.  A run that hits ``max_steps``
is flagged, never returned as valid.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp

from .dynamics import observe, system, vector_field
from .metrics import (
    DEFAULT_DT, FLAG_STEP_FAILURE, Metrics, accumulate, check_horizon, finalize,
    init_accumulator,
)
from .roads import road_input

SOLVERS = {"kvaerno5": diffrax.Kvaerno5, "tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}


def run_adaptive(p, ctrl, road, dt, n_steps: int, solver: str = "kvaerno5", rtol=1e-8,
                 atol=1e-10, max_steps: int = 200_000):
    """(Metrics, states (n, 6), samples, accepted steps) of one run; pure, vmap from outside."""
    sys = system(p)
    term = diffrax.ODETerm(lambda t, x, _: vector_field(sys, ctrl, x, road_input(road, t)[1]))
    ts = dt * jnp.arange(1, n_steps + 1)
    sol = diffrax.diffeqsolve(
        term, SOLVERS[solver](), t0=0.0, t1=ts[-1], dt0=dt / 16, y0=jnp.zeros(6),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=False,
    )
    samples = jax.vmap(lambda x, t: observe(sys, ctrl, road, x, t))(sol.ys, ts)
    acc = jax.lax.scan(lambda a, s: (accumulate(a, s), None), init_accumulator(), samples)[0]
    failed = sol.result != diffrax.RESULTS.successful
    metrics = finalize(acc, n_steps, jnp.where(failed, FLAG_STEP_FAILURE, 0))
    return metrics, sol.ys, samples, sol.stats["num_steps"]


#: :func:`run_adaptive` compiled (the one-run entry point of this module and of ``simulate``).
run_adaptive_jit = jax.jit(run_adaptive, static_argnames=("n_steps", "solver", "max_steps"))


def simulate_diffrax(
    p, ctrl, road, duration: float = 5.0, dt: float = DEFAULT_DT, solver: str = "kvaerno5",
    rtol: float = 1e-8, atol: float = 1e-10, max_steps: int = 200_000,
) -> tuple[Metrics, jnp.ndarray]:
    """(Metrics, number of accepted steps) of one run by diffrax."""
    n = check_horizon(duration, dt)
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}: use one of {', '.join(SOLVERS)}")
    metrics, _, _, steps = run_adaptive_jit(p, ctrl, road, dt, n, solver, rtol, atol, max_steps)
    return metrics, steps
