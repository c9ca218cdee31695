"""Verification of an LMI certificate of (19), (23) that does not trust the solver.

Everything here works in the ORIGINAL (SI) state coordinates, from the numbers a design
returns — Q (6×6), the shipped gains K (2×6) with Y_i = K_i·Q (1×6), μ = 1/ϵ, γ — and the
plant matrices of :mod:`jaxsusp.model`; it never sees the solver's scaled variables or status.
:func:`verify_gains` is the check to use: it forms Y from the K that is shipped, so that what
is verified is exactly what a user runs.

* :func:`lmi19` and :func:`lmi23` assemble the matrices of (19) and (23) numerically.
* :func:`definiteness_margin` reports the largest eigenvalue of a symmetric matrix after a
  Jacobi equilibration D·M·D, D = diag(|M_ii|)^(-1/2).  That is a congruence, so the sign of
  every eigenvalue (the inertia) is that of M itself, while raw SI entries spanning 1e-10 to
  1e9 would drown a small eigenvalue in rounding.  The margin is dimensionless; < 0 is negative
  definite.  It is independent of the scaling the solver used.
* :func:`hinf_norm` is a vectorised frequency sweep of |C(jωI − A)⁻¹B|, refined by zooming
  into the largest peaks.  A sweep is a LOWER bound on the H∞ norm: it can reject a
  certificate (norm above γ), never prove one; the proof is (19) itself.
* The sector argument of (8) covers every saturation slope k ∈ [ε, 1] (ū = k·u), so the frozen
  closed loops A_i + k·B2·K_i must be Hurwitz with an H∞ norm from w to z below γ at each
  vertex i and for k ∈ {ε, (1+ε)/2, 1}.  Cross terms A_i + B2·K_j (i ≠ j) are not checked: B2
  is the same at both vertices, so the PDC closed loop Σ h_i(A_i + B2 K_i) never contains them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: LMI (19) must be negative definite: its equilibrated margin must be below this.  Zero: the
#: slack comes from the reported γ, which carries a deliberate margin (jaxsusp.lmi.GAMMA_MARGIN).
STRICT_TOL = 0.0
#: LMI (23) is non-strict; its equilibrated margin may round to this far below zero.
NONSTRICT_TOL = -1e-9
#: H∞ norm may exceed γ by this relative amount (the sweep's own accuracy).
HINF_RTOL = 1e-6


@dataclass(frozen=True)
class Verification:
    """Outcome of :func:`verify_gains`; ``ok`` is the only verdict a caller should use."""

    ok: bool
    margin19: float  #: max equilibrated eigenvalue of (19) over i (must be < 0)
    margin23: float  #: min equilibrated eigenvalue of (23) over i (must be ≥ 0, to rounding)
    margin_q: float  #: min equilibrated eigenvalue of Q (must be > 0)
    max_real_eig: float  #: largest Re λ over the frozen closed loops [1/s]
    hinf: float  #: largest swept H∞ norm of w → z over the frozen closed loops (a lower bound)
    gamma: float
    reason: str = ""
    ellipsoid_q55: float = float("nan")  #: ρ_p·Q₅₅ [N²]: |F_a|² bound on the invariant ellipsoid

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def definiteness_margin(M: np.ndarray) -> tuple[float, float]:
    """(min, max) eigenvalue of D·M·D, D = diag(|M_ii|)^(-1/2); same inertia as M (symmetric)."""
    M = 0.5 * (M + M.T)
    d = np.sqrt(np.abs(np.diag(M)))
    d = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 1.0)
    ev = np.linalg.eigvalsh(d[:, None] * M * d[None, :])
    return float(ev[0]), float(ev[-1])


def lmi19(A, B1, B2, C, Q, Y, mu, gamma, eps) -> np.ndarray:
    """The 9×9 matrix Φ of (19) for one vertex, with ϵ⁻¹ = ``mu``; must be ≺ 0.

    Shapes: A (6,6), B1 (6,1), B2 (6,1), C (1,6), Q (6,6), Y (1,6); ``eps`` is ε ∈ (0, 1).
    """
    a = 0.5 * (1.0 + eps)
    b = (2.0 / (1.0 - eps)) ** 2
    M11 = A @ Q + Q @ A.T + a * (Y.T @ B2.T + B2 @ Y) + mu * (B2 @ B2.T)
    z = np.zeros((1, 1))
    return np.block([
        [M11, Y.T, Q @ C.T, B1],
        [Y, -b * mu * np.eye(1), z, z],
        [C @ Q, z, -np.eye(1), z],
        [B1.T, z, z, -gamma**2 * np.eye(1)],
    ])


def lmi23(Q, Y, eps, rho, ulim) -> np.ndarray:
    """The 7×7 matrix of (23), [[(u_lim/ε)², Y], [Yᵀ, Q/ρ_p]]; must be ⪰ 0."""
    return np.block([[np.array([[(ulim / eps) ** 2]]), Y], [Y.T, Q / rho]])


def hinf_norm(A, B, C, n_grid: int = 400, w_min: float = 1e-2, w_max: float = 1e5):
    """H∞ norm of C(sI − A)⁻¹B (SISO, D = 0) by a log sweep refined around the top peaks.

    A grid sweep gives a LOWER bound on the norm (the true peak may fall between samples): it
    can reject a design whose norm exceeds γ, never prove that the norm is below γ.

    ``A`` is (n, n) or a stack (L, n, n) (then the result is an (L,) array).  Returns ``inf``
    for a non-Hurwitz A.  ω in rad/s; the grid spans [w_min, w_max] widened to the spectrum,
    plus every eigenvalue's modulus (where lightly damped peaks sit); the four largest grid
    values are zoomed into three times on a 16-point sub-grid (relative accuracy ~1e-9).
    """
    A = np.asarray(A, dtype=float)
    single = A.ndim == 2
    A = A[None] if single else A
    lam = np.linalg.eigvals(A)
    mags = np.abs(lam[np.abs(lam) > 0])
    lo, hi = min(w_min, 0.1 * mags.min()), max(w_max, 10.0 * mags.max())
    w = np.unique(np.concatenate([[0.0], np.logspace(np.log10(lo), np.log10(hi), n_grid), mags]))
    w = np.broadcast_to(w, (A.shape[0], w.size))
    g = _gain(A, B, C, w)
    best = g.max(axis=1)
    for k in range(4):  # zoom around each loop's k-th largest grid value
        idx = np.argsort(g, axis=1)[:, -1 - k]
        a = w[np.arange(A.shape[0]), np.maximum(idx - 1, 0)]
        b = w[np.arange(A.shape[0]), np.minimum(idx + 1, w.shape[1] - 1)]
        for _ in range(3):
            sub = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, 16)[None]
            gs = _gain(A, B, C, sub)
            j = gs.argmax(axis=1)
            best = np.maximum(best, gs.max(axis=1))
            r = np.arange(A.shape[0])
            a, b = sub[r, np.maximum(j - 1, 0)], sub[r, np.minimum(j + 1, 15)]
    best = np.where(lam.real.max(axis=1) >= 0, np.inf, best)
    return float(best[0]) if single else best


def _gain(A, B, C, w):
    """|C(jωI − A)⁻¹B| for a stack A (L, n, n) on frequencies w (L, m): (L, m)."""
    n = A.shape[-1]
    M = 1j * w[:, :, None, None] * np.eye(n) - A[:, None]
    x = np.linalg.solve(M, np.broadcast_to(B, M.shape[:2] + B.shape))
    return np.abs((C @ x)[..., 0, 0])


def frozen_closed_loops(A_list, B2, K, eps) -> list[np.ndarray]:
    """A_i + k·B2·K_i for each vertex i and k ∈ {ε, (1+ε)/2, 1}; ``K`` is (2, 6)."""
    K = np.asarray(K, dtype=float).reshape(2, 6)
    return [A + k * B2 @ K[i : i + 1] for i, A in enumerate(A_list)
            for k in (eps, 0.5 * (1.0 + eps), 1.0)]


def verify_certificate(A_list, B1, B2, C, ulim, Q, Y_list, mu, gamma, eps, rho,
                       check_hinf: bool = True, force_region: float | None = None) -> Verification:
    """Check (Q, Y1, Y2, μ, γ) against (19), (23), Q ≻ 0, stability and H∞ ≤ γ.

    Everything in original coordinates; ``Y_list`` holds two (1, 6) rows, and the frozen loops
    use K_i = Y_i Q⁻¹.  Prefer :func:`verify_gains`, which checks the gains that are shipped.
    """
    Q = 0.5 * (np.asarray(Q, float) + np.asarray(Q, float).T)
    Y = np.vstack([np.asarray(Yi, float).reshape(1, 6) for Yi in Y_list])
    K = None
    if np.all(np.isfinite(Q)) and np.all(np.isfinite(Y)):
        try:
            K = np.linalg.solve(Q, Y.T).T  # Y Q⁻¹, Q symmetric
        except np.linalg.LinAlgError:
            K = None
    return _verify(A_list, B1, B2, C, ulim, Q, K, Y, mu, gamma, eps, rho, check_hinf,
                   force_region)


def verify_gains(A_list, B1, B2, C, ulim, Q, K, mu, gamma, eps, rho,
                 check_hinf: bool = True, force_region: float | None = None) -> Verification:
    """Check the shipped gains ``K`` (2, 6) with the certificate (Q, μ, γ): Y_i = K_i·Q.

    The matrices of (19) and (23) are assembled with Y re-formed from K (not the solver's Y),
    and the frozen closed loops use K itself.  ``force_region`` [N], when given, also requires
    the invariant ellipsoid {xᵀQ⁻¹x ≤ ρ_p} inside |F_a| ≤ force_region: ρ_p·Q₅₅ ≤ force_region².
    """
    Q = 0.5 * (np.asarray(Q, float) + np.asarray(Q, float).T)
    K = np.asarray(K, float).reshape(2, 6)
    return _verify(A_list, B1, B2, C, ulim, Q, K, K @ Q, mu, gamma, eps, rho, check_hinf,
                   force_region)


def _verify(A_list, B1, B2, C, ulim, Q, K, Y, mu, gamma, eps, rho, check_hinf,
            force_region) -> Verification:
    """(19), (23), Q ≻ 0, μ > 0, [ellipsoid], Hurwitz and swept H∞ for Q (6,6), K, Y (2,6)."""
    Y_list = [Y[i : i + 1] for i in range(2)]
    if not all(np.all(np.isfinite(v)) for v in (Q, mu, gamma, Y, 0.0 if K is None else K)):
        return Verification(False, np.nan, np.nan, np.nan, np.nan, np.nan, float(gamma),
                            "non-finite certificate")
    m19 = max(definiteness_margin(lmi19(A, B1, B2, C, Q, Yi, mu, gamma, eps))[1]
              for A, Yi in zip(A_list, Y_list))
    m23 = min(definiteness_margin(lmi23(Q, Yi, eps, rho, ulim))[0] for Yi in Y_list)
    mq = definiteness_margin(Q)[0]
    q55 = float(rho * Q[4, 4])
    reasons = []
    if not m19 < STRICT_TOL:
        reasons.append(f"LMI (19) not negative definite (margin {m19:.3g})")
    if not m23 >= NONSTRICT_TOL:
        reasons.append(f"LMI (23) violated (margin {m23:.3g})")
    if not (mq > 0 and mu > 0):
        reasons.append("Q or mu not positive")
    if force_region is not None and not q55 <= force_region**2:
        reasons.append(f"ellipsoid leaves the T-S region (rho*Q55 {q55:.4g} > {force_region:g}^2)")
    if K is None:
        reasons.append("Q singular: no gains")
    max_re, hinf = np.nan, np.nan
    if not reasons:
        loops = frozen_closed_loops(A_list, B2, K, eps)
        max_re = float(max(np.linalg.eigvals(M).real.max() for M in loops))
        if max_re >= 0:
            reasons.append(f"frozen closed loop not Hurwitz (max Re {max_re:.3g})")
        elif check_hinf:
            hinf = float(np.max(hinf_norm(np.stack(loops), B1, C)))
            if hinf > gamma * (1.0 + HINF_RTOL):  # a sweep can only reject
                reasons.append(f"swept H-inf norm {hinf:.6g} exceeds gamma {gamma:.6g}")
    return Verification(not reasons, m19, m23, mq, max_re, float(hinf), float(gamma),
                        "; ".join(reasons), q55)
