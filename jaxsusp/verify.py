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
  certificate (norm above γ), never prove one; the proof is (19) itself.  It is evaluated in
  modal form (numpy eig of each loop), checked per loop against a direct solve at its peak,
  and swept by direct solves wherever that form could be inaccurate (:func:`hinf_norms`).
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
    lo, hi = definiteness_margins(M)
    return float(lo), float(hi)


def definiteness_margins(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`definiteness_margin` of a stack (..., s, s): (min, max) arrays of shape (...)."""
    M = 0.5 * (M + np.swapaxes(M, -1, -2))
    d = np.sqrt(np.abs(np.diagonal(M, axis1=-2, axis2=-1)))
    d = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 1.0)
    ev = np.linalg.eigvalsh(d[..., :, None] * M * d[..., None, :])
    return ev[..., 0], ev[..., -1]


def lmi19(A, B1, B2, C, Q, Y, mu, gamma, eps) -> np.ndarray:
    """The 9×9 matrix Φ of (19) for one vertex, with ϵ⁻¹ = ``mu``; must be ≺ 0.

    Shapes: A (6,6), B1 (6,1), B2 (6,1), C (1,6), Q (6,6), Y (1,6); ``eps`` is ε ∈ (0, 1).
    Stacks work too: Q (..., 6, 6), Y (..., 1, 6) and mu, gamma, eps of shape (...).
    """
    Q, Y = np.asarray(Q, float), np.asarray(Y, float)
    mu, gamma, eps = (np.asarray(v, float)[..., None, None] for v in (mu, gamma, eps))
    a = 0.5 * (1.0 + eps)
    b = (2.0 / (1.0 - eps)) ** 2
    Yt = np.swapaxes(Y, -1, -2)
    M11 = A @ Q + Q @ A.T + a * (Yt @ B2.T + B2 @ Y) + mu * (B2 @ B2.T)
    z = np.zeros(Q.shape[:-2] + (1, 1))
    one = np.ones_like(z)
    B1s = np.broadcast_to(B1, Q.shape[:-2] + B1.shape)
    return np.block([
        [M11, Yt, Q @ C.T, B1s],
        [Y, -b * mu * one, z, z],
        [C @ Q, z, -one, z],
        [np.swapaxes(B1s, -1, -2), z, z, -gamma**2 * one],
    ])


def lmi23(Q, Y, eps, rho, ulim) -> np.ndarray:
    """The 7×7 matrix of (23), [[(u_lim/ε)², Y], [Yᵀ, Q/ρ_p]]; must be ⪰ 0 (stacks too)."""
    Q, Y = np.asarray(Q, float), np.asarray(Y, float)
    eps, rho = (np.asarray(v, float)[..., None, None] for v in (eps, rho))
    return np.block([[(ulim / eps) ** 2 * np.ones(Q.shape[:-2] + (1, 1)), Y],
                     [np.swapaxes(Y, -1, -2), Q / rho]])


def hinf_norm(A, B, C, n_grid: int = 400, w_min: float = 1e-2, w_max: float = 1e5):
    """H∞ norm of C(sI − A)⁻¹B (SISO, D = 0) by a log sweep refined around the top peaks.

    A grid sweep gives a LOWER bound on the norm (the true peak may fall between samples): it
    can reject a design whose norm exceeds γ, never prove that the norm is below γ.

    ``A`` is (n, n) or a stack (L, n, n) (then the result is an (L,) array, on one grid).
    Returns ``inf`` for a non-Hurwitz A.  ω in rad/s; the grid spans [w_min, w_max] widened to
    the spectrum, plus every eigenvalue's modulus (where lightly damped peaks sit); the four
    largest grid values are zoomed into three times on a 16-point sub-grid (relative accuracy
    ~1e-9).  :func:`hinf_norms` is the same sweep for many stacks at once.
    """
    A = np.asarray(A, dtype=float)
    best = hinf_norms(A.reshape((1, -1) + A.shape[-2:]), B, C, n_grid, w_min, w_max)[0]
    return float(best[0]) if A.ndim == 2 else best


def hinf_norms(A, B, C, n_grid: int = 400, w_min: float = 1e-2, w_max: float = 1e5, eig=None):
    """:func:`hinf_norm` of N stacks at once: A (N, L, n, n) → (N, L), one grid per stack.

    Each stack's grid is the one :func:`hinf_norm` would build for it alone (padded to a common
    length with NaN, which never wins), so a stack's norms do not depend on the others.

    The sweep evaluates G(jω) in modal form, Σ_k r_k/(jω − λ_k) with A = V·diag(λ)·V⁻¹ and
    residues r = (C V)ᵀ ∘ (V⁻¹ B) (numpy eig of each loop): 6 complex divisions per (loop, ω)
    instead of a complex 6×6 solve (measured on the 1200 frozen loops of 200 verified designs:
    0.18 s against 1.36 s, the same norms to 2e-15; κ(V) was 5e6 median, 9e7 max).  It is trusted per loop only where it is accurate: κ(V) ≤ :data:`MODAL_MAX_COND`
    and, at each of the four zoomed peaks, the modal value agrees with a direct solve of
    (jωI − A)x = B to :data:`MODAL_RTOL` of the peak; the value reported is the largest of those
    direct |G(jω)| (true samples, so still a lower bound).  Any other loop is swept again by direct solves on the
    same grid (:func:`hinf_norms_direct`, the previous implementation).
    """
    A = np.asarray(A, dtype=float)
    N, L, n = A.shape[0], A.shape[1], A.shape[-1]
    # ``eig``: numpy's (eigenvalues, eigenvectors) of A, when the caller has them already
    lam, V = np.linalg.eig(A.reshape(N * L, n, n)) if eig is None else (
        eig[0].reshape(N * L, n), eig[1].reshape(N * L, n, n))
    w, size = _grids(lam.reshape(N, L * n), n_grid, w_min, w_max)
    w, size = np.repeat(w, L, axis=0), np.repeat(size, L)  # each loop on its stack's grid
    A2 = A.reshape(N * L, n, n)
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(V)  # inf for a defective A (singular V)
        Vs = np.where((cond <= MODAL_MAX_COND)[:, None, None], V, np.eye(n))  # others: direct
        vb = np.linalg.solve(Vs, np.broadcast_to(B.astype(complex), (N * L,) + B.shape))[..., 0]
        r = (C @ Vs)[:, 0, :] * vb  # (N·L, n) residues
        best, peaks = _sweep(lambda ww: _gain_modal(lam, r, ww), w, size)
        # Checked by direct solves at every zoom's peak, not the top one alone: where the
        # modal values err at the true peak, a lower peak elsewhere may agree and win.
        modal, direct = _gain_modal(lam, r, peaks), _gain(A2, B, C, peaks)
        top = direct.max(axis=1)
        good = (np.all(np.isfinite(modal) & np.isfinite(direct), axis=1) & (cond <= MODAL_MAX_COND)
                & np.all(np.abs(modal - direct) <= MODAL_RTOL * top[:, None], axis=1))
    best = np.where(good, top, best)
    if not good.all():
        bad = ~good
        best[bad] = _sweep(lambda ww: _gain(A2[bad], B, C, ww), w[bad], size[bad])[0]
    best = np.where(lam.real.max(axis=-1) >= 0, np.inf, best)
    return best.reshape(N, L)


#: The modal sweep is trusted for a loop whose eigenvector matrix has κ(V) at most this, and
#: only where the direct re-check at its peaks agrees: near-defective loops below this bound
#: can still err by ~κ²·2e-16 through cancelling residues (found in review: 6.6e-5 of the peak
#: at κ 1e6–1e8 on constructed loops; the real frozen loops had 7e-15 to 4e-13).
MODAL_MAX_COND = 1e8
#: ... and whose modal |G(jω*)| at the peak agrees with a direct solve to this (relative).
MODAL_RTOL = 1e-9


def hinf_norms_direct(A, B, C, n_grid: int = 400, w_min: float = 1e-2, w_max: float = 1e5,
                      eig=None):
    """:func:`hinf_norms` by a complex solve of (jωI − A)x = B at every (loop, ω) of the same
    grid and zooms (the previous implementation; the modal sweep's fallback and reference).
    ``eig`` is accepted to be called like :func:`hinf_norms`, and not used: this reference
    computes its own eigenvalues."""
    A = np.asarray(A, dtype=float)
    N, L, n = A.shape[0], A.shape[1], A.shape[-1]
    lam = np.linalg.eigvals(A.reshape(N * L, n, n))
    w, size = _grids(lam.reshape(N, L * n), n_grid, w_min, w_max)
    w, size = np.repeat(w, L, axis=0), np.repeat(size, L)
    A2 = A.reshape(N * L, n, n)
    best = _sweep(lambda ww: _gain(A2, B, C, ww), w, size)[0]
    best = np.where(lam.real.max(axis=-1) >= 0, np.inf, best)
    return best.reshape(N, L)


def _grids(lam, n_grid, w_min, w_max):
    """Each stack's grid from its eigenvalues lam (N, k): w (N, m) [rad/s] NaN-padded, and
    its length (N,).  0, n_grid log-spaced points over [w_min, w_max] widened to a decade
    beyond the spectrum, and every |λ| > 0; sorted, without repeats (conjugate pairs)."""
    mags = np.abs(lam)
    pos = mags > 0
    lo = np.minimum(w_min, 0.1 * np.min(np.where(pos, mags, np.inf), axis=1))
    hi = np.maximum(w_max, 10.0 * np.max(np.where(pos, mags, -np.inf), axis=1))
    a, b = np.log10(lo)[:, None], np.log10(hi)[:, None]
    log = 10.0 ** (a + (b - a) * np.linspace(0.0, 1.0, n_grid)[None])
    w = np.sort(np.concatenate([np.zeros((len(lam), 1)), log, np.where(pos, mags, np.nan)],
                               axis=1), axis=1)  # NaN sorts last
    rep = np.zeros(w.shape, bool)
    rep[:, 1:] = w[:, 1:] == w[:, :-1]
    w = np.sort(np.where(rep, np.nan, w), axis=1)
    return w, np.sum(~np.isnan(w), axis=1)


def _sweep(gain, w, size):
    """Max of gain over each row's grid w (K, m) (NaN padding never wins), zoomed three times
    on 16-point sub-grids around each row's four largest grid values.  ``gain(w)`` (K, m') →
    (K, m').  Returns (best (K,), and the ω where each of the four zooms peaked (K, 4): the
    best is found at one of them)."""
    K = w.shape[0]
    r = np.arange(K)
    g = np.where(np.isnan(w), -np.inf, gain(np.nan_to_num(w)))
    best = g[r, g.argmax(axis=1)]
    # the four largest of each row, largest first (a partition, not a sort of every row)
    top4 = np.argpartition(g, -4, axis=1)[:, -4:]
    order = np.take_along_axis(top4, np.argsort(np.take_along_axis(g, top4, 1), axis=1), 1)
    peaks = np.empty((K, 4))
    for k in range(4):  # zoom around each loop's k-th largest grid value
        idx = order[:, -1 - k]
        a = w[r, np.maximum(idx - 1, 0)]
        b = w[r, np.minimum(idx + 1, size - 1)]
        ktop, kw = g[r, idx], w[r, idx]
        for _ in range(3):
            sub = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, 16)[None]
            gs = gain(sub)
            j = gs.argmax(axis=1)
            top = gs[r, j]
            best = np.where(top > best, top, best)  # a NaN sample never wins
            kbetter = top > ktop
            ktop, kw = np.where(kbetter, top, ktop), np.where(kbetter, sub[r, j], kw)
            a, b = sub[r, np.maximum(j - 1, 0)], sub[r, np.minimum(j + 1, 15)]
        peaks[:, k] = kw
    return best, peaks


def _gain_modal(lam, res, w):
    """|Σ_k res_k/(jω − λ_k)| for loops with eigenvalues lam (K, n) and residues res (K, n),
    on frequencies w (K, m): (K, m).  Summed mode by mode over (K, m) planes: 4.8 against
    15.1 ms for a (K, m, n) array summed over its last axis (600 loops, 413 ω; 3e-15 apart)."""
    jw = 1j * w
    acc = res[:, :1] / (jw - lam[:, :1])
    for k in range(1, lam.shape[1]):
        acc += res[:, k : k + 1] / (jw - lam[:, k : k + 1])
    return np.abs(acc)


def _gain(A, B, C, w):
    """|C(jωI − A)⁻¹B| for a stack A (L, n, n) on frequencies w (L, m): (L, m)."""
    n = A.shape[-1]
    M = 1j * w[:, :, None, None] * np.eye(n) - A[:, None]
    x = np.linalg.solve(M, np.broadcast_to(B, M.shape[:2] + B.shape))
    return np.abs((C @ x)[..., 0, 0])


def frozen_closed_loops(A_list, B2, K, eps) -> list[np.ndarray]:
    """A_i + k·B2·K_i for each vertex i and k ∈ {ε, (1+ε)/2, 1}; ``K`` is (2, 6)."""
    return list(_frozen_stack(A_list, B2, np.asarray(K, float).reshape(1, 2, 6),
                              np.array([eps], float))[0])


def _frozen_stack(A_list, B2, K, eps) -> np.ndarray:
    """The six frozen loops of N designs: K (N, 2, 6), eps (N,) → (N, 6, 6, 6)."""
    out = []
    for i, A in enumerate(A_list):
        for k in (eps, 0.5 * (1.0 + eps), np.ones_like(eps)):
            out.append(A + k[:, None, None] * (B2 @ K[:, i : i + 1]))
    return np.stack(out, axis=1)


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
    return _verify_many(A_list, B1, B2, C, ulim, Q[None], None if K is None else K[None],
                        Y[None], *(np.array([v], float) for v in (mu, gamma, eps, rho)),
                        check_hinf, force_region)[0]


def verify_gains(A_list, B1, B2, C, ulim, Q, K, mu, gamma, eps, rho,
                 check_hinf: bool = True, force_region: float | None = None) -> Verification:
    """Check the shipped gains ``K`` (2, 6) with the certificate (Q, μ, γ): Y_i = K_i·Q.

    The matrices of (19) and (23) are assembled with Y re-formed from K (not the solver's Y),
    and the frozen closed loops use K itself.  ``force_region`` [N], when given, also requires
    the invariant ellipsoid {xᵀQ⁻¹x ≤ ρ_p} inside |F_a| ≤ force_region: ρ_p·Q₅₅ ≤ force_region².
    """
    return verify_gains_many(A_list, B1, B2, C, ulim, np.asarray(Q, float)[None],
                             np.asarray(K, float).reshape(1, 2, 6),
                             *(np.array([v], float) for v in (mu, gamma, eps, rho)),
                             check_hinf=check_hinf, force_region=force_region)[0]


def verify_gains_many(A_list, B1, B2, C, ulim, Q, K, mu, gamma, eps, rho,
                      check_hinf: bool = True,
                      force_region: float | None = None) -> list[Verification]:
    """:func:`verify_gains` for N certificates at once (stacked eigenvalues and sweeps).

    Q (N, 6, 6), K (N, 2, 6), mu, gamma, eps, rho (N,); the same checks and tolerances, one
    :class:`Verification` per certificate, each independent of the others.
    """
    Q = np.asarray(Q, float)
    Q = 0.5 * (Q + np.swapaxes(Q, -1, -2))
    K = np.asarray(K, float).reshape(-1, 2, 6)
    return _verify_many(A_list, B1, B2, C, ulim, Q, K, K @ Q,
                        *(np.asarray(v, float).reshape(-1) for v in (mu, gamma, eps, rho)),
                        check_hinf, force_region)


def _verify_many(A_list, B1, B2, C, ulim, Q, K, Y, mu, gamma, eps, rho, check_hinf,
                 force_region) -> list[Verification]:
    """(19), (23), Q ≻ 0, μ > 0, [ellipsoid], Hurwitz and swept H∞ for N certificates.

    Q (N,6,6), K (N,2,6) or None (Q singular: no gains), Y (N,2,6), the rest (N,).
    """
    N = Q.shape[0]
    Kf = np.zeros((N, 2, 6)) if K is None else K
    finite = (np.all(np.isfinite(Q), axis=(1, 2)) & np.all(np.isfinite(Y), axis=(1, 2))
              & np.all(np.isfinite(Kf), axis=(1, 2)) & np.isfinite(mu) & np.isfinite(gamma))
    # non-finite members get harmless stand-ins, so that the stacks can be formed
    Qs = np.where(finite[:, None, None], Q, np.eye(6))
    Ys = np.where(finite[:, None, None], Y, 0.0)
    Ks = np.where(finite[:, None, None], Kf, 0.0)
    mus, gs = np.where(finite, mu, 1.0), np.where(finite, gamma, 1.0)
    m19 = np.max([definiteness_margins(lmi19(A, B1, B2, C, Qs, Ys[:, i : i + 1], mus, gs,
                                             eps))[1] for i, A in enumerate(A_list)], axis=0)
    m23 = np.min([definiteness_margins(lmi23(Qs, Ys[:, i : i + 1], eps, rho, ulim))[0]
                  for i in range(2)], axis=0)
    mq = definiteness_margins(Qs)[0]
    q55 = rho * Qs[:, 4, 4]
    reasons = []
    for j in range(N):
        r = []
        if not m19[j] < STRICT_TOL:
            r.append(f"LMI (19) not negative definite (margin {m19[j]:.3g})")
        if not m23[j] >= NONSTRICT_TOL:
            r.append(f"LMI (23) violated (margin {m23[j]:.3g})")
        if not (mq[j] > 0 and mus[j] > 0):
            r.append("Q or mu not positive")
        if force_region is not None and not q55[j] <= force_region**2:
            r.append(f"ellipsoid leaves the T-S region (rho*Q55 {q55[j]:.4g} > "
                     f"{force_region:g}^2)")
        if K is None:
            r.append("Q singular: no gains")
        reasons.append(r)
    max_re, hinf = np.full(N, np.nan), np.full(N, np.nan)
    ok = np.array([finite[j] and not reasons[j] for j in range(N)], bool)
    if ok.any():
        loops = _frozen_stack(A_list, B2, Ks[ok], eps[ok])
        lam, vec = np.linalg.eig(loops)  # with or without the sweep: the same eigenvalues
        max_re[ok] = lam.real.max(axis=(1, 2))
        stable = ok.copy()
        stable[ok] = max_re[ok] < 0
        for j in np.flatnonzero(ok & ~stable):
            reasons[j].append(f"frozen closed loop not Hurwitz (max Re {max_re[j]:.3g})")
        if check_hinf and stable.any():
            sub = stable[ok]  # the sweep reuses the eigenvectors of the stability check
            hinf[stable] = hinf_norms(loops[sub], B1, C, eig=(lam[sub], vec[sub])).max(axis=1)
            for j in np.flatnonzero(stable):
                if not hinf[j] <= gamma[j] * (1.0 + HINF_RTOL):  # a sweep can only reject (NaN too)
                    reasons[j].append(f"swept H-inf norm {hinf[j]:.6g} exceeds gamma "
                                      f"{gamma[j]:.6g}")
    out = []
    for j in range(N):
        if not finite[j]:
            out.append(Verification(False, np.nan, np.nan, np.nan, np.nan, np.nan,
                                    float(gamma[j]), "non-finite certificate"))
            continue
        out.append(Verification(not reasons[j], float(m19[j]), float(m23[j]), float(mq[j]),
                                float(max_re[j]), float(hinf[j]), float(gamma[j]),
                                "; ".join(reasons[j]), float(q55[j])))
    return out
