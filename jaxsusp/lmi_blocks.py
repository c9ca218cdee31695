"""The plant's matrices for the LMIs, their scaling, and the cvxpy blocks of (19) and (23).

What :class:`jaxsusp.lmi.LMIEngine` assembles its problems from: the plant as numpy
(:func:`plant_data`), in the scaled coordinates x = T·x̃ (:func:`scale_plant`), and the
block expressions Φ of (19) and the Schur form of (23), in whatever coordinates the
matrices passed are in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import jax
import numpy as np

from .errors import InputError
from .model import disturbance_matrix, input_matrix, output_matrix, vertex_matrices
from .params import PlantParams, plant_params

#: Diagonal of T [m, m, m/s, m/s, N, m].  Chosen by trial among magnitudes of x on road (25)
#: (1e-2, 1e-3, 0.1, 0.1, 1e2, 1e-5 and neighbours): this one gave verified points and the
#: lowest γ* across the paper's (ε, ρ_p); larger ones let Clarabel stop on violated points.
DEFAULT_SCALING = np.array([1e-2, 1e-3, 1.0, 1.0, 1e3, 1e-3])

# ---------------------------------------------------------------------------------------------
# Plant data and scaling


@dataclass(frozen=True)
class PlantLMIData:
    """Plant matrices as numpy, taken from :mod:`jaxsusp.model` (never copied)."""

    A: tuple[np.ndarray, np.ndarray]  #: vertices A1, A2 (6, 6) at f_min, f_max
    B1: np.ndarray  #: (6, 1) road velocity w [m/s]
    B2: np.ndarray  #: (6, 1) servo voltage u [V]
    C: np.ndarray  #: (1, 6) sprung acceleration z [m/s²]
    ulim: float  #: voltage limit [V]


def plant_data(p: PlantParams | None = None) -> PlantLMIData:
    """The matrices in float64, whatever the process's JAX precision (they span 1e-3 … 1e13)."""
    p = plant_params() if p is None else p
    with jax.enable_x64(True):
        A1, A2 = (np.asarray(A, float) for A in vertex_matrices(p))
        B1, B2, C = (np.asarray(f(p), float) for f in (disturbance_matrix, input_matrix,
                                                         output_matrix))
    return PlantLMIData((A1, A2), B1, B2, C, float(p.ulim))


@dataclass(frozen=True)
class Scaled:
    """The plant in x = T·x̃: Ã_i = T⁻¹A_iT, B̃ = T⁻¹B, C̃ = C·T.  ``T`` is the (6,) diagonal."""

    T: np.ndarray
    A: tuple[np.ndarray, np.ndarray]
    B1: np.ndarray
    B2: np.ndarray
    C: np.ndarray


def scale_plant(d: PlantLMIData, T) -> Scaled:
    T = np.asarray(DEFAULT_SCALING if T is None else T, dtype=float).reshape(6)
    if not (np.all(np.isfinite(T)) and np.all(T > 0)):
        raise InputError(f"scaling must be 6 positive finite numbers, got {T}")
    Ti = 1.0 / T
    return Scaled(T, tuple(Ti[:, None] * A * T[None, :] for A in d.A), Ti[:, None] * d.B1,
                  Ti[:, None] * d.B2, d.C * T[None, :])


# ---------------------------------------------------------------------------------------------
# Blocks (cvxpy, in the coordinates of the matrices passed)


def sym(M):
    """Symmetric part: cvxpy PSD constraints need an expression it knows to be symmetric."""
    return 0.5 * (M + M.T)


def blkdiag(*blocks) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out, k = np.zeros((n, n)), 0
    for b in blocks:
        out[k : k + b.shape[0], k : k + b.shape[0]] = b
        k += b.shape[0]
    return out


def scalar_block(x):
    """A cvxpy scalar as a 1×1 block."""
    return cp.reshape(x, (1, 1), order="C")


def phi19_expr(A, B1, B2, C, Q, Y, aY, mu, g, b):
    """Φ of (19) as a cvxpy expression, (n+3)×(n+3) in the coordinates of A.

    ``aY`` is (1+ε)/2·Y (passed separately so that certification, where Y = K·Q, stays DPP);
    ``b`` = (2/(1−ε))² multiplies μ = 1/ϵ; ``g`` = γ².  Shapes: A (n,n), B1 (n,1), B2 (n,1),
    C (1,n), Q (n,n), Y (1,n); augmented plants (n > 6) work too.
    """
    z = np.zeros((1, 1))
    M11 = A @ Q + Q @ A.T + aY.T @ B2.T + B2 @ aY + mu * (B2 @ B2.T)
    return sym(cp.bmat([
        [M11, Y.T, Q @ C.T, B1],
        [Y, -b * scalar_block(mu), z, z],
        [C @ Q, z, -np.eye(1), z],
        [B1.T, z, z, -scalar_block(g)],
    ]))


def lmi23_expr(Q, Y, c):
    """(23) multiplied through by ρ_p: [[c, Y], [Yᵀ, Q]] ⪰ 0 with c = (u_lim/ε)²/ρ_p.

    Equivalent to (23) by the Schur complement (both say Y Q⁻¹ Yᵀ ≤ (u_lim/ε)²/ρ_p), and
    keeps ρ_p (1e-5 … 1e8) out of the matrix, in one scalar Parameter.
    """
    return sym(cp.bmat([[scalar_block(c), Y], [Y.T, Q]]))
