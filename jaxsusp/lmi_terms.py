"""The terms of one member's barrier Newton step, over block groups (for :mod:`jaxsusp.lmi_ipm`).

A block group is a stack F (k, n_g+1, s, s) of blocks F_k(x) = F[k, 0] + Σ_i x[sup_i]·F[k, 1+i]
(all ⪰ 0) that depend on the coordinates sup (n_g,) only.  Everything here is for one member
(vmapped by the caller), float64, with fixed shapes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np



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


def blocks_at(Fs, sup, x):
    """Value of every block group at x: [(k, s, s)] from Fs [(k, n_g+1, s, s)], where group g
    depends on the coordinates x[sup[g]] only."""
    return [F[:, 0] + jnp.einsum("i,kiab->kab", x[np.asarray(i)], F[:, 1:])
            for F, i in zip(Fs, sup)]


def logdet_terms(Fs, sup, x):
    """−Σ_k log det F_k(x): value, gradient (n,), Hessian (n, n), PD flag and the W_ki.

    W_ki = L⁻¹ F_ki L⁻ᵀ (k, n_g, s, s) per group, over the group's own coordinates sup[g]
    (the line search reuses them); each group's share of g and H is added at those.
    """
    n = x.shape[0]
    val, g, H, ok, Ws = 0.0, jnp.zeros(n), jnp.zeros((n, n)), True, []
    for F, i, M in zip(Fs, sup, blocks_at(Fs, sup, x)):
        i = np.asarray(i)
        L = chol(M)
        ok = ok & jnp.all(is_pd(L))
        Li = tril_inv(L)
        W = jnp.einsum("kab,kibc,kdc->kiad", Li, F[:, 1:], Li)
        V = W.reshape(W.shape[0], len(i), -1)
        val = val - 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)))
        g = g.at[i].add(-jnp.einsum("kiaa->i", W))
        H = H.at[i[:, None], i[None, :]].add(jnp.einsum("kia,kja->ij", V, V))
        Ws.append(W)
    return val, g, H, ok, Ws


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


def phi_change(Ws, sup, d, alphas):
    """−Σ_k log det(I + α·D_k), D_k = Σ_i d_i W_ki, for each α (na,): +inf where not PD."""
    out = jnp.zeros(alphas.shape)
    for W, i in zip(Ws, sup):
        D = jnp.einsum("i,kiab->kab", d[np.asarray(i)], W)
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


def split_blocks(groups: dict, n: int) -> tuple[list, tuple]:
    """Each block of size > 1 on its own, over the coordinates it depends on; 1×1 blocks stay
    one group over all n.  Returns (tensors (k, P+1, n_g+1, s, s), coordinates per group).

    Why: the W and Hessian of a block cost n_g·s³ and n_g²·s²; stage 1's blocks depend on 29,
    29, 27, 27 and 21 of the 35 coordinates (the (19) of one vertex has not the other's Ỹ).
    """
    out, sup = [], []
    for s, C in groups.items():
        for Cb in ([C] if s == 1 else [C[k:k + 1] for k in range(C.shape[0])]):
            i = tuple(range(n)) if s == 1 else support(Cb)
            out.append(np.concatenate([Cb[:, :, :1], Cb[:, :, 1:][:, :, list(i)]], 2))
            sup.append(i)
    return out, tuple(sup)
