"""The nonlinear loop's frequency response, measured: stepped sines through the simulator.

For each road amplitude a [m] and frequency f [Hz] the car drives over z_r = a·sin(2πft)
from x(0) = 0 (one :class:`~jaxsusp.roads.Road` of one sinusoid), with the package's rollout
engine and RK4 step choice; after a settling time the first harmonic of each output is fitted
by least squares on [sin 2πft, cos 2πft, 1, t] over a window of whole periods (an observer
fold, so no time history is stored); the constant and the trend absorb what is left of a slow
start-up transient (designs a search returns have poles as slow as −0.1 s⁻¹).  The gain is that harmonic's amplitude over a.  Where the
valve saturates, the force leaves the T-S region, or the square root of (4) varies, the
measured gain departs from the linearisation (:mod:`jaxsusp.linear`); at small amplitude the
two agree.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import Controller, FuzzyPDC
from .dynamics import Sample
from .errors import InputError
from .metrics import Observer
from .params import PlantParams
from .roads import Road, stack_roads
from .rollout import rollout
from .solvers import RK4, Adaptive

#: Sample fields of the five outputs of :data:`jaxsusp.linear.OUTPUTS`, in that order.
FIELDS = ("accel", "deflection", "tyre_load", "force", "voltage")


class HarmonicAcc(NamedTuple):
    k: jnp.ndarray  #: samples seen
    gram: jnp.ndarray  #: (4, 4) Σ φφᵀ over the window, φ = [sin, cos, 1, t − t_start]
    rhs: jnp.ndarray  #: (4, 5) Σ φ yᵀ
    n_saturated: jnp.ndarray  #: window samples with |u| > u_lim
    min_sqrt_arg: jnp.ndarray  #: smallest P_s − |F_a|/A_s [Pa]
    valid: jnp.ndarray  #: finite and the tyre on the road throughout


class HarmonicObserver(Observer):
    """Least-squares first harmonic at angular frequency ``omega`` [rad/s] of the samples
    after index ``start`` (samples at t_k = k·dt, k = 1…n).  Array fields batch with vmap."""

    omega: jnp.ndarray
    start: jnp.ndarray
    dt: float = eqx.field(static=True)

    def init(self):
        return HarmonicAcc(jnp.asarray(0), jnp.zeros((4, 4)), jnp.zeros((4, 5)), jnp.asarray(0),
                           jnp.asarray(jnp.inf), jnp.asarray(True))

    def update(self, acc: HarmonicAcc, s: Sample):
        k = acc.k + 1
        t = k * self.dt
        on = (k > self.start).astype(float)
        phi = jnp.array([jnp.sin(self.omega * t), jnp.cos(self.omega * t), 1.0, (k - self.start) * self.dt]) * on
        y = jnp.stack([getattr(s, f) for f in FIELDS])
        return HarmonicAcc(k, acc.gram + jnp.outer(phi, phi), acc.rhs + jnp.outer(phi, y),
                           acc.n_saturated + (s.saturated & (on > 0)), jnp.minimum(acc.min_sqrt_arg, s.sqrt_arg),
                           acc.valid & s.finite & ~s.tyre_lift)

    def finalize(self, acc: HarmonicAcc, n: int, solver_flags=0):
        coef = jnp.linalg.solve(acc.gram, acc.rhs)
        amp = jnp.hypot(coef[0], coef[1])
        valid = acc.valid & (acc.min_sqrt_arg > 0) & (solver_flags == 0)
        return amp, acc.n_saturated / (n - self.start), valid


class SineResponse(NamedTuple):
    """Measured gains from road displacement; arrays of shape (A, F)."""

    amplitude: np.ndarray  #: (A,) road amplitudes [m]
    frequency_hz: np.ndarray  #: (F,)
    gains: dict  #: output name → (A, F) |first harmonic| / a, units of jaxsusp.linear.GAIN_UNITS
    saturation_fraction: np.ndarray  #: (A, F) share of the window with |u| > u_lim
    valid: np.ndarray  #: (A, F) the run stayed finite, inside the model, tyre on the road


@partial(jax.jit, static_argnames=("solver", "n_steps", "dt"))
def _run(p, ctrl, road, omega, start, solver, n_steps, dt):
    def one(road, omega, start):
        return rollout(p, ctrl, road, solver, HarmonicObserver(omega, start, dt), n_steps, dt)[0]

    return jax.vmap(one)(road, omega, start)


def settling_time(p: PlantParams, ctrl: Controller, decades: float = 7.0, lo: float = 2.0, hi: float = 20.0) -> float:
    """Seconds for the slowest mode of the linearised loop to decay by e^``decades`` [s].

    Measured for paper24: its slowest pole is −0.95 s⁻¹ (an over-damped body mode), so the
    start-up transient needs ~7 s to fall below 0.1 % of its size; passive needs ~5 s.
    """
    from .linear import loop_matrices

    rate = -np.max(np.linalg.eigvals(loop_matrices(p, ctrl)[0]).real)
    if not rate > 0:
        raise InputError("the linearised loop is not stable: no steady sine response to measure")
    return float(np.clip(decades / rate, lo, hi))


def sine_response(p: PlantParams, ctrl: Controller, frequency_hz, amplitudes, dt: float = 1e-3,
                  cycles: float = 4.0, min_window: float = 1.0, settle: float | None = None) -> SineResponse:
    """Stepped-sine gains of the (nonlinear) loop for every amplitude × frequency.

    ``frequency_hz`` (F,) in (0, 1/(10·dt)]; ``amplitudes`` (A,) [m], positive.  The window is
    ``cycles`` periods, at least ``min_window`` seconds; all runs share one horizon,
    settle + the longest window.  One jit(vmap) call of the rollout over the A·F roads.
    """
    from .simulate import substeps_of

    f = np.atleast_1d(np.asarray(frequency_hz, float))
    a = np.atleast_1d(np.asarray(amplitudes, float))
    if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f <= 0) or np.any(f > 0.1 / dt):
        raise InputError(f"stepped-sine frequencies must lie in (0, {0.1 / dt:g}] Hz (10 samples a period)")
    if a.size == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise InputError("road amplitudes must be positive numbers [m]")
    settle = settling_time(p, ctrl) if settle is None else float(settle)
    window = np.maximum(cycles / f, min_window)
    window = np.ceil(window * f) / f  # whole periods
    n = int(np.ceil((settle + window.max()) / dt))
    sub = substeps_of(p, ctrl, dt)
    if sub < 0:
        raise InputError("the closed loop is unstable: no steady sine response to measure")
    solver = RK4(sub) if sub > 0 else Adaptive()
    F, A = np.meshgrid(f, a)  # (A, F)
    road = stack_roads([Road(jnp.array([ai]), jnp.array([fi]), jnp.zeros(1)) for ai, fi in zip(A.ravel(), F.ravel())])
    start = np.broadcast_to(n - np.round(window / dt).astype(int), A.shape).reshape(-1)
    amp, sat, valid = _run(p, ctrl, road, jnp.asarray(2 * np.pi * F.reshape(-1)), jnp.asarray(start),
                           solver, n, float(dt))
    amp = np.asarray(amp).reshape(A.shape + (len(FIELDS),)) / A[..., None]
    from .linear import OUTPUTS

    gains = {name: amp[..., i] for i, name in enumerate(OUTPUTS)}
    if not isinstance(ctrl, FuzzyPDC):
        gains["voltage"] = np.zeros(A.shape)
    return SineResponse(a, f, gains, np.asarray(sat).reshape(A.shape), np.asarray(valid).reshape(A.shape))
