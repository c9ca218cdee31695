"""The JAX simulator against the independent scipy solve_ivp reference (DOP853, rtol 1e-10)."""

import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.metrics import FLAG_STEP_FAILURE, FLAG_TYRE_LIFT
from jaxsusp.reference import _road as reference_road
from jaxsusp.simulate import _run_one, substeps_of
from jaxsusp.solvers import Adaptive

CASES = [("passive", None), ("skyhook", None), ("fuzzy", "paper24"), ("fuzzy", "paper26"), ("fuzzy", "paper27")]
RTOL = 5e-3  # 0.5 %; measured agreement is ~1e-7


def _reference_peak_zs(ref_states, road, dt=1e-3):
    """max |z_s| on the sample grid from the reference's states: z_s = x1 + x2 + z_r [m]."""
    t = dt * np.arange(1, len(ref_states) + 1)
    zr = np.array([reference_road(road, tk)[0] for tk in t])
    return float(np.max(np.abs(ref_states[:, 0] + ref_states[:, 1] + zr)))


def _compare(ours, ref, rtol=RTOL, flags=0, states=None, road=None):
    assert ref["success"]
    assert int(ours.flags) == flags and bool(ours.valid) == (flags == 0)
    for key in ("rms_accel", "rms_zs", "max_deflection", "rms_tyre_load", "max_force"):
        assert float(getattr(ours, key)) == pytest.approx(ref[key], rel=rtol, abs=1e-9), key
    if states is not None:
        assert float(ours.peak_zs) == pytest.approx(_reference_peak_zs(states, road), rel=rtol)


@pytest.mark.parametrize("controller,gains", CASES)
def test_paper_road_matches_reference(plant, road, reference, controller, gains):
    K = js.load_gains(gains) if gains else None
    ref, X = reference(("paper", controller, gains), plant, controller, K, road)
    ours, _ = js.simulate(plant, js.make_controller(controller, gains), road)
    _compare(ours, ref, states=X, road=road)
    if controller == "fuzzy":
        assert float(ours.max_voltage) == pytest.approx(ref["max_voltage"], rel=1e-3)


@pytest.mark.parametrize("controller,gains", [("passive", None), ("skyhook", None), ("fuzzy", "paper24"), ("fuzzy", "paper27")])
def test_perturbed_plant_matches_reference(reference, road, controller, gains):
    p = js.plant_params(ms=348.0, kt=170000.0, cs=1200.0, tau=0.004)
    K = js.load_gains(gains) if gains else None
    ref, _ = reference(("perturbed", controller, gains), p, controller, K, road, duration=3.0)
    ours, _ = js.simulate(p, js.make_controller(controller, gains), road, duration=3.0)
    _compare(ours, ref)


@pytest.mark.parametrize("controller,gains", [("passive", None), ("skyhook", None), ("fuzzy", "paper24"), ("fuzzy", "paper26")])
def test_iso_road_matches_reference(plant, reference, controller, gains):
    iso = js.iso8608_road("C", speed=15.0, seed=3, n_components=60)
    K = js.load_gains(gains) if gains else None
    ref, X = reference(("iso", controller, gains), plant, controller, K, iso, duration=3.0)
    ours, _ = js.simulate(plant, js.make_controller(controller, gains), iso, duration=3.0)
    _compare(ours, ref, states=X, road=iso)


def test_bump_road_matches_reference(plant, reference):
    bump = js.bump_road(height=0.03, length=1.0, speed=10.0, start=0.2)
    K = js.load_gains("paper24")
    # A hard bump: saturation, |F_a| near P_s·A_s, h clipped.  rtol 1e-9 (1e-10 costs 20×).
    ref, X = reference(("bump",), plant, "fuzzy", K, bump, duration=1.5, rtol=1e-9, atol=1e-11)
    ours, _ = js.simulate(plant, js.FuzzyPDC(K), bump, duration=1.5)
    # The wheel leaves the road on this bump (the reference's own states say so): the run is
    # flagged as tyre lift-off, its metrics still match.
    static = (plant.ms + plant.mu) * plant.gravity
    lift = np.abs(plant.kt * X[:, 1]) > static
    assert lift.any()
    _compare(ours, ref, flags=FLAG_TYRE_LIFT, states=X, road=bump)
    assert float(ours.tyre_lift_fraction) == pytest.approx(lift.mean(), abs=2e-3)
    assert float(ours.peak_tyre_load) == pytest.approx(np.abs(plant.kt * X[:, 1]).max(), rel=1e-3)
    # The bump drives the actuator out of the ±800 N T-S region and the valve into saturation
    # (both shares are well above one sample in the reference), so both counts are exercised.
    # abs 2e-3 = 3 samples of 1500: a sample on the threshold may fall either way.
    assert plant.force_region == 800.0 and plant.ulim == 2.5
    outside = np.abs(X[:, 4]) > 800.0
    assert 0.01 < outside.mean() < 0.99 and ref["saturation_fraction"] > 0.01
    assert float(ours.ts_violation) == pytest.approx(outside.mean(), abs=2e-3)
    assert float(ours.saturation_fraction) == pytest.approx(ref["saturation_fraction"], abs=2e-3)


def test_stiff_candidate_is_simulated_correctly_or_flagged(plant, road, reference):
    """A spool gain of −4e7 puts a closed-loop pole near −1.3e7 s⁻¹: RK4 at any practical step
    is unstable, so the batch sends it to the implicit solver; compare with scipy's Radau."""
    K = js.load_gains("paper24")
    K[:, 5] = -4e7
    ref, _ = reference(("stiff",), plant, "fuzzy", K, road, duration=1.0, method="Radau", rtol=1e-8, atol=1e-10)
    m = js.simulate_batch(plant, K[None], road, duration=1.0)
    if m.valid[0]:
        assert m.rms_accel[0] == pytest.approx(ref["rms_accel"], rel=RTOL)
        assert m.rms_zs[0] == pytest.approx(ref["rms_zs"], rel=RTOL)
    else:
        assert np.isnan(m.rms_accel[0]) and m.flags[0] != 0
    flagged = js.simulate_batch(plant, K[None], road, duration=1.0, stiff="flag")
    assert not flagged.valid[0] and np.isnan(flagged.rms_accel[0])


def test_rk4_beyond_its_stability_limit_is_wrong(plant, road, reference):
    """Why the step is chosen from the spectra: a fixed step past the limit gives a wrong
    answer that still looks plausible, and the automatic choice does not."""
    K = js.load_gains("paper26")
    ref, _ = reference(("paper", "fuzzy", "paper26"), plant, "fuzzy", K, road)
    # 5 substeps: a step 1.62x RK4's stability limit for paper26's closed loop.  How wrong the
    # answer comes out depends on rounding (the unstable mode grows from it until saturation
    # bounds it): at 1.35x it was 0.13 % off, and 0.076 % once the road's phasors were rotated
    # instead of re-evaluated; at 1.62x it is 0.17 % off, still a plausible number.
    bad, _ = js.simulate(plant, js.FuzzyPDC(K), road, substeps=5)
    good, _ = js.simulate(plant, js.FuzzyPDC(K), road)
    assert abs(float(bad.rms_accel) / ref["rms_accel"] - 1) > 1e-3
    assert abs(float(good.rms_accel) / ref["rms_accel"] - 1) < 1e-5


def test_single_run_takes_the_implicit_path_and_matches_radau(plant, road, reference):
    """simulate() of one stiff gain set (spool gain −4e7: RK4 unstable at any practical step)
    chooses the implicit Kvaerno5 path by itself; its metrics match scipy's Radau."""
    K = js.load_gains("paper24")
    K[:, 5] = -4e7
    assert substeps_of(plant, js.FuzzyPDC(K), 1e-3) == 0  # the automatic choice: implicit
    ref, X = reference(("stiff",), plant, "fuzzy", K, road, duration=1.0, method="Radau", rtol=1e-8, atol=1e-10)
    ours, _ = js.simulate(plant, js.FuzzyPDC(K), road, duration=1.0)
    _compare(ours, ref, states=X, road=road)


def test_adaptive_step_failure_is_flagged(plant, road):
    """An adaptive run that runs out of steps (4 steps for 100 samples) is flagged
    FLAG_STEP_FAILURE and invalid (the samples past the failure are not finite, so other bits
    are set too); the same road and gains integrate validly with room enough (the implicit
    single run above).  The bit itself is what must say why."""
    ctrl = js.FuzzyPDC(js.load_gains("paper24"))
    short, _ = _run_one(plant, ctrl, road, Adaptive(method="tsit5", max_steps=4), 100, 1e-3, False)
    assert int(short.flags) & FLAG_STEP_FAILURE and not bool(short.valid)
