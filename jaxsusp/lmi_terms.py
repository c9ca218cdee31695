"""The terms of one member's barrier Newton step, over block groups (for :mod:`jaxsusp.lmi_ipm`).

A block group is a stack F (k, n_g+1, s, s) of blocks F_k(x) = F[k, 0] + Σ_i x[c_i]·F[k, 1+i]
(all ⪰ 0) that depend on the coordinates c (n_g,) of its :class:`Group` only.  Everything here
is for one member (vmapped by the caller), float64, with fixed shapes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Group(NamedTuple):
    """What the solver knows of one block group before any data: static, hashable.

    ``coords``: the coordinates x[coords] the group depends on.  ``rows``/``cols`` (one per
    coordinate, or None): the group is *elementary*, coordinate q's matrix nonzero only at
    (rows[q], cols[q]) and its mirror, as a symmetric matrix variable's entry is in a block
    like Q ⪰ ηW; then its gradient and Hessian are read off F⁻¹ (:func:`logdet_terms`).
    ``identity``: the last coordinate's matrix is I (phase 1's s), not in rows/cols.
    """

    coords: tuple
    rows: tuple | None = None
    cols: tuple | None = None
    identity: bool = False

    def with_identity(self, k: int) -> "Group":
        """This group with coordinate ``k`` added last, its matrix I (phase 1's s·I)."""
        return self._replace(coords=tuple(self.coords) + (int(k),), identity=True)


def chol(M):
    """Lower Cholesky factor of a stack (..., s, s); a non-PD member fails :func:`is_pd`."""
    return jnp.linalg.cholesky(M)


def is_pd(L):
    """Whether the factor is that of a PD matrix (per stack member, over the last two axes)."""
    d = jnp.diagonal(L, axis1=-2, axis2=-1)
    return jnp.all(jnp.isfinite(d) & (d > 0), axis=-1)


def tril_inv(L):
    """L⁻¹ of a lower-triangular stack (..., s, s)."""
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1]), L.shape)
    return jax.scipy.linalg.solve_triangular(L, eye, lower=True)


def blocks_at(Fs, groups, x):
    """Value of every block group at x: [(k, s, s)] from Fs [(k, n_g+1, s, s)], where group g
    depends on the coordinates x[groups[g].coords] only."""
    return [F[:, 0] + jnp.einsum("i,kiab->kab", x[np.asarray(g.coords)], F[:, 1:])
            for F, g in zip(Fs, groups)]


def logdet_terms(Fs, groups, x):
    """−Σ_k log det F_k(x): value, gradient (n,), Hessian (n, n), PD flag, and per group what
    :func:`phi_change` needs of it.

    A dense group: W_ki = L⁻¹ F_ki L⁻ᵀ (k, n_g, s, s) over its own coordinates; g_i = −tr W_ki,
    H_ij = ⟨W_ki, W_kj⟩.  An elementary group (:class:`Group` ``rows``): F_q = u_q (E_ab + E_ba)
    with Z = F⁻¹, so g_q = −2 u_q Z_ab and H_qr = 2 u_q u_r (Z_bc Z_ad + Z_bd Z_ac) for
    (a, b) of q and (c, d) of r: gathers of Z instead of the n_g·s³ and n_g²·s² products
    (stage 1's blocks of 6, 7 and 7 are elementary over 21, 27 and 27 coordinates).  Each
    group's share of g and H is added at its coordinates.
    """
    n = x.shape[0]
    val, g, H, ok, terms = 0.0, jnp.zeros(n), jnp.zeros((n, n)), True, []
    for F, grp, M in zip(Fs, groups, blocks_at(Fs, groups, x)):
        i = np.asarray(grp.coords)
        L = chol(M)
        ok = ok & jnp.all(is_pd(L))
        Li = tril_inv(L)
        val = val - 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)))
        if grp.rows is None:
            W = jnp.einsum("kab,kibc,kdc->kiad", Li, F[:, 1:], Li)
            V = W.reshape(W.shape[0], len(i), -1)
            gi, Hi, term = -jnp.einsum("kiaa->i", W), jnp.einsum("kia,kja->ij", V, V), W
        else:
            gi, Hi, term = _elementary(F[0], grp, Li[0])
        g = g.at[i].add(gi)
        H = H.at[i[:, None], i[None, :]].add(Hi)
        terms.append(term)
    return val, g, H, ok, terms


def _elementary(F, grp: Group, Li):
    """(g (n_g,), H (n_g, n_g), the line search's data) of one elementary block (n_g+1, s, s)
    with L⁻¹ ``Li`` (s, s)."""
    a, b = np.asarray(grp.rows), np.asarray(grp.cols)
    q = np.arange(a.size)
    u = F[1 + q, a, b] * np.where(a == b, 0.5, 1.0)  # F_q = u_q (E_ab + E_ba)
    Z = Li.T @ Li
    g = -2.0 * u * Z[a, b]
    H = 2.0 * u[:, None] * u[None, :] * (Z[b[:, None], a[None, :]] * Z[a[:, None], b[None, :]]
                                          + Z[b[:, None], b[None, :]] * Z[a[:, None], a[None, :]])
    if grp.identity:  # s·I: tr(Z·Z·F_q), tr(Z·Z), tr(Z)
        Z2 = Z @ Z
        hs = 2.0 * u * Z2[a, b]
        g = jnp.append(g, -jnp.trace(Z))
        H = jnp.block([[H, hs[:, None]], [hs[None, :], jnp.sum(Z * Z)[None, None]]])
    return g, H, (Li, u)


def newton_step(H, gr):
    """−H⁻¹g by Cholesky of the Jacobi-scaled D·H·D (D = diag(H)^-½) plus a 1e-12 ridge.

    Scaled, because the diagonal of H spans many decades here (Q̃ entries up to 1e7, γ² near
    1e2): a ridge relative to the largest entry swamped the small-curvature directions and left
    phase 1 of stage 2 creeping (s down by 0.2 per full Newton step, 300 steps, no answer).
    """
    dg = jnp.diagonal(H)
    d = 1.0 / jnp.sqrt(jnp.where(dg > 0, dg, 1.0))
    Hs = d[:, None] * H * d[None, :] + 1e-12 * jnp.eye(H.shape[0])
    dr = d if gr.ndim == 1 else d[:, None]  # gr (n,) or (n, k): k right-hand sides
    return -dr * jax.scipy.linalg.cho_solve((chol(Hs), True), dr * gr)


#: Step lengths tried along each Newton direction, besides the damped 1/(1 + λ).  The damped
#: step alone stays feasible but needed 300 to 500 steps per solve; the best of these (by the
#: exact change of t·f₀ + barrier, from Cholesky factors of I + αD) cuts that several-fold.
#: Steps longer than Newton's (8, 2) are there for the drift along the directions in which
#: the sets are unbounded: centring moved Q̃₀₀ from 1e4 to the box (1e7) by doubling it at
#: each full step.  Newton steps summed over chunks of 8 (a chunk runs as long as its slowest
#: member), 96 two-stage designs, stage 1 + stage 2: the search's GA range (ε ∈ [0.01, 0.99],
#: log10 ρ_p ∈ [−8, 2]) 890 + 436 against 933 + 614 with (1, 0.8, 0.6, 0.4, 0.25, 0.12,
#: 0.05); ε ∈ [0.05, 0.95], log10 ρ_p ∈ [−7, −3]: 877 + 405 against 898 + 474.  Best of 3,
#: 3 interleaved rounds: 93.3, 103.7 and 94.3 designs/s against 88.6, 78.5 and 73.2 (GA
#: range); 99.8, 105.2 and 109.1 against 95.1, 105.0 and 86.1.  (8, 2, 1, 0.5, 0.25, 0.12,
#: 0.05) took more steps (GA range 631 + 327 on 64 designs, against 595 + 292), and adding
#: 16 and 4 no fewer (613 + 281)
ALPHAS = (8.0, 2.0, 1.0, 0.6, 0.4, 0.25, 0.12, 0.05)


def phi_change(terms, groups, d, alphas):
    """−Σ_k log det(I + α·D_k), D_k = L⁻¹ (Σ_i d_i F_ki) L⁻ᵀ, for each α (na,): +inf where not
    PD.  ``terms``: :func:`logdet_terms`' per group."""
    out = jnp.zeros(alphas.shape)
    for term, grp in zip(terms, groups):
        di = d[np.asarray(grp.coords)]
        if grp.rows is None:
            D = jnp.einsum("i,kiab->kab", di, term)
        else:
            Li, u = term
            a, b = np.asarray(grp.rows), np.asarray(grp.cols)
            s = Li.shape[-1]
            w = di[: a.size] * u
            Fd = jnp.zeros((s, s)).at[a, b].add(w).at[b, a].add(w)
            if grp.identity:
                Fd = Fd + di[-1] * jnp.eye(s)
            D = (Li @ Fd @ Li.T)[None]
        ld, pd = logdet_small(jnp.eye(D.shape[-1]) + alphas[:, None, None, None] * D[None])
        out = out + jnp.where(jnp.all(pd, axis=-1), -ld.sum(axis=-1), jnp.inf)
    return out


def logdet_small(M):
    """(log det, PD) of each member of a stack (..., s, s) of small symmetric matrices, by a
    Cholesky factorisation written out entry by entry (elementwise over the stack).

    Why not :func:`chol`: at every Newton step the line search factors one matrix per step
    length (9) and block (up to 11 × 11) of each member, and XLA ran LAPACK's potrf on each in
    turn.  It compiles longer (docs/lmi.md: about 4.3 s more per process, once per code
    version with the program cache).  Measured (stage 1's five blocks, 9 step lengths, 8
    members, one core): 12.2 and 11.9 µs a member against 23.6 and 22.4, the same values to
    2e-15.  (The same for the factor and inverse that :func:`logdet_terms` needs was no
    faster: 123–137 against 113–115 µs, its products cost.)
    """
    s = M.shape[-1]
    L = [[None] * s for _ in range(s)]
    ld, pd = 0.0, True
    for j in range(s):
        d = M[..., j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        pd = pd & (d > 0)  # NaN compares False: not PD
        r = jnp.sqrt(jnp.where(d > 0, d, 1.0))
        ld = ld + 2.0 * jnp.log(r)
        for i in range(j + 1, s):
            L[i][j] = (M[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / r
    return ld, pd


def gershgorin(M):
    """A lower bound on each eigenvalue of a symmetric stack (k, s, s): min_i M_ii − Σ|M_ij|."""
    d = jnp.diagonal(M, axis1=-2, axis2=-1)
    return jnp.min(2.0 * d - jnp.sum(jnp.abs(M), axis=-1), axis=-1)


def support(C) -> tuple:
    """The coordinates i a coefficient tensor (…, P+1, n+1, s, s) depends on (C[…, i+1] ≠ 0)."""
    T = np.moveaxis(np.asarray(C), -3, 0)[1:]  # (n, …)
    return tuple(int(i) for i in np.flatnonzero(np.any(T.reshape(len(T), -1) != 0, axis=1)))


def elementary(C) -> tuple | None:
    """(rows, cols) if every coordinate's matrix in a block tensor (P+1, n_g+1, s, s) is
    nonzero only at one entry (a, b) and its mirror (b, a), with equal coefficients, for
    every parameter; else None."""
    T = np.moveaxis(np.asarray(C), 1, 0)[1:]  # (n_g, P+1, s, s)
    rows, cols = [], []
    for Tq in T:
        nz = [tuple(int(v) for v in e) for e in np.argwhere(np.any(Tq != 0, axis=0))]
        if not nz or set(nz) != {nz[0], nz[0][::-1]} or not np.array_equal(Tq, np.swapaxes(Tq, -1, -2)):
            return None
        rows.append(nz[0][0])
        cols.append(nz[0][1])
    return tuple(rows), tuple(cols)


def restricted(C, coords: tuple | None = None) -> tuple[np.ndarray, Group]:
    """A coefficient tensor (…, P+1, n+1, s, s) cut to the coordinates it depends on (or to
    ``coords``), and its :class:`Group` (elementary where :func:`elementary` says so; never
    for 1×1 blocks, which stay one dense group)."""
    C = np.asarray(C)
    i = support(C) if coords is None else tuple(coords)
    T = np.concatenate([C[..., :1, :, :], C[..., 1:, :, :][..., list(i), :, :]], axis=-3)
    one = T.reshape((-1,) + T.shape[-4:])
    pattern = elementary(one[0]) if T.shape[-1] > 1 and len(one) == 1 else None
    return T, Group(i) if pattern is None else Group(i, *pattern)


def split_blocks(groups: dict, n: int) -> tuple[list, tuple]:
    """Each block of size > 1 on its own, over the coordinates it depends on; 1×1 blocks stay
    one group over all n.  Returns (tensors (k, P+1, n_g+1, s, s), a :class:`Group` each).

    Why: the W and Hessian of a block cost n_g·s³ and n_g²·s²; stage 1's blocks depend on 29,
    29, 27, 27 and 21 of the 35 coordinates (the (19) of one vertex has not the other's Ỹ).
    """
    cut = [restricted(C, tuple(range(n))) if s == 1 else restricted(C[k:k + 1])
           for s, C in groups.items() for k in ([0] if s == 1 else range(C.shape[0]))]
    return [T for T, _ in cut], tuple(g for _, g in cut)
