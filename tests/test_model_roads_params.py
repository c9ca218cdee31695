"""Model matrices, roads and parameter validation, each against an independent computation."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.model import (disturbance_matrix, input_matrix, nonlinearity, output_matrix, state_matrix,
                           vertex_matrices)
from jaxsusp.roads import road_input
from jaxsusp.stepsize import rk4_max_step


def _plant_rhs(p, x, w, u):
    """ẋ of the nonlinear plant (1)–(4), typed again from the paper (not from jaxsusp.model)."""
    x1, x2, x3, x4, x5, x6 = x
    f = np.sqrt(p.Ps - np.sign(x6) * x5 / p.As)
    fs = p.ks * x1 + p.cs * (x3 - x4)
    return np.array([
        x3 - x4,
        x4 - w,
        (-fs + x5) / p.ms,
        (fs - p.kt * x2 - p.ct * (x4 - w) - x5) / p.mu,
        -p.beta * x5 - p.alpha * p.As**2 * (x3 - x4) + p.gam * p.As * f * x6,
        (-x6 + p.Kc * u) / p.tau,
    ])


def test_ts_model_is_exact_inside_the_region():
    """Sector nonlinearity: inside the region the two-vertex T-S model (6),
    Σ h_i(f)·A_i·x + B1·w + B2·u with h1 = (f_max − f)/(f_max − f_min), reproduces the
    nonlinear plant typed from the paper, at random states with |F_a| ≤ 800 N.  A tyre damping
    is set so that every entry of A, B1 and B2 is exercised."""
    p = js.plant_params(ct=150.0)
    A1, A2 = (np.asarray(a) for a in vertex_matrices(p))
    B1, B2 = np.asarray(disturbance_matrix(p)), np.asarray(input_matrix(p))
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.normal(size=6) * np.array([0.02, 0.005, 0.5, 1.0, 0.0, 1e-4])
        x[4] = rng.uniform(-800.0, 800.0)
        w, u = rng.normal(), rng.uniform(-2.5, 2.5)
        f = np.sqrt(p.Ps - np.sign(x[5]) * x[4] / p.As)
        assert p.fmin <= f <= p.fmax
        h1 = (p.fmax - f) / (p.fmax - p.fmin)
        ts = (h1 * A1 + (1 - h1) * A2) @ x + B1[:, 0] * w + B2[:, 0] * u
        np.testing.assert_allclose(ts, _plant_rhs(p, x, w, u), rtol=1e-10, atol=1e-12)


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


#: ISO 8608:2016 Table 1, geometric mean of G_d(n0) per class [1e-6 m³], n0 = 0.1 cycles/m
#: (typed from the standard, not from jaxsusp.roads).
ISO8608_TABLE = {"A": 16.0, "B": 64.0, "C": 256.0, "D": 1024.0, "E": 4096.0}


@pytest.mark.parametrize("cls", sorted(ISO8608_TABLE))
def test_iso_road_variance_matches_the_psd_integral(cls):
    """Variance of a harmonic-superposition road = ∫ G_d(n) dn, with G_d(n) = G_d(n0)(n/n0)^-2
    and G_d(n0) from the standard's table, over the whole band and over each octave from
    0.1 to 1.6 cycles/m (2000 components: the midpoint rule is then within 1 % per octave),
    and the time frequencies are n·v."""
    lo, hi, speed = 0.011, 2.83, 20.0
    r = js.iso8608_road(cls, speed=speed, seed=0, n_components=2000, band=(lo, hi))
    amp, freq = np.asarray(r.amp), np.asarray(r.freq)
    g0 = ISO8608_TABLE[cls] * 1e-6

    def integral(a, b):  # ∫_a^b g0 (n/0.1)^-2 dn
        return g0 * 0.1**2 * (1 / a - 1 / b)

    assert np.sum(amp**2) / 2 == pytest.approx(integral(lo, hi), rel=0.02)
    n = freq / speed
    assert lo < n.min() and n.max() < hi
    for k in range(4):
        a, b = 0.1 * 2**k, 0.1 * 2 ** (k + 1)
        band = (n >= a) & (n < b)
        assert np.sum(amp[band] ** 2) / 2 == pytest.approx(integral(a, b), rel=0.01), (a, b)


def test_iso_road_is_seeded():
    a, b, c = (js.iso8608_road("B", 20.0, s) for s in (5, 5, 6))
    np.testing.assert_array_equal(a.phase, b.phase)
    assert not np.allclose(a.phase, c.phase)


@pytest.mark.parametrize("bad", [{"ms": -1}, {"kt": 0}, {"tau": float("nan")}, {"cs": float("inf")}, {"zz": 1}, {"ms": "heavy"}, {"fmin": 4000}])
def test_bad_plant_parameters_raise(bad):
    with pytest.raises(js.InputError):
        js.plant_params(bad)


def test_params_print_and_override():
    """An override reaches the physics: the passive quarter car's eigenvalues from the model
    with ms=320 equal those of the 4-state matrix built by hand with 320 kg (Table 1's other
    values typed in), and differ from the default car's; the printout shows the value."""
    p = js.plant_params(ms=320)
    ms, mu, cs, ks, kt = 320.0, 59.0, 1000.0, 16812.0, 190000.0
    hand = np.array([[0, 0, 1, -1], [0, 0, 0, 1], [-ks / ms, 0, -cs / ms, cs / ms],
                     [ks / mu, -kt / mu, cs / mu, -cs / mu]])
    ours = np.sort_complex(np.linalg.eigvals(np.asarray(state_matrix(p, 3000.0))[:4, :4]))
    np.testing.assert_allclose(ours, np.sort_complex(np.linalg.eigvals(hand)), rtol=1e-12)
    default = np.sort_complex(np.linalg.eigvals(np.asarray(state_matrix(js.plant_params(), 3000.0))[:4, :4]))
    assert np.abs(default - ours).max() > 0.1
    assert "ms=320," in repr(p) and "mu=59," in repr(p)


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


def _direct_spectra(p, K, n_f=3):
    """Every matrix's eigenvalues computed on its own (the per-set form the step-size rule had)."""
    B2 = np.asarray(input_matrix(p))
    out = []
    for f in np.linspace(p.fmin, p.fmax, n_f):
        A = np.asarray(state_matrix(p, f))
        h1 = float(np.clip((p.fmax - f) / (p.fmax - p.fmin), 0.0, 1.0))
        for k in K:
            out.append(np.linalg.eigvals(A + B2 * (h1 * k[0] + (1 - h1) * k[1])[None, :]))
            out.append(np.linalg.eigvals(A))
    return np.stack(out).reshape(n_f, len(K), 2, 6).transpose(1, 0, 2, 3).reshape(len(K), -1)


@pytest.mark.parametrize("n", [5, 2100])
def test_step_size_spectra_equal_one_eigenvalue_problem_per_matrix(n, monkeypatch):
    """The open loop's eigenvalues computed once and the closed loops' split over threads
    (2100 sets: above the threading size) are each set's own eigenvalues, in the same order."""
    from jaxsusp import stepsize

    monkeypatch.setattr(stepsize, "THREADED_FROM", 2048)
    p = js.plant_params()
    rng = np.random.default_rng(3)
    K = js.load_gains("paper24")[None] * (1 + 0.05 * rng.standard_normal((n, 2, 6)))
    got = stepsize.closed_loop_eigenvalues(p, K)
    want = _direct_spectra(p, K)
    # the same LAPACK routine on the same matrices: equal but for the order of each set's pairs
    np.testing.assert_allclose(np.sort_complex(got.reshape(n, 6, 6)), np.sort_complex(want.reshape(n, 6, 6)),
                               rtol=1e-12, atol=1e-9)


def test_step_size_spectra_are_each_plants_own_after_the_first_call():
    """The gain-free part of the spectra is kept per plant: a second call for the same plant
    reuses it, and another plant (or the same plant again after it) gets its own."""
    from jaxsusp import stepsize

    K = js.load_gains("paper24")[None] * np.array([1.0, 1.05])[:, None, None]
    plants = [js.plant_params(), js.plant_params(ms=300.0, tau=2e-3), js.plant_params()]
    for p in plants:
        got = stepsize.closed_loop_eigenvalues(p, K)
        np.testing.assert_allclose(np.sort_complex(got.reshape(2, 6, 6)),
                                   np.sort_complex(_direct_spectra(p, K).reshape(2, 6, 6)), rtol=1e-12, atol=1e-9)
    assert stepsize._frozen_loops(plants[0], 3) is stepsize._frozen_loops(plants[2], 3)
    assert stepsize._frozen_loops(plants[1], 3) is not stepsize._frozen_loops(plants[0], 3)


def test_threaded_spectra_in_a_forked_child():
    """A child forked after the parent split a stack over threads gets its own threads (the
    parent's are not in it) and the same eigenvalues."""
    import multiprocessing

    from jaxsusp import stepsize

    M = np.random.default_rng(0).standard_normal((stepsize.THREADED_FROM + 10, 6, 6))
    want = stepsize._eigvals(M)
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=lambda: q.put(np.array_equal(stepsize._eigvals(M), want)))
    child.start()
    child.join(60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0 and q.get(timeout=5)
