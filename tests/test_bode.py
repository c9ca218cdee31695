"""Frequency responses: the linearisation, ``jaxsusp bode``, and the stepped-sine measurement.

The linear gains are checked against python-control's frequency_response of a model typed
here by hand from the paper's equations (absolute coordinates z_s, z_u, road displacement as
the input: no code of jaxsusp.linear or jaxsusp.model), and against stepped sines through the
nonlinear simulator at a small road amplitude; the eigenvalues against the simulated free
response after a small bump.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp.cli import main
from jaxsusp.dynamics import plant_matrices, vector_field
from jaxsusp.errors import InputError
from jaxsusp.linear import OUTPUTS, closed_loop, loop_matrices, modes, vertex_loops

FREQS = (1.0, 5.0, 10.0)
#: Tables 1 and 2 of the paper, typed again (SI).
MS, MU, CS, KS, KT = 290.0, 59.0, 1000.0, 16812.0, 190000.0
ALPHA, BETA, GAM, PS, AS, TAU, KC, CSKY = 4.515e13, 1.0, 1.545e9, 10342500.0, 3.35e-4, 0.003, 0.001, 3000.0
PAPER24 = np.array([[702.2128, 318.4156, 91.0434, -84.6707, -0.0426, -2.1854e4],
                    [746.8704, 335.1144, 86.4629, -79.7999, -0.0453, -2.3622e4]])


def hand_model(kind: str) -> control.StateSpace:
    """Quarter car + actuator in states q = [z_s, z_u, ż_s, ż_u, F_a, x_v], input z_r.

    m_s z̈_s = −k_s(z_s − z_u) − c_s(ż_s − ż_u) + F,  m_u z̈_u = k_s(z_s − z_u) + c_s(ż_s − ż_u)
    − k_t(z_u − z_r) − F;  Ḟ = −βF − αA_s²(ż_s − ż_u) + γA_s√P_s·x_v;  ẋ_v = (−x_v + K_c u)/τ;
    u = K_h·[z_s − z_u, z_u − z_r, ż_s, ż_u, F, x_v] with h1 = (3600 − √P_s)/800.
    """
    A = np.zeros((6, 6))
    B = np.zeros((6, 1))
    A[0, 2] = A[1, 3] = 1.0
    spring = np.array([-KS, KS, -CS, CS, 0.0, 0.0])  # force of spring and damper on the body
    A[2] = spring / MS
    A[3] = -spring / MU
    A[3, 1] -= KT / MU
    B[3, 0] = KT / MU
    force = np.zeros(6)
    if kind == "skyhook":
        force[2] = -CSKY
    elif kind == "paper24":
        force[4] = 1.0
    A[2] += force / MS
    A[3] -= force / MU
    u = np.zeros(6)
    du = 0.0
    if kind == "paper24":
        A[4, 2], A[4, 3], A[4, 4], A[4, 5] = -ALPHA * AS**2, ALPHA * AS**2, -BETA, GAM * AS * math.sqrt(PS)
        h1 = (3600.0 - math.sqrt(PS)) / 800.0
        k = h1 * PAPER24[0] + (1 - h1) * PAPER24[1]
        u = np.array([k[0], k[1] - k[0], k[2], k[3], k[4], k[5]])  # k·x in the absolute states
        du = -k[1]
        A[5] = -np.eye(6)[5] / TAU + KC / TAU * u
        B[5, 0] = KC / TAU * du
    C = np.vstack([A[2], [1, -1, 0, 0, 0, 0], [0, KT, 0, 0, 0, 0], force, u])
    D = np.array([[0.0], [0.0], [-KT], [0.0], [du]])
    return control.ss(A, B, C, D)


def _bode(capsys, *args) -> dict:
    rc = main(["bode", "--json", *args])
    out = capsys.readouterr().out
    assert rc == 0
    return json.loads(out)


def test_bode_json_against_hand_model_and_stepped_sines(capsys):
    out = _bode(capsys, "--gains", "paper24", "--freqs", "1,5,10", "--amplitudes", "0.0001",
                "--sine-freqs", "1,5,10")
    assert out["frequency_hz"] == list(FREQS)
    assert set(out["magnitude"]) == {"passive", "skyhook", "paper24"}
    for label, mag in out["magnitude"].items():
        resp = control.frequency_response(hand_model(label), 2 * np.pi * np.array(FREQS))
        ref = np.asarray(resp.magnitude).reshape(5, 3)
        for i, name in enumerate(OUTPUTS):
            np.testing.assert_allclose(mag[name], ref[i], rtol=1e-8, atol=1e-9, err_msg=f"{label} {name}")
    # At 0.1 mm the valve stays far from saturation and f within 0.02 % of √P_s: linear.
    meas = out["measured"]["paper24"]
    assert meas["amplitude_m"] == [0.0001] and all(meas["valid"][0])
    for name in OUTPUTS:
        np.testing.assert_allclose(meas[name][0], out["magnitude"]["paper24"][name], rtol=0.01, err_msg=name)
    assert list(out["measured"]) == ["paper24"]  # the ideal-force baselines are linear


def test_large_amplitude_bends_the_response():
    """At 25 mm (the amplitude of road (25)'s 1 Hz component) the valve saturates at 4.6 Hz for
    about half the window, the run staying valid: the measured acceleration gain there departs
    from the linear one (measured: 1.66 times it), while at 1 Hz, where nothing saturates, the
    two agree within 2 %."""
    from jaxsusp.commands.bode import transmissibility

    p = js.plant_params()
    res = transmissibility(p, {"paper24": js.make_controller("fuzzy", "paper24")}, [1.0, 4.6], [0.025], [1.0, 4.6])
    r, lin = res["measured"]["paper24"], res["magnitude"]["paper24"]
    assert r.valid.all()
    assert r.saturation_fraction[0, 0] == 0 and r.saturation_fraction[0, 1] > 0.2
    assert abs(r.gains["accel"][0, 0] / lin["accel"][0] - 1) < 0.02
    assert r.gains["accel"][0, 1] > 1.3 * lin["accel"][1]


def test_linearisation_is_the_jacobian_of_the_vector_field():
    p = js.plant_params()
    m = plant_matrices(p)
    for kind in ("paper24", "paper27"):
        ctrl = js.make_controller("fuzzy", kind)
        A, b1, _ = loop_matrices(p, ctrl)
        J = np.asarray(jax.jacfwd(lambda x: vector_field(m, ctrl, x, 0.0))(jnp.zeros(6)))
        Jw = np.asarray(jax.grad(lambda w: vector_field(m, ctrl, jnp.zeros(6), w)[3])(0.0))
        np.testing.assert_allclose(A, J, rtol=1e-12, atol=1e-9)
        assert Jw == pytest.approx(b1[3, 0])
    sky = js.Skyhook()
    J = np.asarray(jax.jacfwd(lambda x: vector_field(m, sky, x, 0.0))(jnp.zeros(6)))
    np.testing.assert_allclose(loop_matrices(p, sky)[0], J[:4, :4], rtol=1e-12)
    # The loop at x = 0 is the membership-weighted sum of the two vertex loops.
    K = js.load_gains("paper24")
    v1, v2 = vertex_loops(p, K)
    h1 = (3600.0 - math.sqrt(PS)) / 800.0
    np.testing.assert_allclose(closed_loop(p, js.FuzzyPDC(jnp.asarray(K))).A, h1 * v1.A + (1 - h1) * v2.A,
                               rtol=1e-12, atol=1e-6)
    # The two inputs give the same road: from z_r the response is jω times that from w = ż_r.
    sys = closed_loop(p, js.make_controller("fuzzy", "paper24"))
    w = 2 * np.pi * np.array(FREQS)
    gz, gw = (np.asarray(control.frequency_response(sys[:, i], w).complex).reshape(5, -1) for i in (0, 1))
    np.testing.assert_allclose(gz, 1j * w * gw, rtol=1e-9)
    assert closed_loop(p, js.Passive()).input_labels == ["z_r", "w"]
    assert closed_loop(p, js.Passive()).output_labels == list(OUTPUTS)


def _free_response_eigenvalues(ctrl, t0=0.6, t1=3.0, dt=1e-3):
    """Eigenvalues of the 4 slow modes fitted to the simulated free response after a 10 µm,
    50 ms bump (exact dynamic mode decomposition of the sampled states, rank 4).

    Small on purpose: paper24's two body poles (−0.95, −1.17 s⁻¹) are close, so the
    nonlinearity moves them easily; measured after a 1 mm bump the fit already merges them
    into one pair −1.06 ± 0.05j s⁻¹, after 10 µm it finds both within 0.1 %.
    """
    p = js.plant_params()
    road = js.bump_road(height=1e-5, length=0.5, speed=10.0, start=0.5)
    _, tr = js.simulate(p, ctrl, road, t1, dt, record=True)
    t, X = np.asarray(tr.t), np.asarray(tr.x)
    Z = X[(t >= t0) & (t <= t1)].T
    scale = np.sqrt(np.mean(Z**2, axis=1))
    Z = Z[scale > 0] / scale[scale > 0, None]
    U, s, Vt = np.linalg.svd(Z[:, :-1], full_matrices=False)
    U, s, V = U[:, :4], s[:4], Vt[:4].T
    mu = np.linalg.eigvals(U.T @ Z[:, 1:] @ V / s)
    return np.log(mu.astype(complex)) / dt


@pytest.mark.parametrize("kind", ["passive", "paper24"])
def test_eigenvalues_match_the_simulated_free_response(kind):
    p = js.plant_params()
    ctrl = js.make_controller("fuzzy", kind) if kind.startswith("paper") else js.Passive()
    lin = [m for m in modes(closed_loop(p, ctrl)) if m.kind != "actuator"]
    fitted = _free_response_eigenvalues(ctrl)
    fitted = fitted[fitted.imag >= 0]
    body = [m for m in lin if m.kind == "body"]
    if kind == "passive":  # an oscillatory body mode near 1.15 Hz
        assert len(body) == 1 and body[0].damped_hz == pytest.approx(1.146, abs=1e-3)
    else:  # paper24 damps the body mode past critical: two real poles, −0.95 and −1.17 s⁻¹
        assert len(body) == 2 and all(m.damped_hz == 0 for m in body)
    for m in lin:
        near = fitted[np.argmin(np.abs(fitted - m.eigenvalue))]
        assert -near.real == pytest.approx(m.decay_rate, rel=0.01), m
        assert near.imag / (2 * np.pi) == pytest.approx(m.damped_hz, rel=0.01, abs=1e-3), m


def test_bad_input_is_one_line_and_status_2(capsys):
    linear_only = ["--amplitudes", "none"]
    for args in (["--gains", "paper99", *linear_only], ["--freqs", "1,-2", *linear_only], ["--amplitudes", "x"],
                 ["--f-range", "5", "1", *linear_only], ["--baselines", "lqr", *linear_only],
                 ["--plot", "fig.pdf", *linear_only], ["--sine-freqs", "1000"]):
        assert main(["bode", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("jaxsusp: error:"), (args, err)
    r = subprocess.run([sys.executable, "-m", "jaxsusp.cli", "bode", "--gains", "nofile.json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    with pytest.raises(InputError):
        closed_loop(js.plant_params(), object())
