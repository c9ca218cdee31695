"""The fixed-step stiff path (ROS2) and the batch's solver histogram.

ROS2 is checked against scipy's Radau (an independent implicit integrator with error
control) on a gain set RK4 cannot integrate at any practical step, and its structured
(Woodbury) solve against a dense LU of the Jacobian that jax.jacfwd assembles.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.dynamics import plant_matrices, vector_field
from jaxsusp.simulate import RK4_SUBSTEP_LIMIT, ROSENBROCK_SUBSTEPS, batch_substeps, solver_histogram
from jaxsusp.solvers import LowRankJacobian, ros2_step


@pytest.fixture(scope="module")
def stiff_gains():
    K = js.load_gains("paper24")
    K[:, 5] = -4e7  # spool gain: a closed-loop pole near −1.3e7 s⁻¹
    return K


def test_ros2_stiff_member_matches_radau(plant, road, reference, stiff_gains):
    """A stiff member in a batch with an ordinary one: the batch sends it to ROS2 (8 steps per
    ms), whose RMS metrics match Radau (rtol 1e-8) to 1e-4 (measured 4e-8…2.5e-5) and its
    peaks to 1e-3 (measured up to 4.3e-4), and the ordinary member keeps RK4's agreement
    with DOP853 (1e-6)."""
    K = np.stack([stiff_gains, js.load_gains("paper24")])
    assert solver_histogram(plant, K) == {"rk4x3": 1, f"ros2x{ROSENBROCK_SUBSTEPS}": 1}
    m = js.simulate_batch(plant, K, road, duration=1.0)
    ref, _ = reference(("fast-stiff",), plant, "fuzzy", stiff_gains, road, duration=1.0, method="Radau",
                       rtol=1e-8, atol=1e-10)
    ref24, _ = reference(("fast-p24",), plant, "fuzzy", K[1], road, duration=1.0)
    assert bool(m.valid[0]) and bool(m.valid[1])
    for key in ("rms_accel", "rms_zs", "rms_tyre_load", "max_deflection", "max_force"):
        peak = key.startswith("max")
        assert getattr(m, key)[0] == pytest.approx(ref[key], rel=1e-3 if peak else 1e-4), key
        assert getattr(m, key)[1] == pytest.approx(ref24[key], rel=1e-6), key


def test_woodbury_solve_equals_a_dense_lu(plant, stiff_gains):
    """The low-rank ROS2 step equals the one with a dense LU of jacfwd's Jacobian, at states
    where the valve is saturated and where it is not."""
    m = plant_matrices(plant)
    ctrl = js.FuzzyPDC(jnp.asarray(stiff_gains))
    h = 1e-3 / ROSENBROCK_SUBSTEPS

    def field(x, w):
        return vector_field(m, ctrl, x, w)

    jac = LowRankJacobian.build(m.A0, h, (4, 5))
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-3):  # |u| below and far above u_lim
        x = jnp.asarray(rng.normal(size=6) * np.array([0.01, 0.002, 0.2, 0.5, 300.0, 1e-5]) * scale / 1e-3)
        u = float(np.asarray(ctrl.voltage(plant, x)))
        fast = ros2_step(field, x, h, 0.1, 0.12, jac)
        dense = ros2_step(field, x, h, 0.1, 0.12, None)
        np.testing.assert_allclose(np.asarray(fast), np.asarray(dense), rtol=1e-9, atol=1e-14 * (1 + abs(u)))


def test_solver_histogram_counts_every_member(plant, stiff_gains):
    nan = js.load_gains("paper24")
    nan[0, 0] = np.nan
    unstable = js.load_gains("paper24")
    unstable[:, 4] = 2.0
    K = np.stack([js.load_gains(g) for g in ("paper24", "paper26", "paper27")] + [stiff_gains, nan, unstable])
    hist = solver_histogram(plant, K)
    assert sum(hist.values()) == K.shape[0]
    sub = batch_substeps(plant, K, 1e-3)
    for s in sub[(sub > 0) & (sub <= RK4_SUBSTEP_LIMIT)]:
        assert hist[f"rk4x{s}"] == int(np.sum(sub == s))
    # ROS2: paper27 (24 RK4 substeps, above the limit) and the stiff set (beyond 128).
    assert int(np.sum(sub > RK4_SUBSTEP_LIMIT)) == 1 and int(np.sum(sub == 0)) == 1
    assert hist[f"ros2x{ROSENBROCK_SUBSTEPS}"] == 2 and hist["nonfinite"] == 1 and hist["unstable"] == 1
    assert solver_histogram(plant, K, stiff="flag")["too_stiff"] == 1
    assert solver_histogram(plant, K, stiff="adaptive")["adaptive"] == 1


def test_members_between_the_limits_take_ros2_in_every_mode(plant, road, reference):
    """A set needing 48 RK4 substeps (paper27 with 1.5× its spool gain) would cost over 20× an
    ordinary member on RK4, so it takes ROS2 in every mode (``stiff="flag"`` flags only sets beyond
    MAX_SUBSTEPS, as before); its result matches DOP853."""
    K = js.load_gains("paper27")
    K[:, 5] *= 1.5
    sub = int(batch_substeps(plant, K[None], 1e-3)[0])
    assert RK4_SUBSTEP_LIMIT < sub <= 128
    for stiff in ("implicit", "adaptive", "flag"):
        assert solver_histogram(plant, K[None], stiff=stiff) == {f"ros2x{ROSENBROCK_SUBSTEPS}": 1}
    m = js.simulate_batch(plant, K[None], road, duration=1.0, stiff="flag")
    ref, _ = reference(("fast-p27x1.5",), plant, "fuzzy", K, road, duration=1.0)
    assert bool(m.valid[0])
    assert m.rms_accel[0] == pytest.approx(ref["rms_accel"], rel=1e-4)
    assert m.rms_zs[0] == pytest.approx(ref["rms_zs"], rel=1e-4)


def test_road_table_is_the_road_at_every_node():
    """Each node of a tabulated road (angle-sum products) is road_input's exact trigonometric
    value at t_k + i·h/2; its samples are road_input's at t_{k+1}."""
    from jaxsusp.roads import road_input
    from jaxsusp.rollout import road_table

    iso = js.iso8608_road("C", speed=12.0, seed=5, n_components=200)
    bump = js.bump_road(height=0.05, length=3.0, speed=6.0, start=0.01)
    dt, n, s = 1e-3, 40, 6
    for road in (iso, bump):
        tab = road_table(road, n, dt, s)
        t = np.arange(n)[:, None] * dt + np.arange(2 * s + 1)[None] * dt / (2 * s)
        exact = np.vectorize(lambda tk: float(road_input(road, tk)[1]))(t)
        scale = np.max(np.abs(exact))
        assert scale > 0 and np.shape(tab.w) == (n, 2 * s + 1)
        np.testing.assert_allclose(np.asarray(tab.w), exact, rtol=0, atol=1e-12 * scale)
        zr, w = zip(*(road_input(road, (k + 1) * dt) for k in range(n)))
        np.testing.assert_allclose(np.asarray(tab.zr), np.array(zr, float), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(tab.w_sample), np.array(w, float), rtol=0, atol=1e-12 * scale)
