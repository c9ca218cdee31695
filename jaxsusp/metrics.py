"""Per-run metrics (docs/metrics.md), folded sample by sample during integration.

Nothing per time step is stored unless a trajectory is asked for: the rollout folds each
sample into an *observer* (an ``eqx.Module`` with ``init``/``update``/``finalize``, see
:class:`Observer`).  :class:`MetricsObserver` carries an :class:`Accumulator` of sums, maxima
and counts, and the ISO 2631-1 W_k filter state, and finalises them into :class:`Metrics`
with flag bits (like diffrax's ``RESULTS``).  Samples are taken on the grid t_k = k·dt, k = 1…n.
"""

from __future__ import annotations

import abc
import functools
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .comfort import WkFilter, wk_discrete, wk_step
from .dynamics import Sample
from .errors import InputError

DEFAULT_DT = 1e-3  #: sample interval of metrics and trajectories [s]

#: Flag bits of :attr:`Metrics.flags`; any set bit makes a run invalid.
FLAG_NONFINITE = 1  #: a state or output became NaN or infinite
FLAG_SQRT_DOMAIN = 2  #: |F_a| reached P_s·A_s: the square root of (4) is not real
FLAG_TOO_STIFF = 4  #: too stiff for the fixed-step path and the implicit fallback was off
FLAG_STEP_FAILURE = 8  #: the adaptive (diffrax) integrator failed, e.g. ran out of steps
FLAG_UNSTABLE = 16  #: an unsaturated closed loop A(f) + B2·K_h(f) has an eigenvalue with Re ≥ 0
FLAG_TYRE_LIFT = 32  #: k_t·|z_u − z_r| exceeded the static load: the wheel left the road

FLAG_TEXT = {
    FLAG_NONFINITE: "non-finite state (diverged)",
    FLAG_SQRT_DOMAIN: "|F_a| reached Ps*As: model (4) invalid",
    FLAG_TOO_STIFF: "closed loop too stiff for the fixed-step path: not simulated",
    FLAG_STEP_FAILURE: "adaptive integrator failed (max steps or step-size collapse)",
    FLAG_UNSTABLE: "closed loop unstable at a T-S operating point: not simulated",
    FLAG_TYRE_LIFT: "tyre lift-off: dynamic tyre load above the static load, model (1) invalid",
}

#: Metric names in report order (plus the observed range of f and h1).
METRIC_NAMES = (
    "rms_accel", "wk_rms_accel", "peak_accel", "rms_zs", "peak_zs", "max_deflection",
    "rms_tyre_load", "peak_tyre_load", "rms_tyre_ratio", "tyre_lift_fraction", "max_force",
    "max_voltage", "saturation_fraction", "ts_violation", "cert_violation", "road_energy",
    "f_min", "f_max", "h1_min", "h1_max",
)


class Observer(eqx.Module):
    """A fold over the samples of one run: ``init() → acc``, ``update(acc, s) → acc``,
    ``finalize(acc, n, solver_flags) → result``.  Pure; the rollout calls it in its scan."""

    @abc.abstractmethod
    def init(self):
        ...

    @abc.abstractmethod
    def update(self, acc, s: Sample):
        ...

    @abc.abstractmethod
    def finalize(self, acc, n: int, solver_flags=0):
        ...


class Accumulator(NamedTuple):
    sum_accel2: jnp.ndarray
    sum_wk2: jnp.ndarray
    wk_state: jnp.ndarray  #: W_k filter state
    max_accel: jnp.ndarray
    sum_zs2: jnp.ndarray
    max_zs: jnp.ndarray
    max_deflection: jnp.ndarray
    sum_tyre2: jnp.ndarray
    max_tyre: jnp.ndarray
    sum_tyre_ratio2: jnp.ndarray
    n_tyre_lift: jnp.ndarray
    max_force: jnp.ndarray
    max_voltage: jnp.ndarray
    n_saturated: jnp.ndarray
    n_outside_ts: jnp.ndarray
    n_outside_cert: jnp.ndarray
    sum_w2: jnp.ndarray
    min_sqrt_arg: jnp.ndarray
    all_finite: jnp.ndarray
    f_min: jnp.ndarray
    f_max: jnp.ndarray
    h1_min: jnp.ndarray
    h1_max: jnp.ndarray


class Metrics(NamedTuple):
    """Metrics of one run (scalars) or a batch (arrays of one shape)."""

    rms_accel: jnp.ndarray  #: [m/s²]
    wk_rms_accel: jnp.ndarray  #: ISO 2631-1 W_k frequency-weighted RMS acceleration [m/s²]
    peak_accel: jnp.ndarray  #: [m/s²]
    rms_zs: jnp.ndarray  #: [m]
    peak_zs: jnp.ndarray  #: [m]
    max_deflection: jnp.ndarray  #: max |z_s − z_u| [m] (compare with the plant's rattle)
    rms_tyre_load: jnp.ndarray  #: rms k_t·x2 [N]
    peak_tyre_load: jnp.ndarray  #: max k_t·|x2| [N]
    rms_tyre_ratio: jnp.ndarray  #: rms dynamic tyre load / static load (m_s + m_u)·g
    tyre_lift_fraction: jnp.ndarray  #: share of samples with k_t·|x2| > static load
    max_force: jnp.ndarray  #: max |F_a| [N]
    max_voltage: jnp.ndarray  #: max |u| before saturation [V]
    saturation_fraction: jnp.ndarray  #: share of samples with |u| > u_lim
    ts_violation: jnp.ndarray  #: share of samples with |F_a| > force_region (800 N)
    cert_violation: jnp.ndarray  #: share with |F_a| > force_region or |u| > u_lim/ε
    road_energy: jnp.ndarray  #: ‖ż_r‖₂² over the horizon [m²/s] (sample sum × dt)
    f_min: jnp.ndarray  #: smallest f seen
    f_max: jnp.ndarray  #: largest f seen
    h1_min: jnp.ndarray
    h1_max: jnp.ndarray
    valid: jnp.ndarray  #: finite and inside the model's validity
    flags: jnp.ndarray  #: bitwise OR of FLAG_* (0 when valid)

    def to_dict(self, index=None) -> dict:
        """Plain-Python dict of one run (``index`` selects a batch member)."""
        out = {}
        for name, v in zip(self._fields, self):
            a = np.asarray(v)
            if index is not None:
                a = a[index]
            if name == "valid":
                out[name] = bool(a)
            elif name == "flags":
                out[name] = int(a)
                out["reason"] = flag_reason(int(a))
            else:
                x = float(a)
                out[name] = x if np.isfinite(x) else None
        return out


class MetricsObserver(Observer):
    """The metrics fold; ``wk`` is the W_k filter discretised for the sample interval ``dt``."""

    dt: float
    wk: WkFilter

    def __init__(self, dt: float = DEFAULT_DT):
        self.dt = float(dt)
        self.wk = wk_filter_for(self.dt)

    def init(self) -> Accumulator:
        z, zi = jnp.asarray(0.0), jnp.asarray(0)
        inf = jnp.asarray(jnp.inf)
        return Accumulator(
            sum_accel2=z, sum_wk2=z, wk_state=jnp.zeros(np.shape(self.wk.Ad)[0]), max_accel=z,
            sum_zs2=z, max_zs=z, max_deflection=z, sum_tyre2=z, max_tyre=z, sum_tyre_ratio2=z,
            n_tyre_lift=zi, max_force=z, max_voltage=z, n_saturated=zi, n_outside_ts=zi,
            n_outside_cert=zi, sum_w2=z, min_sqrt_arg=inf, all_finite=jnp.asarray(True),
            f_min=inf, f_max=-inf, h1_min=inf, h1_max=-inf,
        )

    def update(self, acc: Accumulator, s: Sample) -> Accumulator:
        """Fold one sample in.  NaN propagates through sums and maxima, and clears ``all_finite``."""
        finite = s.finite & jnp.isfinite(s.accel) & jnp.isfinite(s.voltage)
        wk_state, wk_accel = wk_step(acc.wk_state, s.accel, self.wk)
        return Accumulator(
            sum_accel2=acc.sum_accel2 + s.accel**2,
            sum_wk2=acc.sum_wk2 + wk_accel**2,
            wk_state=wk_state,
            max_accel=jnp.maximum(acc.max_accel, jnp.abs(s.accel)),
            sum_zs2=acc.sum_zs2 + s.zs**2,
            max_zs=jnp.maximum(acc.max_zs, jnp.abs(s.zs)),
            max_deflection=jnp.maximum(acc.max_deflection, jnp.abs(s.deflection)),
            sum_tyre2=acc.sum_tyre2 + s.tyre_load**2,
            max_tyre=jnp.maximum(acc.max_tyre, jnp.abs(s.tyre_load)),
            sum_tyre_ratio2=acc.sum_tyre_ratio2 + s.tyre_ratio**2,
            n_tyre_lift=acc.n_tyre_lift + s.tyre_lift.astype(int),
            max_force=jnp.maximum(acc.max_force, jnp.abs(s.force)),
            max_voltage=jnp.maximum(acc.max_voltage, jnp.abs(s.voltage)),
            n_saturated=acc.n_saturated + s.saturated.astype(int),
            n_outside_ts=acc.n_outside_ts + s.outside_ts.astype(int),
            n_outside_cert=acc.n_outside_cert + s.outside_cert.astype(int),
            sum_w2=acc.sum_w2 + s.road_velocity**2,
            min_sqrt_arg=jnp.minimum(acc.min_sqrt_arg, s.sqrt_arg),
            all_finite=acc.all_finite & finite,
            f_min=jnp.minimum(acc.f_min, s.f),
            f_max=jnp.maximum(acc.f_max, s.f),
            h1_min=jnp.minimum(acc.h1_min, s.h1),
            h1_max=jnp.maximum(acc.h1_max, s.h1),
        )

    def finalize(self, acc: Accumulator, n: int, solver_flags=0) -> Metrics:
        """Metrics over ``n`` samples; ``solver_flags`` (e.g. a step failure) are ORed in."""
        flags = (
            jnp.where(acc.all_finite, 0, FLAG_NONFINITE)
            | jnp.where(acc.min_sqrt_arg > 0, 0, FLAG_SQRT_DOMAIN)
            | jnp.where(acc.n_tyre_lift > 0, FLAG_TYRE_LIFT, 0)
            | solver_flags
        )
        return Metrics(
            rms_accel=jnp.sqrt(acc.sum_accel2 / n),
            wk_rms_accel=jnp.sqrt(acc.sum_wk2 / n),
            peak_accel=acc.max_accel,
            rms_zs=jnp.sqrt(acc.sum_zs2 / n),
            peak_zs=acc.max_zs,
            max_deflection=acc.max_deflection,
            rms_tyre_load=jnp.sqrt(acc.sum_tyre2 / n),
            peak_tyre_load=acc.max_tyre,
            rms_tyre_ratio=jnp.sqrt(acc.sum_tyre_ratio2 / n),
            tyre_lift_fraction=acc.n_tyre_lift / n,
            max_force=acc.max_force,
            max_voltage=acc.max_voltage,
            saturation_fraction=acc.n_saturated / n,
            ts_violation=acc.n_outside_ts / n,
            cert_violation=acc.n_outside_cert / n,
            road_energy=acc.sum_w2 * self.dt,
            f_min=acc.f_min,
            f_max=acc.f_max,
            h1_min=acc.h1_min,
            h1_max=acc.h1_max,
            valid=flags == 0,
            flags=flags,
        )


@functools.lru_cache(maxsize=8)
def wk_filter_for(dt: float) -> WkFilter:
    """The W_k filter for ``dt`` as numpy (a matrix exponential: computed once per dt)."""
    return WkFilter(*(np.asarray(m, float) for m in wk_discrete(dt)))


def flagged_metrics(shape, flags) -> Metrics:
    """NaN metrics for members that are not integrated; ``flags`` broadcasts to ``shape``."""
    nan = np.full(shape, np.nan)
    return Metrics(*([nan] * len(METRIC_NAMES)), valid=np.zeros(shape, bool),
                   flags=np.broadcast_to(np.asarray(flags), shape).copy())


#: Most samples one run may ask for: an hour at 1 ms.  Memory does not grow with the horizon
#: (the rollout folds samples), but time does: ~1e9 samples (``--duration 1e6``) would run for
#: days, so such a request is refused up front with its size instead of starting.
MAX_SAMPLES = 3_600_000


def check_horizon(duration: float, dt: float) -> int:
    """Number of samples n = duration/dt; :class:`InputError` unless 0 < dt <= duration and
    n ≤ :data:`MAX_SAMPLES`."""
    if not (np.isfinite(duration) and duration > 0):
        raise InputError(f"duration must be a positive number of seconds, got {duration}")
    if not (np.isfinite(dt) and 0 < dt <= duration):
        raise InputError(f"dt must be in (0, duration], got {dt}")
    n = duration / dt
    if n > MAX_SAMPLES:
        raise InputError(f"duration {duration:g} s at dt {dt:g} s needs {n:.3g} samples; one run takes at "
                         f"most {MAX_SAMPLES:.3g} ({MAX_SAMPLES * dt:g} s at this dt): split the horizon")
    return int(round(n))


def flag_reason(flags: int) -> str:
    """Human-readable reason for a flag word ('' when valid)."""
    return "; ".join(text for bit, text in FLAG_TEXT.items() if flags & bit)
