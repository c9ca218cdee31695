"""The closed loop linearised at the equilibrium x = 0, as python-control state-space models.

About x = 0 the loop is exactly linear to first order: the valve term γ·A_s·f(x5, x6)·x6 has
derivative γ·A_s·f₀ in x6 and 0 in x5 (it is multiplied by x6 = 0), and the PDC law
(h1(f)K1 + h2(f)K2)·x varies with f only through a product with K·x = 0.  Hence

    A_cl = A(f₀) + B2·(h1(f₀)·K1 + h2(f₀)·K2),      f₀ = f(0, 0) = √P_s,

taken from the model's own matrices (:mod:`jaxsusp.model`).  The ideal-force baselines
(passive, skyhook) keep x5 = x6 = 0 in the simulator, so their loops have the four mechanical
states only, with the force law substituted for x5.

Inputs.  The simulator's disturbance is the road velocity w = ż_r (B1 of (3)); a response to
road *displacement* is s times that.  Both are offered on one 6-state (or 4-state) model,
in the coordinates ξ = x − B1·z_r, which make the displacement channel proper:

    ξ̇ = A ξ + [A·B1, B1]·[z_r, w]ᵀ,      y = C ξ + [C·B1, 0]·[z_r, w]ᵀ.

Driven by z_r alone this is the car on a road of displacement z_r (ξ is the state shifted by
B1·z_r); driven by w alone it is (3) on a road of velocity w.  The two inputs are two ways of
giving a road, not two roads: use one of them.

Outputs, SI units: sprung acceleration [m/s²], suspension travel x1 [m], dynamic tyre load
k_t·x2 [N], actuator force [N], valve voltage before the saturation [V].
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .controllers import Controller, FuzzyPDC, Passive, Skyhook
from .errors import InputError
from .model import disturbance_matrix, input_matrix, membership, state_matrix
from .params import PlantParams

INPUTS = ("z_r", "w")
#: Output names of every linearised loop, in order.
OUTPUTS = ("accel", "travel", "tyre_load", "force", "voltage")
OUTPUT_LABELS = {
    "accel": "sprung acceleration [m/s²]", "travel": "suspension travel [m]",
    "tyre_load": "dynamic tyre load [N]", "force": "actuator force [N]",
    "voltage": "valve voltage, commanded (before the saturation) [V]",
}
#: Units of the gain from road displacement to each output.
GAIN_UNITS = {"accel": "(m/s²)/m", "travel": "m/m", "tyre_load": "N/m", "force": "N/m", "voltage": "V/m"}
#: Modes faster than this [Hz] are classed as the actuator's (see :func:`modes`).
ACTUATOR_HZ = 30.0
STATES6 = ("x1_travel", "x2_tyre", "x3_vs", "x4_vu", "x5_force", "x6_spool")


def linear_point(p: PlantParams) -> tuple[float, float]:
    """(f₀, h1(f₀)): the nonlinearity (4) and membership h1 at x = 0 (f₀ = √P_s)."""
    f0 = float(np.sqrt(float(p.Ps)))
    return f0, float(membership(p, f0))


def loop_matrices(p: PlantParams, ctrl: Controller) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_cl, B1, C) of the loop at x = 0, x-coordinates, input w; C has the rows of OUTPUTS.

    Shapes: (n, n), (n, 1), (5, n) with n = 6 for a :class:`FuzzyPDC`, 4 for passive and
    skyhook.  Raises :class:`InputError` for another controller type (no linearisation known).
    """
    A0 = np.asarray(state_matrix(p, 0.0), float)
    b1 = np.asarray(disturbance_matrix(p), float)
    if isinstance(ctrl, FuzzyPDC):
        K = np.asarray(ctrl.K, float)
        if K.shape != (2, 6):
            raise InputError(f"one gain set (2, 6) per loop, got {K.shape}")
        f0, h1 = linear_point(p)
        return _valve_loop(p, np.asarray(state_matrix(p, f0), float), h1 * K[0] + (1.0 - h1) * K[1], b1)
    if isinstance(ctrl, (Passive, Skyhook)):
        # F_a = k_F·x (exactly linear): substitute it for x5 and drop the actuator states.
        kf = np.zeros(4)
        if isinstance(ctrl, Skyhook):
            kf[2] = -float(p.csky)
        A = A0[:4, :4] + np.outer(A0[:4, 4], kf)
        C = np.vstack([A[2], np.eye(4)[0], float(p.kt) * np.eye(4)[1], kf, np.zeros(4)])
        return A, b1[:4], C
    raise InputError(f"no linearisation for controller {type(ctrl).__name__}: use passive, skyhook or fuzzy")


def _valve_loop(p: PlantParams, A: np.ndarray, k: np.ndarray, b1: np.ndarray):
    """A + B2·k with the five outputs; k is the (6,) voltage gain at the operating point."""
    Acl = A + np.asarray(input_matrix(p), float) @ k[None, :]
    eye = np.eye(6)
    # Sprung acceleration is row 3 of ẋ: C of (10), since B1 and B2 have no entry there.
    C = np.vstack([Acl[2], eye[0], float(p.kt) * eye[1], eye[4], k])
    return Acl, b1, C


def _statespace(A, b1, C, name: str):
    import control

    n = A.shape[0]
    B = np.hstack([A @ b1, b1])
    D = np.hstack([C @ b1, np.zeros((C.shape[0], 1))])
    states = list(STATES6[:n])
    return control.ss(A, B, C, D, inputs=list(INPUTS), outputs=list(OUTPUTS), states=states, name=name)


def closed_loop(p: PlantParams, ctrl: Controller, name: str = "loop"):
    """The loop linearised at x = 0 as a ``control.StateSpace`` (inputs z_r, w; OUTPUTS)."""
    A, b1, C = loop_matrices(p, ctrl)
    return _statespace(A, b1, C, name)


def vertex_loops(p: PlantParams, K, name: str = "vertex"):
    """The two T-S vertex closed loops A_i + B2·K_i (f = f_min, f_max) as ``control.StateSpace``.

    ``K``: (2, 6).  These are the loops the LMIs (19) certify; the one at x = 0 lies between.
    """
    K = np.asarray(K, float).reshape(2, 6)
    b1 = np.asarray(disturbance_matrix(p), float)
    out = []
    for i, f in enumerate((float(p.fmin), float(p.fmax))):
        A, b, C = _valve_loop(p, np.asarray(state_matrix(p, f), float), K[i], b1)
        out.append(_statespace(A, b, C, f"{name}{i + 1}"))
    return tuple(out)


def displacement_gains(sys, f_hz) -> dict[str, np.ndarray]:
    """|y/z_r| per output at frequencies ``f_hz`` [Hz] (shape (F,)), by python-control."""
    import control

    f = np.asarray(f_hz, float)
    resp = control.frequency_response(sys[:, 0], 2.0 * np.pi * f)
    mag = np.asarray(resp.magnitude).reshape(len(OUTPUTS), f.size)
    return {name: mag[i] for i, name in enumerate(OUTPUTS)}


class Mode(NamedTuple):
    """One mode of a loop: an eigenvalue λ (the upper one of a complex pair)."""

    kind: str  #: body | wheel hop | actuator
    eigenvalue: complex  #: [1/s]
    natural_hz: float  #: |λ|/2π
    damped_hz: float  #: Im λ/2π (0 for a real pole)
    decay_rate: float  #: −Re λ [1/s]
    damping: float  #: −Re λ/|λ|


def modes(sys) -> list[Mode]:
    """Modes of a linearised loop, slowest first, each classed by its eigenvector.

    Modes below 30 Hz are told apart by where they move: a body mode moves the sprung mass
    more than the wheel (|ż_s| > |ż_u| in its eigenvector), a wheel-hop mode the opposite.
    Faster modes are the actuator's (spool, hydraulics): wheel hop lies at 9–10 Hz for the
    baselines and the paper's gains and reached 14 Hz for the stiffest searched design seen,
    which also had a real pole at 65 Hz that is no wheel motion.
    """
    lam, vec = np.linalg.eig(np.asarray(sys.A, float))
    out = []
    for j in np.argsort(np.abs(lam)):
        l = complex(lam[j])
        if l.imag < 0:
            continue
        mag = abs(l)
        if mag / (2 * np.pi) > ACTUATOR_HZ:
            kind = "actuator"
        else:
            kind = "body" if abs(vec[2, j]) > abs(vec[3, j]) else "wheel hop"
        out.append(Mode(kind, l, mag / (2 * np.pi), l.imag / (2 * np.pi), -l.real,
                        -l.real / mag if mag else 1.0))
    return out
