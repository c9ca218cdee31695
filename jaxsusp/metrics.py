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

from .comfort import WkFilter, wk_discrete
from .dynamics import Sample
from .errors import InputError
from .terms import term_sum

DEFAULT_DT = 1e-3  #: sample interval of metrics and trajectories [s]

#: Flag bits of :attr:`Metrics.flags`; any set bit makes a run invalid.
FLAG_NONFINITE = 1  #: a state or output became NaN or infinite
FLAG_SQRT_DOMAIN = 2  #: |F_a| reached P_s·A_s: the square root of (4) is not real
FLAG_TOO_STIFF = 4  #: too stiff for the fixed-step path and the implicit fallback was off
FLAG_STEP_FAILURE = 8  #: the adaptive (diffrax) integrator failed, e.g. ran out of steps
FLAG_UNSTABLE = 16  #: an unsaturated closed loop A(f) + B2·K_h(f) has an eigenvalue with Re ≥ 0
FLAG_TYRE_LIFT = 32  #: k_t·|z_u − z_r| exceeded the static load: the wheel left the road
#: the stiff path's step is too coarse for this run: ROS2's error estimate of the voltage
#: reached u_lim in some step (:class:`jaxsusp.solvers.Rosenbrock`)
FLAG_STIFF_STEP = 64

FLAG_TEXT = {
    FLAG_NONFINITE: "non-finite state (diverged)",
    FLAG_SQRT_DOMAIN: "|F_a| reached Ps*As: model (4) invalid",
    FLAG_TOO_STIFF: "closed loop too stiff for the fixed-step path: not simulated",
    FLAG_STEP_FAILURE: "adaptive integrator failed (max steps or step-size collapse)",
    FLAG_UNSTABLE: "closed loop unstable at a T-S operating point: not simulated",
    FLAG_TYRE_LIFT: "tyre lift-off: dynamic tyre load above the static load, model (1) invalid",
    FLAG_STIFF_STEP: "stiff path not converged: its voltage error estimate reached u_lim (saturation and peaks unreliable)",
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


#: What :class:`Accumulator` holds, in order: sums of squares, peaks (maxima; a minimum is
#: kept as the maximum of the negated value) and counts of samples.
SUMS = ("accel2", "wk2", "zs2", "tyre2", "tyre_ratio2", "w2")
PEAKS = ("accel", "zs", "deflection", "tyre", "force", "voltage", "f_max", "h1_max",
         "neg_sqrt_arg", "neg_f_min", "neg_h1_min")
COUNTS = ("tyre_lift", "saturated", "outside_ts", "outside_cert")


class Accumulator(NamedTuple):
    """The running sums, peaks and counts of one run, one scalar each, grouped by kind in
    tuples (names: :data:`SUMS`, :data:`PEAKS`, :data:`COUNTS`).

    Why scalars and not an array per kind: under ``jax.vmap`` an array per kind is an (N, k)
    carry, and XLA on a CPU folded each sample into it with a kernel that interleaves k
    columns into rows (the peaks' was the costliest kernel of a sample interval in a
    ``jax.profiler`` trace).  As scalars each is a contiguous (N,) array and a kernel of its
    own: 4096 paper24-like sets on road (25), best of 3, four interleaved rounds, 2913–3019
    against 2723–2790 design-sims/s in float64 and 4832–5755 (three of four above 5600)
    against 4417–4696 in float32; a search generation (24 sets on ``train``) 0.27 s either way.  (Packed was the faster form when
    the RK4 stages were a matrix product: 23 separate scalars then cost as much as 4
    vector-field evaluations per sample, at N = 1024.)  The W_k filter's state stays an
    array (as scalars: no faster).  NaN propagates through sums and maxima.
    """

    sums: tuple  #: len(SUMS) float scalars
    peaks: tuple  #: len(PEAKS) float scalars, from −inf
    counts: tuple  #: len(COUNTS) int scalars
    wk_state: jnp.ndarray  #: W_k filter state (n,)
    all_finite: jnp.ndarray

    def get(self, name: str):
        """One entry by its name (a minimum by its ``neg_`` name, negated back)."""
        for names, arr in ((SUMS, self.sums), (PEAKS, self.peaks), (COUNTS, self.counts)):
            if name in names:
                return arr[names.index(name)]
        if "neg_" + name in PEAKS:
            return -self.peaks[PEAKS.index("neg_" + name)]
        raise KeyError(name)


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
        # Peaks start at 0 for magnitudes and at −inf for the signed extremes (f, h1, and the
        # negated minima).
        start = [0.0] * 6 + [-np.inf] * 5
        return Accumulator(
            sums=tuple(jnp.zeros(()) for _ in SUMS), peaks=tuple(jnp.asarray(v) for v in start),
            counts=tuple(jnp.zeros((), int) for _ in COUNTS),
            wk_state=jnp.zeros(np.shape(self.wk.Ad)[0]), all_finite=jnp.asarray(True),
        )

    def update(self, acc: Accumulator, s: Sample) -> Accumulator:
        """Fold one sample in.  NaN propagates through sums and maxima, and clears ``all_finite``."""
        finite = s.finite & jnp.isfinite(s.accel) & jnp.isfinite(s.voltage)
        wk_state, wk_accel = _wk_step(acc.wk_state, s.accel, self.wk)
        sums = (s.accel**2, wk_accel**2, s.zs**2, s.tyre_load**2, s.tyre_ratio**2,
                s.road_velocity**2)
        peaks = (jnp.abs(s.accel), jnp.abs(s.zs), jnp.abs(s.deflection), jnp.abs(s.tyre_load),
                 jnp.abs(s.force), jnp.abs(s.voltage), s.f, s.h1, -s.sqrt_arg, -s.f, -s.h1)
        counts = (s.tyre_lift, s.saturated, s.outside_ts, s.outside_cert)
        return Accumulator(
            sums=tuple(a + b for a, b in zip(acc.sums, sums)),
            peaks=tuple(jnp.maximum(a, b) for a, b in zip(acc.peaks, peaks)),
            counts=tuple(a + b.astype(a.dtype) for a, b in zip(acc.counts, counts)),
            wk_state=wk_state, all_finite=acc.all_finite & finite,
        )

    def finalize(self, acc: Accumulator, n: int, solver_flags=0) -> Metrics:
        """Metrics over ``n`` samples; ``solver_flags`` (e.g. a step failure) are ORed in."""
        g = acc.get
        flags = (
            jnp.where(acc.all_finite, 0, FLAG_NONFINITE)
            | jnp.where(g("sqrt_arg") > 0, 0, FLAG_SQRT_DOMAIN)
            | jnp.where(g("tyre_lift") > 0, FLAG_TYRE_LIFT, 0)
            | solver_flags
        )
        return Metrics(
            rms_accel=jnp.sqrt(g("accel2") / n),
            wk_rms_accel=jnp.sqrt(g("wk2") / n),
            peak_accel=g("accel"),
            rms_zs=jnp.sqrt(g("zs2") / n),
            peak_zs=g("zs"),
            max_deflection=g("deflection"),
            rms_tyre_load=jnp.sqrt(g("tyre2") / n),
            peak_tyre_load=g("tyre"),
            rms_tyre_ratio=jnp.sqrt(g("tyre_ratio2") / n),
            tyre_lift_fraction=g("tyre_lift") / n,
            max_force=g("force"),
            max_voltage=g("voltage"),
            saturation_fraction=g("saturated") / n,
            ts_violation=g("outside_ts") / n,
            cert_violation=g("outside_cert") / n,
            road_energy=g("w2") * self.dt,
            f_min=g("f_min"),
            f_max=g("f_max"),
            h1_min=g("h1_min"),
            h1_max=g("h1_max"),
            valid=flags == 0,
            flags=flags,
        )


def _wk_step(state, a_k, filt: WkFilter):
    """One sample of the W_k filter, as :func:`jaxsusp.comfort.wk_step`: (state (n,),
    a_k [m/s²]) -> (new state (n,), weighted a_k), its matrix products written as sums of
    scalar products with the filter's (numpy, constant) entries, exact zeros left out: under
    ``jax.vmap`` ``Ad @ state`` is a batched dot, a kernel of its own on a CPU, per sample."""
    Ad, Bd, Cd, Dd = (np.asarray(m) for m in filt)

    def row(coef, extra):
        return term_sum([extra] + [float(coef[j]) * state[j] for j in np.flatnonzero(coef)])

    y = row(Cd, float(Dd) * a_k)
    return jnp.stack([row(Ad[i], float(Bd[i]) * a_k) for i in range(Ad.shape[0])]), y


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
