"""ISO 2631-1 W_k weighting: formula vs the standard's table, realisation, discrete fold, labels."""

import jax

jax.config.update("jax_enable_x64", True)  # float64 regardless of how jaxsusp configures JAX

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.signal  # noqa: E402

from jaxsusp import comfort  # noqa: E402

# The standard's principal weighting W_k (x1000) in one-third-octave bands, 0.1-400 Hz, as
# printed (three significant figures, four at and above 1000).
TABLE_F = np.array([
    0.1, 0.125, 0.16, 0.2, 0.25, 0.315, 0.4, 0.5, 0.63, 0.8, 1, 1.25, 1.6, 2, 2.5, 3.15, 4, 5,
    6.3, 8, 10, 12.5, 16, 20, 25, 31.5, 40, 50, 63, 80, 100, 125, 160, 200, 250, 315, 400])
TABLE_WK = np.array([
    31.2, 48.6, 79.0, 121, 182, 263, 352, 418, 459, 477, 482, 484, 494, 531, 631, 804, 967,
    1039, 1054, 1036, 988, 902, 768, 636, 513, 405, 314, 246, 186, 132, 88.7, 54.0, 28.5, 15.2,
    7.90, 3.98, 1.95])

SINE_F = np.array([0.5, 1.0, 4.0, 8.0, 16.0, 31.5])
DT = 1e-3


def test_magnitude_matches_standard_table():
    # The table is evaluated at the nominal band frequencies (at the exact base-10 band
    # centres 10^(n/10) the formula misses it by up to 6 units at 16 Hz).  It does not quite
    # round the formula either (16 Hz: 768.70 printed as 768), so the tolerance is one unit
    # of the last printed digit; measured worst: 0.70 of a unit (16 Hz), 0.28 % (80 Hz).
    w = 1000.0 * comfort.wk_magnitude(TABLE_F)
    unit = np.where(TABLE_WK >= 1000, 1.0, 10.0 ** (np.floor(np.log10(TABLE_WK)) - 2))
    assert np.all(np.abs(w - TABLE_WK) <= unit), np.abs(w - TABLE_WK) / unit
    assert np.max(np.abs(w / TABLE_WK - 1)) < 3e-3
    assert comfort.wk_magnitude(np.ones((2, 3))).shape == (2, 3)


def _ss_response(a, b, c, d, f):
    s = 2j * np.pi * np.asarray(f)
    x = np.linalg.solve(s[:, None, None] * np.eye(a.shape[0]) - a,
                        np.broadcast_to(b, s.shape + b.shape)[..., None])[..., 0]
    return x @ c + d, x


def test_state_space_realisation():
    a, b, c, d = comfort.wk_state_space()
    assert a.shape == (8, 8) and b.shape == (8,) and c.shape == (8,)
    assert all(x.dtype == np.float64 for x in (a, b, c)) and d == 0.0  # strictly proper
    assert np.all(np.linalg.eigvals(a).real < 0)
    f = np.logspace(-1, np.log10(200.0), 200)
    h, _ = _ss_response(a, b, c, d, f)
    np.testing.assert_allclose(np.abs(h), comfort.wk_magnitude(f), rtol=1e-9)
    # Well scaled: every state peaks at ~1 for a unit sine (of its worst frequency).
    _, x = _ss_response(a, b, c, d, np.logspace(-2, 4, 2000))
    np.testing.assert_allclose(np.abs(x).max(axis=0), 1.0, rtol=1e-2)


def test_foh_matches_scipy_and_linear_interpolation():
    a, b, c, d = comfort.wk_state_space()
    ad, bd, cd, dd = comfort.wk_discrete(DT, curvature_correction=False)
    ref = scipy.signal.cont2discrete((a, b[:, None], c[None, :], np.array([[d]])), DT,
                                     method="foh")
    for mine, theirs in zip((ad, bd, cd, dd), ref[:4]):
        np.testing.assert_allclose(mine, np.squeeze(theirs), rtol=1e-12, atol=1e-15)
    # lsim(interp=True) integrates the continuous model exactly for a piecewise-linear input.
    t = np.arange(3000) * DT
    u = np.sin(2 * np.pi * 3.0 * t) * np.exp(-t) + 0.3 * np.sin(2 * np.pi * 40.0 * t) * t
    _, y_ref, _ = scipy.signal.lsim((a, b[:, None], c[None, :], np.array([[d]])), u, t)
    y = np.asarray(comfort.wk_weighted(u, DT, curvature_correction=False))
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-9 * np.abs(y_ref).max())


@pytest.fixture(scope="module")
def sine_tails():
    """Weighted unit sines over 20 s; the last 10 s (integer periods for every f) returned."""
    t = np.arange(20000) * DT
    sig = jnp.asarray(np.sin(2 * np.pi * SINE_F[:, None] * t))
    out = {}
    for key, fn in (("default", lambda x: comfort.wk_weighted(x, DT)),
                    ("plain", lambda x: comfort.wk_weighted(x, DT, curvature_correction=False))):
        y = jax.vmap(fn)(sig)
        out[key] = np.sqrt(np.mean(np.asarray(y)[:, 10000:] ** 2, axis=1))
    return out


def test_sine_rms_equals_weighting(sine_tails):
    # Measured worst relative error 6.0e-6 (31.5 Hz); the (pi f dt)^4/15 residual predicts
    # 6.4e-6.  Asserted at 1e-4, well inside 0.2 %.
    rel = sine_tails["default"] / (comfort.wk_magnitude(SINE_F) / np.sqrt(2)) - 1
    assert np.max(np.abs(rel)) < 1e-4, rel


def test_plain_foh_droop_is_linear_interpolation(sine_tails):
    # Without the curvature correction the chord's sinc^2(f dt) droop shows (-0.33 % at
    # 31.5 Hz, beyond 0.2 %): the reason for the correction.  Measured match 1e-8.
    ratio = sine_tails["plain"] / (comfort.wk_magnitude(SINE_F) / np.sqrt(2))
    np.testing.assert_allclose(ratio, np.sinc(SINE_F * DT) ** 2, rtol=1e-6)
    assert ratio[-1] < 1 - 3e-3


def test_grad_and_vmap():
    rng = np.random.default_rng(0)
    sig = jnp.asarray(np.cumsum(rng.standard_normal((3, 2000)), axis=1) * 0.05)
    # wk_rms(c a) = c wk_rms(a) for c > 0, so d/dc at c = 1 is wk_rms(a).
    g = jax.grad(lambda k: comfort.wk_rms(k * sig[0], DT))(1.0)
    r0 = comfort.wk_rms(sig[0], DT)
    assert np.isfinite(g) and float(r0) > 0
    np.testing.assert_allclose(g, r0, rtol=1e-10)
    ga = jax.grad(lambda x: comfort.wk_rms(x, DT))(sig[0])
    assert ga.shape == (2000,) and bool(jnp.all(jnp.isfinite(ga))) and float(jnp.abs(ga).max()) > 0
    batched = jax.vmap(lambda x: comfort.wk_rms(x, DT))(sig)
    single = np.array([float(comfort.wk_rms(x, DT)) for x in sig])
    np.testing.assert_allclose(batched, single, rtol=1e-12)
    # Zero signal: rms 0 with a zero (not NaN) gradient.
    assert float(comfort.wk_rms(jnp.zeros(10), DT)) == 0.0
    assert float(jax.grad(lambda k: comfort.wk_rms(k * jnp.zeros(10), DT))(1.0)) == 0.0


def test_step_in_scan_matches_wk_weighted():
    filt = comfort.WkFilter.create(DT)
    u = jnp.linspace(0.0, 1.0, 50) ** 2
    x, ys = filt.init_state(), []
    for uk in u:  # one sample at a time, as a caller's own fold would
        x, yk = comfort.wk_step(x, uk, filt)
        ys.append(yk)
    np.testing.assert_allclose(np.array(ys), comfort.wk_weighted(u, DT), rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("rms, labels", [
    (0.0, ("not uncomfortable",)),
    (0.3149, ("not uncomfortable",)),
    (0.315, ("a little uncomfortable",)),
    (0.5, ("a little uncomfortable", "fairly uncomfortable")),
    (0.63, ("fairly uncomfortable",)),
    (0.8, ("fairly uncomfortable", "uncomfortable")),
    (1.0, ("uncomfortable",)),
    (1.25, ("uncomfortable", "very uncomfortable")),
    (1.6, ("very uncomfortable",)),
    (2.0, ("very uncomfortable", "extremely uncomfortable")),
    (2.5, ("extremely uncomfortable",)),
    (40.0, ("extremely uncomfortable",)),
])
def test_comfort_label(rms, labels):
    assert comfort.comfort_label(rms) == labels


def test_comfort_label_covers_and_rejects():
    assert all(comfort.comfort_label(r) for r in np.linspace(0, 5, 5001))
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            comfort.comfort_label(bad)
