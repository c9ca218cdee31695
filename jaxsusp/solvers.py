"""Integrators as data, in the way diffrax's solvers are: the rollout reads which one to use.

* :class:`RK4`: classical fixed-step Runge–Kutta 4 with ``substeps`` steps per sample interval
  (chosen per gain set from the closed-loop spectra: :mod:`jaxsusp.stepsize`).  A Python int
  is static (the substep loop is unrolled, and ``jax.grad`` goes through it); a JAX integer is
  traced, so that one compiled program serves every substep count (forward only).
* :class:`Adaptive`: one of diffrax's adaptive solvers, by default the implicit Kvaerno5 for
  gain sets too stiff for RK4 (closed-loop poles near −1e7 s⁻¹), with error control.

Both are pytrees (``eqx.Module``); under ``eqx.filter_jit`` their Python fields are static.
"""

from __future__ import annotations

import equinox as eqx
import jax



class RK4(eqx.Module):
    """Fixed-step RK4 at h = dt / ``substeps``."""

    substeps: int | jax.Array = 1


class Adaptive(eqx.Module):
    """A diffrax solver with a PID step-size controller; states saved on the sample grid."""

    method: str = "kvaerno5"  #: kvaerno5 (implicit, stiff) | tsit5 | dopri8 (explicit)
    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 200_000  #: a run that needs more is flagged, never returned as valid


def rk4_step(field, x, h, w0, wm, w1):
    """One RK4 step of ``ẋ = field(x, w)`` with step ``h`` [s], given the road velocity at the
    step's start, middle and end [m/s]."""
    k1 = field(x, w0)
    k2 = field(x + 0.5 * h * k1, wm)
    k3 = field(x + 0.5 * h * k2, wm)
    k4 = field(x + h * k3, w1)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def diffrax_solver(method: str):
    """The diffrax solver class of ``method`` (diffrax is imported only when needed)."""
    import diffrax

    solvers = {"kvaerno5": diffrax.Kvaerno5, "tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}
    if method not in solvers:
        from .errors import InputError

        raise InputError(f"unknown adaptive method {method!r}: use {', '.join(solvers)}")
    return solvers[method]()
