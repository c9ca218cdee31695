"""Batched simulation equals one-by-one simulation, and bad members stay in their rows."""

import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.metrics import FLAG_NONFINITE, FLAG_UNSTABLE
from jaxsusp.params import stack_params


@pytest.fixture(scope="module")
def gains():
    return np.stack([js.load_gains(n) for n in ("paper24", "paper26", "paper27")])


def test_batch_equals_one_by_one(plant, road, gains):
    m = js.simulate_batch(plant, gains, road, duration=2.0)
    for i, K in enumerate(gains):
        solo, _ = js.simulate(plant, js.FuzzyPDC(K), road, duration=2.0)
        for name in ("rms_accel", "peak_accel", "max_force", "max_voltage", "saturation_fraction"):
            assert getattr(m, name)[i] == pytest.approx(float(getattr(solo, name)), rel=1e-12, abs=1e-15)


def test_bad_members_do_not_poison_the_batch(plant, road, gains):
    nan = gains[0].copy()
    nan[0, 0] = np.nan
    unstable = gains[0].copy()
    unstable[:, 4] = 2.0  # positive force feedback: an eigenvalue in the right half plane
    batch = np.concatenate([gains[:1], nan[None], unstable[None], gains[1:2]])
    m = js.simulate_batch(plant, batch, road, duration=1.0)
    clean = js.simulate_batch(plant, gains[:2], road, duration=1.0)
    assert list(m.valid) == [True, False, False, True]
    assert m.flags[1] == FLAG_NONFINITE and m.flags[2] == FLAG_UNSTABLE
    assert np.isnan(m.rms_accel[1]) and np.isnan(m.rms_accel[2])
    np.testing.assert_allclose(m.rms_accel[[0, 3]], clean.rms_accel, rtol=1e-12)


def test_runtime_divergence_is_flagged_in_its_row(plant, road, gains):
    """A plant that leaves the model's validity (|F_a| → P_s·A_s) mid-run is flagged."""
    weak = js.plant_params(Ps=1.5e6)  # P_s·A_s ≈ 500 N: paper24 needs more force than that
    m = js.simulate_batch(weak, gains[:1], road, duration=2.0)
    assert not m.valid[0] and m.flags[0] & 2


def test_batch_over_roads_and_plants(plant, gains):
    roads = [js.paper_road(), js.iso8608_road("B", 20.0, seed=1, n_components=40)]
    plants = [plant, js.plant_params(ms=320.0)]
    m = js.simulate_batch(stack_params(plants), gains[:2], js.stack_roads(roads), duration=1.0,
                          road_batched=True, plant_batched=True)
    assert m.rms_accel.shape == (2, 2, 2)
    for a, p in enumerate(plants):
        for b, r in enumerate(roads):
            solo = js.simulate_batch(p, gains[:2], r, duration=1.0)
            np.testing.assert_allclose(m.rms_accel[a, b], solo.rms_accel, rtol=1e-10)


def test_batch_rejects_bad_shapes(plant, road):
    with pytest.raises(js.InputError):
        js.simulate_batch(plant, np.zeros((3, 6)), road)
    with pytest.raises(js.InputError):
        js.simulate_batch(plant, np.zeros((1, 2, 6)), road, duration=-1.0)


def test_paired_batch_on_tabulated_roads_matches_scipy(reference, gains):
    """The batch path reads ISO and bump roads off a table (computed once per schedule):
    against solve_ivp (DOP853, rtol 1e-10) its RMS metrics agree to 1e-6, for RK4 at 3
    (paper24) and at 12 (paper26) substeps, each plant on its own road."""
    roads = [js.iso8608_road("C", speed=12.0, seed=4, n_components=200),
             js.bump_road(height=0.02, length=3.0, speed=6.0, start=0.2)]
    plants = [js.plant_params(), js.plant_params(ms=370.0)]
    m = js.simulate_batch(stack_params(plants), gains[:2], js.stack_roads(roads), duration=2.0, paired=True)
    assert m.rms_accel.shape == (2, 2) and np.all(m.valid)
    for s, (p, r) in enumerate(zip(plants, roads)):
        for j, name in enumerate(("paper24", "paper26")):
            ref, _ = reference(("tabulated", s, name), p, "fuzzy", gains[j], r, duration=2.0)
            assert ref["success"]
            for key in ("rms_accel", "rms_zs", "rms_tyre_load"):
                assert getattr(m, key)[s, j] == pytest.approx(ref[key], rel=1e-6), (s, name, key)


def test_paired_scenarios_of_several_horizons_in_one_batch(gains):
    """Scenarios of different horizons share one batch (run to the longest, each observed
    over its own): each equals its own run at its own horizon."""
    roads = [js.iso8608_road("B", speed=20.0, seed=2, n_components=50), js.bump_road(height=0.03, length=3.0, speed=6.0)]
    plants = [js.plant_params(), js.plant_params(ms=370.0)]
    durations = (1.5, 0.7)
    m = js.simulate_batch(stack_params(plants), gains[:2], js.stack_roads(roads), durations, paired=True)
    for s, (p, r, d) in enumerate(zip(plants, roads, durations)):
        solo = js.simulate_batch(p, gains[:2], r, d)
        for name in ("rms_accel", "wk_rms_accel", "max_force", "saturation_fraction", "peak_tyre_load"):
            np.testing.assert_allclose(getattr(m, name)[s], getattr(solo, name), rtol=1e-12, atol=1e-15)
    with pytest.raises(js.InputError):
        js.simulate_batch(plants[0], gains[:2], roads[0], (1.0, 2.0))


def test_bad_members_stay_in_their_rows_of_a_scenario_batch(plant, gains):
    """Non-finite and unstable gain sets in a paired batch of two horizons: flagged on every
    scenario, NaN metrics, and the good members equal to a batch without them."""
    nan = gains[0].copy()
    nan[1, 2] = np.inf
    unstable = gains[0].copy()
    unstable[:, 4] = 2.0
    batch = np.concatenate([gains[:1], nan[None], unstable[None], gains[1:2]])
    plants = stack_params([plant, js.plant_params(ms=240.0)])
    roads = js.stack_roads([js.paper_road(), js.iso8608_road("A", 25.0, seed=3, n_components=30)])
    m = js.simulate_batch(plants, batch, roads, (0.8, 0.4), paired=True)
    clean = js.simulate_batch(plants, gains[:2], roads, (0.8, 0.4), paired=True)
    assert m.valid.tolist() == [[True, False, False, True]] * 2
    assert np.all(m.flags[:, 1] == FLAG_NONFINITE) and np.all(m.flags[:, 2] == FLAG_UNSTABLE)
    assert np.all(np.isnan(m.rms_accel[:, 1:3]))
    np.testing.assert_allclose(m.rms_accel[:, [0, 3]], clean.rms_accel, rtol=1e-12)


def test_schedule_packs_small_groups_one_per_device():
    """Every member that is not flagged sits in exactly one call, inside its own device's
    share; small groups of one method share a call (one a device, each its own count), a
    group above PACK_PER_DEVICE and the ROS2 group keep calls of their own."""
    from jaxsusp.routes import FLAGGED, ROS2
    from jaxsusp.schedule import PACK_PER_DEVICE, calls

    sizes = {1: 8, 2: 4, 3: 4, 4: 1, 6: 2, 12: 2, ROS2: 1, FLAGGED: 3}
    route = np.concatenate([np.full(n, r) for r, n in sizes.items()] + [np.full(PACK_PER_DEVICE + 5, 8)])
    route = np.random.default_rng(0).permutation(route)
    out = calls(route, 2)
    seen = np.concatenate([m for c in out for m, _ in c.parts])
    assert np.array_equal(np.sort(seen), np.flatnonzero(route != FLAGGED))
    for c in out:
        per = c.padded.size // 2
        assert c.padded.size % 2 == 0 and len(c.routes) == 2
        assert len({r == ROS2 for r in c.routes}) == 1  # one method a call
        for members, offset in c.parts:
            device = offset // per
            np.testing.assert_array_equal(c.padded[offset:offset + members.size], members)
            assert (offset + members.size <= (device + 1) * per) or len(c.parts) == 1
            assert np.all(route[members] == c.routes[device])
    packed = [c for c in out if len(c.parts) > 1]
    # the six small RK4 groups pair up; the group of PACK_PER_DEVICE + 5 and ROS2's do not
    assert len(packed) == 3 and len(out) == 5


def test_packed_small_groups_give_each_member_its_own_result(plant, road):
    """Members at six integrators (RK4 at 3, 4, 6, 8 and 12 substeps, ROS2), small groups
    that share calls one a device (when there are two devices), get the metrics each gets
    in a batch of its own."""
    import jax

    from jaxsusp.routes import route_of
    from jaxsusp.schedule import calls
    from jaxsusp.simulate import batch_substeps

    K0 = js.load_gains("paper24")
    K = np.stack([K0 * np.r_[1, 1, 1, 1, 1, s] for s in (1.0, 0.9, 1.3, 1.5, 2.0, 3.0, 4.0)])
    route = route_of(batch_substeps(plant, K, 1e-3), "implicit")
    assert len(set(route.tolist())) == 6
    if jax.local_device_count() > 1:
        assert any(len(c.parts) > 1 for c in calls(route, jax.local_device_count()))
    m = js.simulate_batch(plant, K, road, duration=1.0)
    for i in range(len(K)):
        solo = js.simulate_batch(plant, K[i:i + 1], road, duration=1.0)
        assert bool(solo.valid[0]) and bool(m.valid[i])
        for name in ("rms_accel", "wk_rms_accel", "max_voltage", "max_force"):
            assert getattr(m, name)[i] == pytest.approx(float(getattr(solo, name)[0]), rel=1e-12, abs=0)
