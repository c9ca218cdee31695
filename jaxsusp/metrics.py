"""Per-run metrics of SPEC §4, accumulated sample by sample during integration.

Nothing per time step is stored unless a trajectory is asked for: the scan carries an
:class:`Accumulator` of sums, maxima and counts, and :func:`finalize` turns it into
:class:`Metrics`.  Samples are taken on the uniform grid t_k = k·dt, k = 1…n.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import InputError

DEFAULT_DT = 1e-3  #: sample interval of metrics and trajectories [s]

#: Flag bits of :attr:`Metrics.flags`; any set bit makes a run invalid.
FLAG_NONFINITE = 1  #: a state or output became NaN or infinite
FLAG_SQRT_DOMAIN = 2  #: |F_a| reached P_s·A_s: the square root of (4) is not real
FLAG_TOO_STIFF = 4  #: too stiff for the fixed-step path and the implicit fallback was off
FLAG_STEP_FAILURE = 8  #: the adaptive (diffrax) integrator failed, e.g. ran out of steps
FLAG_UNSTABLE = 16  #: an unsaturated closed loop A(f) + B2·K_h(f) has an eigenvalue with Re ≥ 0

FLAG_TEXT = {
    FLAG_NONFINITE: "non-finite state (diverged)",
    FLAG_SQRT_DOMAIN: "|F_a| reached Ps*As: model (4) invalid",
    FLAG_TOO_STIFF: "closed loop too stiff for the fixed-step path: not simulated",
    FLAG_STEP_FAILURE: "adaptive integrator failed (max steps or step-size collapse)",
    FLAG_UNSTABLE: "closed loop unstable at a T-S operating point: not simulated",
}

#: Metric names in report order (SPEC §4 plus the observed range of f and h1).
METRIC_NAMES = (
    "rms_accel", "peak_accel", "rms_zs", "peak_zs", "max_deflection", "rms_tyre_load",
    "max_force", "max_voltage", "saturation_fraction", "ts_violation", "f_min", "f_max",
    "h1_min", "h1_max",
)


class Sample(NamedTuple):
    """Outputs at one sample instant (scalars, or arrays of any shape under vmap)."""

    accel: jnp.ndarray  #: sprung-mass acceleration C x [m/s²]
    zs: jnp.ndarray  #: sprung displacement x1 + x2 + z_r [m]
    deflection: jnp.ndarray  #: x1 [m]
    tyre_load: jnp.ndarray  #: k_t·x2 [N]
    force: jnp.ndarray  #: actuator force [N]
    voltage: jnp.ndarray  #: commanded voltage before saturation [V]
    saturated: jnp.ndarray  #: |u| > u_lim
    outside_ts: jnp.ndarray  #: |F_a| > force_region
    sqrt_arg: jnp.ndarray  #: P_s − |F_a|/A_s: the model is valid while it is positive [Pa]
    f: jnp.ndarray  #: nonlinearity (4)
    h1: jnp.ndarray  #: membership h1
    finite: jnp.ndarray  #: all states finite


class Accumulator(NamedTuple):
    sum_accel2: jnp.ndarray
    max_accel: jnp.ndarray
    sum_zs2: jnp.ndarray
    max_zs: jnp.ndarray
    max_deflection: jnp.ndarray
    sum_tyre2: jnp.ndarray
    max_force: jnp.ndarray
    max_voltage: jnp.ndarray
    n_saturated: jnp.ndarray
    n_outside_ts: jnp.ndarray
    min_sqrt_arg: jnp.ndarray
    all_finite: jnp.ndarray
    f_min: jnp.ndarray
    f_max: jnp.ndarray
    h1_min: jnp.ndarray
    h1_max: jnp.ndarray


def init_accumulator() -> Accumulator:
    z = jnp.asarray(0.0)
    return Accumulator(
        z, z, z, z, z, z, z, z, jnp.asarray(0), jnp.asarray(0),
        jnp.asarray(jnp.inf), jnp.asarray(True),
        jnp.asarray(jnp.inf), jnp.asarray(-jnp.inf), jnp.asarray(jnp.inf), jnp.asarray(-jnp.inf),
    )


def accumulate(acc: Accumulator, s: Sample) -> Accumulator:
    """Fold one sample in.  NaN propagates through sums and maxima, and clears ``all_finite``."""
    finite = s.finite & jnp.isfinite(s.accel) & jnp.isfinite(s.voltage)
    return Accumulator(
        sum_accel2=acc.sum_accel2 + s.accel**2,
        max_accel=jnp.maximum(acc.max_accel, jnp.abs(s.accel)),
        sum_zs2=acc.sum_zs2 + s.zs**2,
        max_zs=jnp.maximum(acc.max_zs, jnp.abs(s.zs)),
        max_deflection=jnp.maximum(acc.max_deflection, jnp.abs(s.deflection)),
        sum_tyre2=acc.sum_tyre2 + s.tyre_load**2,
        max_force=jnp.maximum(acc.max_force, jnp.abs(s.force)),
        max_voltage=jnp.maximum(acc.max_voltage, jnp.abs(s.voltage)),
        n_saturated=acc.n_saturated + s.saturated.astype(int),
        n_outside_ts=acc.n_outside_ts + s.outside_ts.astype(int),
        min_sqrt_arg=jnp.minimum(acc.min_sqrt_arg, s.sqrt_arg),
        all_finite=acc.all_finite & finite,
        f_min=jnp.minimum(acc.f_min, s.f),
        f_max=jnp.maximum(acc.f_max, s.f),
        h1_min=jnp.minimum(acc.h1_min, s.h1),
        h1_max=jnp.maximum(acc.h1_max, s.h1),
    )


class Metrics(NamedTuple):
    """SPEC §4 metrics of one run (scalars) or a batch (arrays of one shape)."""

    rms_accel: jnp.ndarray  #: [m/s²]
    peak_accel: jnp.ndarray  #: [m/s²]
    rms_zs: jnp.ndarray  #: [m]
    peak_zs: jnp.ndarray  #: [m]
    max_deflection: jnp.ndarray  #: max |x1| [m]
    rms_tyre_load: jnp.ndarray  #: rms k_t·x2 [N]
    max_force: jnp.ndarray  #: max |F_a| [N]
    max_voltage: jnp.ndarray  #: max |u| before saturation [V]
    saturation_fraction: jnp.ndarray  #: share of samples with |u| > u_lim
    ts_violation: jnp.ndarray  #: share of samples with |F_a| > 800 N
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


def finalize(acc: Accumulator, n: int, extra_flags=0) -> Metrics:
    """Metrics from an accumulator over ``n`` samples; ``extra_flags`` are ORed in."""
    flags = (
        jnp.where(acc.all_finite, 0, FLAG_NONFINITE)
        | jnp.where(acc.min_sqrt_arg > 0, 0, FLAG_SQRT_DOMAIN)
        | extra_flags
    )
    return Metrics(
        rms_accel=jnp.sqrt(acc.sum_accel2 / n),
        peak_accel=acc.max_accel,
        rms_zs=jnp.sqrt(acc.sum_zs2 / n),
        peak_zs=acc.max_zs,
        max_deflection=acc.max_deflection,
        rms_tyre_load=jnp.sqrt(acc.sum_tyre2 / n),
        max_force=acc.max_force,
        max_voltage=acc.max_voltage,
        saturation_fraction=acc.n_saturated / n,
        ts_violation=acc.n_outside_ts / n,
        f_min=acc.f_min,
        f_max=acc.f_max,
        h1_min=acc.h1_min,
        h1_max=acc.h1_max,
        valid=flags == 0,
        flags=flags,
    )


def check_horizon(duration: float, dt: float) -> int:
    """Number of samples n = duration/dt; :class:`InputError` unless 0 < dt <= duration."""
    if not (np.isfinite(duration) and duration > 0):
        raise InputError(f"duration must be a positive number of seconds, got {duration}")
    if not (np.isfinite(dt) and 0 < dt <= duration):
        raise InputError(f"dt must be in (0, duration], got {dt}")
    return int(round(duration / dt))


def flag_reason(flags: int) -> str:
    """Human-readable reason for a flag word ('' when valid)."""
    return "; ".join(text for bit, text in FLAG_TEXT.items() if flags & bit)
