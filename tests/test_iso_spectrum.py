"""The sampled ISO 8608 road against the standard's own spectrum.

ISO 8608 gives the displacement PSD of a road of class X as G_d(n) = G_d(n0)·(n/n0)^-w with
n0 = 0.1 cycles/m, waviness w = 2 and G_d(n0) from its Table 1; at speed v the time
frequency is f = n·v.  Here the road displacement z_r(t) is sampled from the package's road,
its PSD estimated by a Hann-windowed periodogram, and the power in octave bands compared with
the integral of the standard's formula over each band.  The table is typed from the standard,
not taken from jaxsusp.roads.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import periodogram

import jaxsusp as js
from jaxsusp.roads import road_input

#: ISO 8608 Table 1: geometric mean of G_d(n0) per class [1e-6 m³].
TABLE = {"A": 16.0, "B": 64.0, "C": 256.0, "D": 1024.0}
N0 = 0.1  # cycles/m


def band_power_formula(g0, a, b):
    """∫_a^b G_d(n0)·(n/n0)^-2 dn [m²]."""
    return g0 * N0**2 * (1.0 / a - 1.0 / b)


def sampled_psd(road, speed, duration=400.0, fs=256.0):
    """(spatial frequency n [cycles/m], G_d(n) [m³]) of z_r sampled at ``fs`` for ``duration``."""
    t = np.arange(int(duration * fs)) / fs
    z = np.asarray(jax.jit(jax.vmap(lambda tk: road_input(road, tk)[0]))(jnp.asarray(t)))
    f, g_t = periodogram(z, fs=fs, window="hann", detrend="constant", scaling="density")
    return f / speed, g_t * speed  # G_d(n) dn = G_t(f) df with f = n·v


# Octaves [0.0125·2^k, 0.025·2^k) cycles/m, k = 0…6: from 0.0125 (wavelength 80 m) to 1.6
# (0.6 m), inside the generator's default band (0.011, 2.83).
OCTAVES = [(0.0125 * 2**k, 0.025 * 2**k) for k in range(7)]


@pytest.mark.parametrize("cls,speed,seed", [("C", 20.0, 0), ("A", 15.0, 4), ("D", 25.0, 7)])
def test_iso_road_psd_matches_the_standard_in_octave_bands(cls, speed, seed):
    road = js.iso8608_road(cls, speed=speed, seed=seed)  # the default 200 components
    n, g = sampled_psd(road, speed)
    dn = n[1] - n[0]
    g0 = TABLE[cls] * 1e-6
    for a, b in OCTAVES:
        band = (n >= a) & (n < b)
        measured = float(np.sum(g[band]) * dn)
        assert measured == pytest.approx(band_power_formula(g0, a, b), rel=0.05), (a, b)
