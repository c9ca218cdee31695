"""ISO 2631-1 W_k frequency weighting (vertical, seated) and comfort labels.

W_k(s) = H_h(s)·H_l(s)·H_t(s)·H_s(s), with ω_i = 2π f_i:

* band limit, 2nd-order Butterworth (Q = 1/√2): high-pass H_h = s²/(s² + ω1 s/Q + ω1²) at
  f1 = 0.4 Hz and low-pass H_l = ω2²/(s² + ω2 s/Q + ω2²) at f2 = 100 Hz;
* acceleration–velocity transition H_t = (1 + s/ω3)/(1 + s/(Q4 ω4) + s²/ω4²),
  f3 = f4 = 12.5 Hz, Q4 = 0.63;
* upward step H_s = (1 + s/(Q5 ω5) + s²/ω5²)/(1 + s/(Q6 ω6) + s²/ω6²)·(ω5/ω6)², f5 = 2.37 Hz,
  Q5 = 0.91, f6 = 3.35 Hz, Q6 = 0.91.  The factor (ω5/ω6)² makes the step's gain 1 at high
  frequency and ≈ 0.5 at low frequency; normalising it to 1 at low frequency instead doubles
  the whole curve (1 Hz would read ≈ 0.96 instead of the standard's 0.482).

The numerator has degree 5 and the denominator degree 8, so W_k is strictly proper (D = 0) and
rolls off as f⁻³ above 100 Hz.  Input: acceleration [m/s²]; output: weighted acceleration
[m/s²].  The JAX parts run in float64 only if ``jax_enable_x64`` is on.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

_TWO_PI = 2.0 * np.pi
_Q_BW = 1.0 / np.sqrt(2.0)  # Butterworth pole quality factor of the band limits
F1, F2 = 0.4, 100.0  # band-limit corners [Hz]
F3, F4, Q4 = 12.5, 12.5, 0.63  # a-v transition
F5, Q5, F6, Q6 = 2.37, 0.91, 3.35, 0.91  # upward step

DEFAULT_DT = 1e-3  #: default sample interval [s]


def _sections() -> list[tuple[np.ndarray, float, float]]:
    """The four second-order sections as (b, ω0, Q): b·[s², s, 1] / (s² + ω0 s/Q + ω0²).

    Every denominator is monic in s², so one realisation routine serves all four.
    """
    w1, w2, w3, w4, w5, w6 = (_TWO_PI * f for f in (F1, F2, F3, F4, F5, F6))
    return [
        (np.array([1.0, 0.0, 0.0]), w1, _Q_BW),  # high-pass band limit
        (np.array([0.0, 0.0, w2**2]), w2, _Q_BW),  # low-pass band limit
        # a-v transition, multiplied through by ω4²: (ω4²/ω3) s + ω4²
        (np.array([0.0, w4**2 / w3, w4**2]), w4, Q4),
        # upward step, multiplied through by ω6² and times (ω5/ω6)²: s² + ω5 s/Q5 + ω5²
        (np.array([1.0, w5 / Q5, w5**2]), w6, Q6),
    ]


def wk_magnitude(f_hz) -> np.ndarray:
    """|W_k(j2πf)| (dimensionless) for frequencies ``f_hz`` [Hz], any shape; same shape out.

    Evaluated directly from the factored formula (not from the state-space model), so it can
    serve as an independent reference for it.
    """
    s = 1j * _TWO_PI * np.asarray(f_hz, dtype=np.float64)
    h = np.ones_like(s)
    for b, w0, q in _sections():
        h = h * (b[0] * s**2 + b[1] * s + b[2]) / (s**2 + w0 / q * s + w0**2)
    return np.abs(h)


def _biquad_ss(b, w0, q):
    """Real 2-state realisation of b·[s², s, 1]/(s² + ω0 s/Q + ω0²).

    States x1 = ω0²·X, x2 = s·X·ω0 with X = U/den: the companion form scaled by ω0, so that
    A = ω0·[[0, 1], [-1, -1/Q]] has entries of one size (the plain companion form mixes 1 with
    ω0² ≈ 4e5 for the 100 Hz section) and both states have the same size at resonance.
    """
    a = w0 * np.array([[0.0, 1.0], [-1.0, -1.0 / q]])
    bb = np.array([0.0, w0])
    # y = b0 s²X + b1 sX + b2 X with s²X = U - (ω0/Q) sX - ω0² X
    c = np.array([(b[2] - b[0] * w0**2) / w0**2, (b[1] - b[0] * w0 / q) / w0])
    return a, bb, c, float(b[0])


@functools.lru_cache(maxsize=None)
def _wk_state_space_cached():
    a = np.zeros((0, 0))
    bv, cv, d = np.zeros(0), np.zeros(0), 1.0
    # Series connection: the next section's input is the cascade's output so far,
    # u_i = C x + D u.
    for sec in _sections():
        ai, bi, ci, di = _biquad_ss(*sec)
        n = a.shape[0]
        a = np.block([[a, np.zeros((n, 2))], [np.outer(bi, cv), ai]])
        bv = np.concatenate([bv, bi * d])
        cv = np.concatenate([di * cv, ci])
        d = di * d
    # Diagonal state scaling: state i is divided by its peak gain |[(jωI - A)^-1 B]_i| over
    # 0.01 Hz-10 kHz, so every state peaks at amplitude 1 for a unit sine input of the worst
    # frequency (before scaling the peaks span about 4 decades).
    s = 1j * _TWO_PI * np.logspace(-2, 4, 1201)
    rhs = np.broadcast_to(bv, s.shape + bv.shape)[..., None]
    xs = np.linalg.solve(s[:, None, None] * np.eye(a.shape[0]) - a, rhs)[..., 0]
    g = np.abs(xs).max(axis=0)
    a = a * g[None, :] / g[:, None]
    return a, bv / g, cv * g, d


def wk_state_space() -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Real continuous-time realisation (A (8,8), B (8,), C (8,), D) of W_k, float64.

    ẋ = A x + B a, y = C x + D a, with a and y in m/s².  A cascade of four second-order
    sections (block lower triangular A), each in a scaled companion form, then diagonally
    scaled so each state peaks at 1 for a 1 m/s² sine.  D = 0 (strictly proper).
    """
    a, b, c, d = _wk_state_space_cached()
    return a.copy(), b.copy(), c.copy(), d


def wk_discrete(dt: float = DEFAULT_DT, curvature_correction: bool = True):
    """First-order-hold discretisation (Ad (8,8), Bd (8,), Cd (8,), Dd) for sample interval dt [s].

    FOH (triangle hold) is exact for an input that is linear between samples.  It is computed
    from one matrix exponential of [[A dt, B dt, 0], [0, 0, 1], [0, 0, 0]] and written in the
    usual transformed state ξ_k = x_k - Γ2·a_k, so that ξ_{k+1} = Ad ξ_k + Bd a_k and
    y_k = Cd ξ_k + Dd a_k need only the newest sample (no stored previous input).  ξ_0 = 0
    is the at-rest start (x_0 = 0 with a_0 = 0).

    The chord between samples of a smooth signal undershoots it: for a sine the linear
    interpolant's fundamental is sinc²(f dt) ≈ 1 - (π f dt)²/3 of the true one (-0.33 % at
    31.5 Hz, 1 kHz).  ``curvature_correction`` adds back the interpolation error's mean,
    -(dt²/12)·a'', by filtering with W_k(s)·(1 - dt² s²/12) instead: since W_k has relative
    degree 3 (C B = C A B = 0) this only changes the output row, C → C (I - dt² A²/12), and
    the residual becomes O((π f dt)⁴/15) (≈ 6e-6 at 31.5 Hz).
    """
    a, b, c, d = _wk_state_space_cached()
    n = a.shape[0]
    if curvature_correction:
        c = c @ (np.eye(n) - dt**2 / 12.0 * (a @ a))
    m = np.zeros((n + 2, n + 2))
    m[:n, :n] = a * dt
    m[:n, n] = b * dt
    m[n, n + 1] = 1.0
    e = scipy.linalg.expm(m)
    phi, gam1, gam2 = e[:n, :n], e[:n, n], e[:n, n + 1]
    # x_{k+1} = Φ x_k + Γ1 a_k + Γ2 (a_{k+1} - a_k); substitute x = ξ + Γ2 a.
    return phi, gam1 - gam2 + phi @ gam2, c.copy(), float(d + c @ gam2)


class WkFilter(NamedTuple):
    """Discrete W_k filter (a pytree of jnp arrays; immutable).  Build with :meth:`create`."""

    Ad: jax.Array  # (n, n)
    Bd: jax.Array  # (n,)
    Cd: jax.Array  # (n,)
    Dd: jax.Array  # ()

    @staticmethod
    def create(dt: float = DEFAULT_DT, curvature_correction: bool = True) -> "WkFilter":
        """The filter for a uniform sample interval dt [s]; see :func:`wk_discrete`."""
        return WkFilter(*(jnp.asarray(x) for x in wk_discrete(dt, curvature_correction)))

    @property
    def n_states(self) -> int:
        return self.Ad.shape[0]

    def init_state(self) -> jax.Array:
        """Zero state (n,): the signal starts at rest, with zero acceleration."""
        return jnp.zeros(self.Ad.shape[0], self.Ad.dtype)


def wk_step(state, a_k, filt: WkFilter):
    """One sample of the filter: (state (n,), a_k [m/s²]) -> (new_state (n,), weighted a_k).

    Pure jax.numpy with no branches on values, so it can be the body of ``jax.lax.scan`` and
    is differentiable and vmappable.
    """
    y = filt.Cd @ state + filt.Dd * a_k
    return filt.Ad @ state + filt.Bd * a_k, y


@functools.lru_cache(maxsize=32)
def _filter_for(dt: float, curvature_correction: bool, x64: bool) -> WkFilter:
    # numpy/expm work is done once per dt, outside any trace; x64 is in the key so that a
    # filter built before float64 was switched on is not reused as float32.
    return WkFilter.create(dt, curvature_correction)


def wk_weighted(a, dt: float = DEFAULT_DT, curvature_correction: bool = True):
    """W_k-weighted acceleration (T,) [m/s²] of samples ``a`` (T,) [m/s²] taken every dt [s].

    dt must be a Python float (it selects the filter); ``a`` may be traced.
    """
    filt = _filter_for(float(dt), bool(curvature_correction), bool(jax.config.jax_enable_x64))
    a = jnp.asarray(a, filt.Ad.dtype)
    _, y = jax.lax.scan(lambda x, ak: wk_step(x, ak, filt), filt.init_state(), a)
    return y


def wk_rms(a, dt: float = DEFAULT_DT, curvature_correction: bool = True):
    """Weighted RMS a_w [m/s²] of samples ``a`` (T,) [m/s²]: sqrt(mean(weighted²)).

    Differentiable; at an all-zero signal the gradient is taken as 0 instead of NaN.
    """
    ms = jnp.mean(wk_weighted(a, dt, curvature_correction) ** 2)
    pos = ms > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, ms, 1.0)), 0.0)


#: ISO 2631-1 comfort bands (lower, upper, label) of the weighted RMS [m/s²]; they overlap.
COMFORT_BANDS = (
    (0.0, 0.315, "not uncomfortable"),
    (0.315, 0.63, "a little uncomfortable"),
    (0.5, 1.0, "fairly uncomfortable"),
    (0.8, 1.6, "uncomfortable"),
    (1.25, 2.5, "very uncomfortable"),
    (2.0, np.inf, "extremely uncomfortable"),
)


def comfort_label(rms: float) -> tuple[str, ...]:
    """The ISO 2631-1 comfort label(s) for a weighted RMS value [m/s²], mildest first.

    The standard's bands overlap (e.g. 0.5-0.63 is both "a little" and "fairly
    uncomfortable"), so every band containing the value is returned.  Bands are closed below
    and open above (0.315 is "a little uncomfortable" only), except the last (open-ended).
    Raises ValueError for a negative or non-finite value.
    """
    r = float(rms)
    if not np.isfinite(r) or r < 0:
        raise ValueError(f"weighted RMS must be finite and >= 0, got {rms!r}")
    return tuple(lab for lo, hi, lab in COMFORT_BANDS if lo <= r < hi)
