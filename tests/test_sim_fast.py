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


def _matrix_field(plant, ctrl, x, w):
    """ẋ by the matrix form of docs/model.md: A(f)·x + B1·w + B2·sat(u) (numpy, float64), the
    ideal-force baselines as (A(0)·x_e + B1·w) on the mechanical rows, x_e = x with x5 = F."""
    from jaxsusp.model import disturbance_matrix, input_matrix, membership, nonlinearity, state_matrix

    x = np.asarray(x, float)
    B1, B2 = np.asarray(disturbance_matrix(plant))[:, 0], np.asarray(input_matrix(plant))[:, 0]
    if isinstance(ctrl, js.FuzzyPDC):
        f = float(nonlinearity(plant, x[4], x[5]))
        h1 = float(membership(plant, f))
        K = np.asarray(ctrl.K)
        u = np.clip((h1 * K[0] + (1 - h1) * K[1]) @ x, -plant.ulim, plant.ulim)
        return np.asarray(state_matrix(plant, f)) @ x + B1 * w + B2 * u
    xe = x.copy()
    xe[4] = float(ctrl.force(plant, jnp.asarray(x)))
    return (np.asarray(state_matrix(plant, 0.0)) @ xe + B1 * w) * np.array([1, 1, 1, 1, 0, 0])


def test_elementwise_field_is_the_matrix_form(plant):
    """The vector field as sums of scalar products over the plant's structural nonzeros (no
    batched dots) is A(f)·x + B1·w + B2·sat(u) to rounding, for the PDC (valve inside and far
    beyond saturation) and the ideal-force baselines, on an array state and on the tuple of
    its components that the loop carries; also with c_t ≠ 0 (a B1 and A entry that the
    default plant has at zero)."""
    from jaxsusp.dynamics import field_components

    rng = np.random.default_rng(3)
    scale = np.array([0.01, 0.002, 0.2, 0.5, 300.0, 1e-5])
    damped = js.plant_params(ct=150.0)
    for p in (plant, damped):
        m = plant_matrices(p)
        for ctrl in (js.FuzzyPDC(jnp.asarray(js.load_gains("paper27"))), js.Passive(), js.Skyhook()):
            for amp in (1e-3, 1.0, 30.0):
                x = rng.normal(size=6) * scale * amp
                w = float(rng.normal()) * 0.3
                want = _matrix_field(p, ctrl, x, w)
                tol = 1e-12 * np.max(np.abs(want))
                got = np.asarray(vector_field(m, ctrl, jnp.asarray(x), w))
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=tol)
                parts = field_components(m, ctrl, tuple(jnp.asarray(v) for v in x), w)
                np.testing.assert_allclose(np.array([float(v) for v in parts]), want, rtol=1e-12, atol=tol)


def test_rk4_stage_loop_is_the_textbook_step(plant):
    """rk4_step (its middle stages a loop, on an array or a tuple state) gives the textbook
    RK4 step x + h/6·(k1 + 2k2 + 2k3 + k4) to rounding, and jax.grad goes through it."""
    from jaxsusp.solvers import rk4_step

    m = plant_matrices(plant)
    ctrl = js.FuzzyPDC(jnp.asarray(js.load_gains("paper24")))

    def field(x, w):
        return vector_field(m, ctrl, x, w)

    x = jnp.asarray(np.array([0.01, 0.002, 0.2, 0.5, 300.0, 1e-5]) * 0.7)
    h, w0, wm, w1 = 1e-3 / 3, 0.1, 0.11, 0.12
    k1 = field(x, w0)
    k2 = field(x + 0.5 * h * k1, wm)
    k3 = field(x + 0.5 * h * k2, wm)
    k4 = field(x + h * k3, w1)
    want = np.asarray(x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4))
    np.testing.assert_allclose(np.asarray(rk4_step(field, x, h, w0, wm, w1)), want, rtol=1e-14, atol=0)
    tup = rk4_step(lambda y, w: tuple(field(jnp.stack(y), w)), tuple(x), h, w0, wm, w1)
    np.testing.assert_allclose(np.array([float(v) for v in tup]), want, rtol=1e-14, atol=0)
    unrolled = rk4_step(field, x, h, w0, wm, w1, unroll=True)
    np.testing.assert_allclose(np.asarray(unrolled), want, rtol=1e-14, atol=0)

    def textbook(f, y):
        q1 = f(y, w0)
        q2 = f(y + 0.5 * h * q1, wm)
        q3 = f(y + 0.5 * h * q2, wm)
        return y + (h / 6.0) * (q1 + 2.0 * q2 + 2.0 * q3 + f(y + h * q3, w1))

    small = x * 1e-2  # |u| < u_lim: the gain gradient is not cut by the saturation

    def last(step):
        return lambda K: step(lambda y, w: vector_field(m, js.FuzzyPDC(K), y, w), small)[5]

    g = np.asarray(jax.grad(last(lambda f, y: rk4_step(f, y, h, w0, wm, w1)))(ctrl.K))
    g_want = np.asarray(jax.grad(last(textbook))(ctrl.K))
    assert np.any(g != 0)
    np.testing.assert_allclose(g, g_want, rtol=1e-12, atol=1e-12 * np.max(np.abs(g_want)))


def _bench_like(n, seed=0):
    """paper24 scaled by [0.9, 1.1] with 0.2 % element-wise noise (as experiments/bench_sim.py)."""
    rng = np.random.default_rng(seed)
    K0 = js.load_gains("paper24")
    return K0[None] * (1 + 0.1 * rng.uniform(-1, 1, (n, 1, 1))) * (1 + 0.002 * rng.standard_normal((n, 2, 6)))


@pytest.mark.parametrize("size", [3, 96])
def test_small_groups_match_a_large_group(plant, road, size):
    """A group below STATIC_GROUP (traced substeps; RK4's stages unrolled for 3 sets, a loop
    for 96) gives its members the metrics a group of STATIC_GROUP (static substeps, the stages
    a loop) gives them."""
    import jax

    from jaxsusp.schedule import bucket
    from jaxsusp.simulate import STATIC_GROUP, UNROLL_STAGES_BELOW, solver_histogram

    per_device = bucket(size, jax.local_device_count()) // jax.local_device_count()
    assert (per_device < UNROLL_STAGES_BELOW) == (size == 3)  # both forms are taken
    K = _bench_like(STATIC_GROUP, seed=3)
    assert len(solver_histogram(plant, K, 1e-3)) == 1  # one group: the static program
    big = js.simulate_batch(plant, K, road, 1.0)
    small = js.simulate_batch(plant, K[:size], road, 1.0)
    for name in ("rms_accel", "wk_rms_accel", "rms_zs", "max_voltage"):
        a, b = np.asarray(getattr(big, name))[:size], np.asarray(getattr(small, name))
        assert np.all(np.isfinite(a)) and np.any(a != 0)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


def test_float32_path_matches_float64(plant, road):
    """``dtype="float32"`` integrates the RK4 members in single precision, the state summed
    with Kahan's compensation: on road (25) its RMS metrics stay within 5e-7 of the float64
    default, max |F_a|, max deflection and peak acceleration within 1e-6, max voltage within
    5e-5 (measured here, 2 s: rms_zs 2.4e-7, max deflection 5.2e-8, max force 1.9e-7, max
    voltage 1.4e-5; without the compensation 6.7e-7, 2.8e-6, 2.7e-6 and 8.0e-6); it does
    differ (the option is in effect); a stiff member on the ROS2 path is the float64 one."""
    K = np.concatenate([_bench_like(6), js.load_gains("paper26")[None], js.load_gains("paper27")[None]])
    assert solver_histogram(plant, K) == {"rk4x3": 6, "rk4x12": 1, f"ros2x{ROSENBROCK_SUBSTEPS}": 1}
    ref = js.simulate_batch(plant, K, road, duration=2.0)
    fast = js.simulate_batch(plant, K, road, duration=2.0, dtype="float32")
    assert np.array_equal(fast.valid, ref.valid) and bool(np.all(ref.valid))
    diff = {}
    for key in ("rms_accel", "wk_rms_accel", "rms_zs", "rms_tyre_load", "peak_accel", "max_deflection",
                "max_force", "max_voltage"):
        a, b = np.asarray(getattr(fast, key)), np.asarray(getattr(ref, key))
        diff[key] = np.abs(a / b - 1)
        tol = 5e-7 if key.startswith(("rms", "wk")) else 5e-5 if key == "max_voltage" else 1e-6
        assert np.all(diff[key] <= tol), (key, diff[key])
    assert max(float(np.max(d[:-1])) for d in diff.values()) > 1e-9  # single precision is in effect
    assert all(float(d[-1]) == 0.0 for d in diff.values())  # ROS2 stays float64
    with pytest.raises(js.InputError):
        js.simulate_batch(plant, K[:1], road, duration=0.1, dtype="float16")


def test_compensated_add_keeps_a_float32_sum_to_its_rounding():
    """Kahan's sum of 20 000 float32 increments (a state advanced over a run) stays within a
    few ulps of the exact sum, where plain float32 addition drifts by far more: the reason the
    float32 path carries a compensation."""
    from jaxsusp.solvers import compensated_add

    rng = np.random.default_rng(0)
    dx = (1e-4 * (1 + 0.1 * rng.standard_normal(20_000))).astype(np.float32)
    exact = float(np.float32(0.1)) + np.sum(dx.astype(np.float64))  # from the scan's own start

    def run(compensate):
        def body(carry, d):
            x, c = carry
            return (compensated_add(x, c, d) if compensate else (x + d, c)), None
        start = (jnp.float32(0.1), jnp.float32(0.0))
        return float(jax.lax.scan(body, start, jnp.asarray(dx))[0][0])

    ulp = float(np.spacing(np.float32(exact)))
    assert abs(run(True) - exact) <= 2 * ulp
    assert abs(run(False) - exact) > 10 * ulp  # measured: 34 ulps


def test_crossing_refinement_is_per_member(plant, road, reference):
    """The repeat of an interval where x6 changes sign (RK4.refine) takes a member's own
    crossings only: the same metrics alone as beside 7 others, and closer to scipy (DOP853)
    than plain RK4 at its substeps (measured here, 2 s: 1.3e-7 against 3.5e-7; 5 s on the
    bench's first set: 3.1e-7 against 1.2e-6)."""
    from jaxsusp.metrics import MetricsObserver
    from jaxsusp.rollout import rollout
    from jaxsusp.solvers import RK4

    K = _bench_like(8)
    batch = js.simulate_batch(plant, K, road, duration=2.0)
    alone = js.simulate_batch(plant, K[:1], road, duration=2.0)
    np.testing.assert_allclose(batch.rms_accel[0], alone.rms_accel[0], rtol=1e-12)
    ref, _ = reference(("fast-refine",), plant, "fuzzy", K[0], road, duration=2.0)
    plain = jax.jit(lambda k: rollout(plant, js.FuzzyPDC(k), road, RK4(3), MetricsObserver(1e-3), 2000, 1e-3)[0])
    err_plain = abs(float(plain(jnp.asarray(K[0])).rms_accel) / ref["rms_accel"] - 1)
    err = abs(float(alone.rms_accel[0]) / ref["rms_accel"] - 1)
    assert err < 0.5 * err_plain, (err, err_plain)


def test_fine_steps_take_no_crossing_repeat(plant, road, reference):
    """At REFINE_BELOW substeps and more an interval where x6 changes sign is not integrated
    again: paper26 (12 substeps) gets plain RK4's metrics in a small (traced-count) group, and
    they are within 1e-6 of scipy (DOP853) without the repeat."""
    from jaxsusp.metrics import MetricsObserver
    from jaxsusp.rollout import rollout
    from jaxsusp.simulate import REFINE_BELOW
    from jaxsusp.solvers import RK4

    K = js.load_gains("paper26")
    assert solver_histogram(plant, K[None]) == {"rk4x12": 1} and 12 >= REFINE_BELOW
    m = js.simulate_batch(plant, K[None], road, duration=2.0)
    plain = rollout(plant, js.FuzzyPDC(jnp.asarray(K)), road, RK4(12), MetricsObserver(1e-3), 2000, 1e-3)[0]
    refined = rollout(plant, js.FuzzyPDC(jnp.asarray(K)), road, RK4(12, 2), MetricsObserver(1e-3), 2000, 1e-3)[0]
    assert float(refined.rms_accel) != float(plain.rms_accel)  # the repeat would change them
    for name in ("rms_accel", "rms_zs", "max_voltage"):
        # the repeat moved rms_accel by 2.6e-11 here; the table against the phasors: 3e-16
        np.testing.assert_allclose(getattr(m, name)[0], float(getattr(plain, name)), rtol=1e-13)
    ref, _ = reference(("fast-fine",), plant, "fuzzy", K, road, duration=2.0)
    assert abs(float(m.rms_accel[0]) / ref["rms_accel"] - 1) < 1e-6


def test_a_search_generations_group_repeats_its_crossing_members_only():
    """A search generation's group (16 designs x 7 scenarios on each of 2 host devices) is
    large enough for the gathered repeat, which takes an eighth of it (at least 8)."""
    from jaxsusp.rollout import REPEAT_GATHER_FROM, repeat_capacity

    assert 8 * 7 < REPEAT_GATHER_FROM <= 16 * 7  # 8 designs a device and fewer: whole-batch repeat
    assert [repeat_capacity(n) for n in (4, 8, 64, 112, 2048, 2800)] == [4, 8, 8, 14, 256, 350]


def test_repeating_the_crossing_members_only_equals_repeating_the_batch(plant, road, monkeypatch):
    """The repeat of crossing intervals, computed for the members that crossed only (gathered
    from the batch) or for the whole batch, gives every member the same metrics: the choice
    is the capacity of the gathered repeat (REPEAT_FRACTION, REPEAT_MIN), forced here both ways
    (and the gathered repeat for a batch below REPEAT_GATHER_FROM)."""
    import jaxsusp.rollout as rollout_module
    from jaxsusp.simulate import _run_gains as run_gains

    K = _bench_like(24, seed=5) * np.linspace(0.6, 1.4, 24)[:, None, None]  # crossings spread out
    assert set(solver_histogram(plant, K)) <= {"rk4x2", "rk4x3", "rk4x4"}
    runs = []
    for fraction, least in ((1, 1), (10**9, 1)):  # capacity: the whole batch, or one member
        monkeypatch.setattr(rollout_module, "REPEAT_FRACTION", fraction)
        monkeypatch.setattr(rollout_module, "REPEAT_MIN", least)
        monkeypatch.setattr(rollout_module, "REPEAT_GATHER_FROM", 1)  # this small batch too
        run_gains.clear_cache()  # the capacity is read when the program is traced
        runs.append(js.simulate_batch(plant, K, road, duration=1.0))
    run_gains.clear_cache()
    for name in ("rms_accel", "wk_rms_accel", "rms_zs", "max_voltage", "max_force"):
        a, b = (np.asarray(getattr(m, name)) for m in runs)
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)


#: Two certified designs of the grid's range (JAX backend, δ 0.1) that both take the stiff path
#: on iso-C:5@12: at (ε 0.02, ρ_p 7.4e-4) ROS2's 8 steps per ms leave the true trajectory after
#: about 4 s; at (ε 0.03, ρ_p 1e-3) they do not.
UNRESOLVED = np.array([[5833.176644548335, 5114.906528528387, 1208.5226534718831, -946.6215628672356, -0.34679887015433564, -302849.66479542473],
    [5532.318397267518, 4890.818829940261, 1168.9439200057077, -920.3104941294642, -0.3289075220213243, -311599.6018372568]])
RESOLVED = np.array([[3386.8703675509796, 3379.2561994605776, 740.6738504661369, -577.7605950507751, -0.2013512448408861, -187166.65038615742],
    [3158.225383866526, 3185.676744470531, 709.6984155125019, -557.5608476948024, -0.18775443804342143, -193449.76176940717]])


def test_ros2_flags_a_run_its_step_does_not_resolve():
    """ROS2's convergence check (flag 64) against diffrax's Kvaerno5 (rtol 1e-9), an
    independent implicit method with error control, on the same 5 s: the flagged run's peak
    voltage at 8 steps is several times Kvaerno5's (measured 43.7 V against 4.95 V) and its
    saturation share off (0.54 % against 0.08 %); the unflagged run's peak voltage agrees to
    1e-3.  With the check off (``voltage_tol=None``) the same run comes back valid."""
    from jaxsusp.metrics import FLAG_STIFF_STEP, MetricsObserver
    from jaxsusp.rollout import rollout
    from jaxsusp.scenarios import load_scenarios
    from jaxsusp.solvers import Adaptive, Rosenbrock

    sc = next(s for s in load_scenarios("train") if s.name.startswith("iso-C:5@12"))
    p, road = sc.params(), sc.road.build()
    K, eps = np.stack([UNRESOLVED, RESOLVED]), np.array([0.02, 0.03])
    assert solver_histogram(p, K) == {f"ros2x{ROSENBROCK_SUBSTEPS}": 2}
    m = js.simulate_batch(p, K, road, duration=5.0, eps=eps)
    assert m.flags[0] & FLAG_STIFF_STEP and not m.valid[0]
    assert m.flags[1] == 0 and m.valid[1]

    def run(solver, j):  # one member at a time: vmapped, Kvaerno5 failed on the first (flags 43)
        fn = jax.jit(lambda k, e: rollout(p, js.FuzzyPDC(k, e), road, solver, MetricsObserver(1e-3), 5000, 1e-3)[0])
        return fn(jnp.asarray(K[j]), eps[j])

    for j in (0, 1):
        # rtol 1e-9: at 1e-8 Kvaerno5's run of the first set went non-finite on 2 cores of an
        # AVX-512 AMD EPYC (flags 43; it had not on AVX2 machines); at 1e-7 and at 1e-9 it
        # gave the same peak voltage (4.9472 and 4.9471 V) and saturation share (0.08 %).
        ref = run(Adaptive("kvaerno5", 1e-9, 1e-11), j)
        assert bool(ref.valid)
        if j == 0:
            assert m.max_voltage[0] > 3.0 * float(ref.max_voltage)
            assert m.saturation_fraction[0] > 3.0 * float(ref.saturation_fraction)
        else:
            assert m.max_voltage[1] == pytest.approx(float(ref.max_voltage), rel=1e-3)
            assert m.saturation_fraction[1] == float(ref.saturation_fraction)
    assert int(run(Rosenbrock(ROSENBROCK_SUBSTEPS, voltage_tol=None), 0).flags) == 0


@pytest.mark.parametrize("members, size, p", [(112, 14, 0.05), (112, 14, 0.6), (7, 8, 0.3), (2048, 256, 0.02),
                                              (2048, 256, 0.95), (64, 8, 0.0), (64, 8, 1.0)])
def test_first_true_lists_what_nonzero_lists(members, size, p):
    """The gathered repeat's member list (a binary search of the running count) is
    jnp.nonzero's, fill included, on random flags of every density."""
    from jaxsusp.rollout import _first_true

    rng = np.random.default_rng(members + size)
    for _ in range(10):
        flags = jnp.asarray(rng.random(members) < p)
        want = jnp.nonzero(flags, size=size, fill_value=0)[0]
        idx, count = jax.jit(_first_true, static_argnums=1)(flags, size)
        np.testing.assert_array_equal(np.asarray(idx), np.asarray(want))
        np.testing.assert_array_equal(np.asarray(count), np.cumsum(np.asarray(flags)))


def test_a_loop_with_the_gathered_repeat_list_compiles_whole():
    """With configure()'s loop threshold, a scan whose body lists members by _first_true is
    compiled as one kernel (XLA:CPU marks it xla_cpu_small_call); nonzero's scatter would
    keep it a loop of kernels.  Checked where jaxlib has the option (0.7 to 0.11)."""
    import jaxlib

    from jaxsusp.rollout import _first_true

    version = tuple(int(v) for v in jaxlib.__version__.split(".")[:2])
    if jax.default_backend() != "cpu" or not (0, 7) <= version < (0, 12):
        pytest.skip("the hoisting option is jaxlib 0.7-0.11's, on a CPU")

    def run(x):
        def body(c, _):
            idx, _ = _first_true(c > 0.5, 4)
            return c * 0.999 + 1e-3 * jnp.sum(c[idx]), None
        return jax.lax.scan(body, x, None, length=100)[0]

    text = jax.jit(run).lower(jnp.linspace(0.0, 1.0, 16)).compile().as_text()
    assert "xla_cpu_small_call" in text
