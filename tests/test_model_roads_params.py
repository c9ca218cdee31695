"""Model matrices, roads and parameter validation, each against an independent computation."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.model import nonlinearity, output_matrix, state_matrix, vertex_matrices
from jaxsusp.roads import ISO8608_GD0, road_input
from jaxsusp.stepsize import rk4_max_step


def test_ts_model_is_exact_inside_the_region(plant):
    """Sector nonlinearity: h1·A1 + h2·A2 = A(f) for f in [f_min, f_max]."""
    A1, A2 = vertex_matrices(plant)
    for f in (2800.0, 3100.0, 3568.0):
        h1 = (plant.fmax - f) / (plant.fmax - plant.fmin)
        np.testing.assert_allclose(h1 * A1 + (1 - h1) * A2, state_matrix(plant, f), rtol=1e-12)


def test_output_matrix_is_the_third_row_of_A(plant):
    """z = z̈_s is ẋ3, so C equals row 3 of A (which does not depend on f)."""
    np.testing.assert_array_equal(output_matrix(plant)[0], state_matrix(plant, 1234.0)[2])


def test_f_bounds_of_the_spec(plant):
    """|F_a| ≤ 800 N gives f in [2820, 3568] (docs/model.md)."""
    assert float(nonlinearity(plant, 800.0, 1.0)) == pytest.approx(2820, abs=1)
    assert float(nonlinearity(plant, -800.0, 1.0)) == pytest.approx(3568, abs=1)
    assert float(nonlinearity(plant, 4000.0, 1.0)) == 0.0  # past P_s·A_s: floored, flagged elsewhere
    g = jax.grad(lambda x5: nonlinearity(plant, x5, 1.0))(4000.0)
    assert np.isfinite(g)


def test_rk4_stability_limits_on_the_axes():
    assert rk4_max_step(np.array([-1.0 + 0j])) == pytest.approx(2.785, abs=2e-3)
    assert rk4_max_step(np.array([-1e-9 + 1j])) == pytest.approx(2 * np.sqrt(2), abs=5e-3)
    assert rk4_max_step(np.array([-1000.0])) == pytest.approx(2.785e-3, rel=1e-3)


@pytest.mark.parametrize("road", [js.paper_road(), js.iso8608_road("D", 20.0, 7, 50), js.bump_road(0.05, 2.0, 10.0, 0.3)])
def test_road_velocity_is_the_derivative_of_displacement(road):
    t = jnp.linspace(0.01, 2.0, 37)
    dz = jax.vmap(jax.grad(lambda s: road_input(road, s)[0]))(t)
    w = jax.vmap(lambda s: road_input(road, s)[1])(t)
    np.testing.assert_allclose(w, dz, rtol=1e-9, atol=1e-12)
    assert float(road_input(road, 0.0)[0]) == 0.0


def test_paper_road_is_equation_25():
    t = 0.3137
    z = 0.0254 * np.sin(2 * np.pi * t) + 0.005 * np.sin(10.5 * np.pi * t) + 0.001 * np.sin(21.5 * np.pi * t)
    assert float(road_input(js.paper_road(), t)[0]) == pytest.approx(z, rel=1e-14)


def test_iso_road_variance_matches_the_psd_integral():
    """Variance of a harmonic-superposition road = ∫ G_d(n) dn over the band (ISO 8608)."""
    lo, hi = 0.011, 2.83
    r = js.iso8608_road("C", speed=20.0, seed=0, n_components=2000, band=(lo, hi))
    variance = float(np.sum(np.asarray(r.amp) ** 2) / 2)
    exact = ISO8608_GD0["C"] * 0.1**2 * (1 / lo - 1 / hi)  # ∫ G0 (n/n0)^-2 dn
    assert variance == pytest.approx(exact, rel=0.02)
    # classes step by a factor 4 in PSD, 2 in amplitude
    rd = js.iso8608_road("D", speed=20.0, seed=0, n_components=2000, band=(lo, hi))
    np.testing.assert_allclose(np.asarray(rd.amp) / np.asarray(r.amp), 2.0)


def test_iso_road_is_seeded():
    a, b, c = (js.iso8608_road("B", 20.0, s) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.phase, b.phase)
    assert not np.allclose(a.phase, c.phase)


@pytest.mark.parametrize("bad", [{"ms": -1}, {"kt": 0}, {"tau": float("nan")}, {"cs": float("inf")}, {"zz": 1}, {"ms": "heavy"}, {"fmin": 4000}])
def test_bad_plant_parameters_raise(bad):
    with pytest.raises(js.InputError):
        js.plant_params(bad)


def test_params_print_and_override():
    p = js.plant_params(ms=320)
    assert p.ms == 320.0 and "ms=320" in repr(p)


@pytest.mark.parametrize("content", ['{"K1": [1,2,3], "K2": [1,2,3,4,5,6]}', '{"K1": [1,2,3,4,5,"a"], "K2": [1,2,3,4,5,6]}', "not json", '[1, 2]', '{"K1": [1,2,3,4,5,NaN], "K2": [1,2,3,4,5,6]}'])
def test_malformed_gains_files_raise(tmp_path, content):
    f = tmp_path / "g.json"
    f.write_text(content)
    with pytest.raises(js.InputError):
        js.load_gains(str(f))


def test_gains_file_round_trip(tmp_path):
    from jaxsusp.controllers import gains_json

    f = tmp_path / "g.json"
    f.write_text(json.dumps(gains_json(js.load_gains("paper26"), eps=0.9)))
    np.testing.assert_array_equal(js.load_gains(str(f)), js.load_gains("paper26"))
    with pytest.raises(js.InputError):
        js.load_gains("paper99")


def test_rk4_stability_table_equals_the_full_grid_scan():
    """The coarse-then-fine search of the RK4 stability boundary gives exactly the table of a
    scan over the whole fine grid (the brute force it replaced)."""
    from jaxsusp.stepsize import _RSTAR, _THETA, _rk4_amplification, _rk4_ray_limits

    theta, fast = _rk4_ray_limits()
    r = np.linspace(0.0, 3.0, 30001)[1:]
    outside = _rk4_amplification(r[None, :], np.exp(1j * theta)[:, None]) > 1.0 + 1e-12
    first = np.where(outside.any(axis=1), outside.argmax(axis=1), r.size - 1)
    np.testing.assert_array_equal(fast, r[np.maximum(first - 1, 0)])
    np.testing.assert_array_equal(theta, _THETA)
    assert _RSTAR[0] == pytest.approx(2 * np.sqrt(2)) and abs(_RSTAR[-1] - 2.785) < 1e-3  # RK4's real-axis limit
