"""A batched barrier method for the engine's small SDPs, in JAX (float64, jit + vmap).

Each formulation is read once into bilinear coefficient tensors (:mod:`jaxsusp.lmi_affine`):
blocks F_k(x; p) ⪰ 0 and an objective c(p)ᵀx or −log det G(x; p).  For a batch of
parameter assignments every member then runs the same fixed-shape iteration:

* phase 1: minimise s over (x, s) with F_k(x) + s·I ≻ 0 and a box |x_i| < ``box1`` (which
  keeps this auxiliary problem bounded), from x = 0 and s = 1 + max(0, −Gershgorin bound of
  F_k(0)); it stops at the first iterate with s < 0 (x strictly feasible), or declares the
  member INFEASIBLE once the barrier's dual bound s − 2m/t at a centred point is > 0;
* phase 2: Newton on t·f₀(x) − Σ_k log det F_k(x) − Σ log(box² − x_i²) (−log det G is itself
  a barrier term), t multiplied by :attr:`IPMOptions.mu` at each centred point, until the
  duality-gap bound m/t (m = Σ block sizes + 2n) is below ``tol·(1 + |f₀|)``
  (``tol_logdet`` for a −log det G objective).  The box (1e7, scaled coordinates) is there
  because the min-γ set is unbounded in (Q, Y), where Newton would otherwise drift without
  end; on a flat optimum it puts γ* below Clarabel's (measured: at most 8.7e-4 relative on
  200 points, 1.3e-3 at (0.04, 1e-6)).  The stage-2 log det Q̃ has no maximum at all (it
  grows by ln 10 per decade of the box, along Q̃₀₀): there the box decides the answer
  (``experiments/bench_lmi.py --box-sweep``).
* a solve may start from a given strictly feasible point (stage 2 from a centred point of
  stage 1's path, stage 1 from :mod:`jaxsusp.lmi_start`'s reference points): phase 1 then
  ends at its first step.  Every solve returns its path, the centred points of phase 2 at
  each t (:data:`PATH_POINTS`), besides its answer.

Newton steps by Cholesky: with F_k = L Lᵀ and W_ki = L⁻¹ F_ki L⁻ᵀ the gradient is −tr W_ki
and the Hessian Σ_k ⟨W_ki, W_kj⟩, each block over only the coordinates it depends on
(:func:`jaxsusp.lmi_terms.split_blocks`).  The step length is the best of a fixed set of candidates
and the damped 1/(1 + λ) (λ the Newton decrement, always feasible for a self-concordant
barrier), judged by the exact change of the barrier function from Cholesky factors of
I + α·Σ d_i W_ki, so that every member does the same work per iteration.  A member whose
data or iterates are not finite stops as FAILED without touching the others (vmap: no
reduction over the batch).  Every iterate is strictly feasible, so an answer is an interior
point of the posed LMIs; the engine verifies it independently and falls back to cvxpy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, fields
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import programs
from .lmi_affine import AffineSDP
from .lmi_terms import (ALPHAS, blocks_at, gershgorin, logdet_small, logdet_terms, newton_step,
                        phi_change, restricted, split_blocks)

RUNNING, OPTIMAL, INFEASIBLE, FAILED = 0, 1, 2, 3
#: candidate starts per row (``BatchedSDP.solve``): the first strictly feasible one is used
STARTS = 4
#: centred points of phase 2 a solve returns besides its answer (from the first t on; stage 1
#: raises t about 7 times).  Stage 2 starts from one of stage 1's (``synthesis``)
PATH_POINTS = 8


@dataclass(frozen=True)
class IPMOptions:
    """Tolerances and limits (hashable: part of the jit cache key)."""

    #: stop when m/t ≤ tol·(1 + |f₀|).  The answers must match Clarabel's to 1e-3 (γ*, and
    #: the bounded stage-2 log det); a gap of 1e-5·(1 + γ²) moves γ* by < 1e-5 relative.  On 32
    #: points of the search's range, Newton steps median/max, stage 1 | log det | logdet_travel
    #: (all 32 optimal and verified in every row): tol 1e-8, mu 20: 79/92 | 57/61 | 76/91;
    #: 1e-6, 20: 72/85 | 40/47 | 68/84; 1e-5, 20: 72/85 | 40/43 | 64/80; 1e-6, 10: 74/81 |
    #: 44/48 | 66/71; 1e-5, 10: 71/78 | 37/40 | 63/68; 1e-6, 40: 80/98 | 48/69 | 72/79; and at
    #: 1e-8, mu 100: 91/105 stage 1.  A batch runs as long as its slowest member (vmap), so the
    #: maximum is what costs.  1e-4 since stage 2 starts from stage 1's path, not from its
    #: answer (below, ``tol_logdet``, a looser stage 1 had made stage 2 slower): stage 1 on 96
    #: points of the search's range, Newton steps summed over chunks, 510 at 1e-5, 474 at 1e-4,
    #: γ* up by at most 3.0e-6 relative (towards Clarabel's), stage 2 the same 215
    tol: float = 1e-4
    #: the same for a −log det G objective (stage 2's logdet criteria), whose optimum the box
    #: decides anyway; None: ``tol``.  Stage 2 (logdet) on 96 points of the search's range,
    #: Newton steps summed over chunks: 392 at 1e-5, 356 at 1e-4, 332 at 3e-4, 320 at 1e-3
    #: (log det Q̃ within 1e-4 relative of the 1e-5 answers at 1e-4).  A looser stage 1 made
    #: stage 2 slower: tol 1e-4 for both, 493 + 415 against 530 + 392
    tol_logdet: float | None = 1e-4
    mu: float = 10.0  #: t ← mu·t at each centred point
    #: centred when the Newton decrement λ² < center.  Measured at (0.3, 1e-7), stage 1: 1e-2
    #: never centred within 400 steps (the min-γ set is unbounded in Q, Y: on such a ray λ
    #: stays near 1 while f₀ does not move), 0.25 took 283 steps, 1.0 201; raising t after a
    #: fixed number of steps instead left the iterates off the path (γ 30 instead of 11.55)
    center: float = 1.0
    #: a point at the final t (gap bound met) is accepted once λ² < center_final.  Stage 2
    #: (log det) on 32 points of the search's range: 4.0 took 54/60 Newton steps (median/max)
    #: against 58/90 at 1.0, and moved log det Q̃ by at most 4.5e-8 (the slow steps were a
    #: drift along a flat valley in Ỹ at the optimum's f₀)
    center_final: float = 4.0
    #: for a −log det G objective, t₀ is this.  From the stage-1 point (Q̃₀₀ near the box) the
    #: B&V t₀ was 547, and centring crept along a ray with λ = 1.738 ≈ √3 for 300 steps (f₀
    #: down 0.004 a step); from t₀ ≤ 1 it first moves to the analytic centre: optimal in 54.
    #: The B&V t₀ capped at this (before 2026-12-24) equalled it on all 96 points of the
    #: search's range; on the GA's, this constant took 361 Newton steps summed over chunks
    #: against 368
    t0_max_logdet: float = 1.0
    max_iter: int = 300  #: Newton steps per phase
    box1: float = 1e4  #: phase 1's box |x_i| < box1 (any interior point will do)
    #: phase 2's box |x_i| < box (scaled coordinates); Clarabel's stage-1 Q̃ reached 1.8e7 at
    #: (0.05, 1e-7) on a flat optimum, its stage-2 Q̃ up to 4.2e7 on the search's range (where
    #: the log det has no maximum and each solver stops somewhere)
    box: float = 1e7
    #: the same box for a −log det G objective (stage 2); None: ``box``
    box_logdet: float | None = None
    #: for a linear f₀ the first t gives a gap bound m/t of at most this·(1 + |f₀(z₀)|).  Stage 1
    #: on 32 points of the search's range, Newton steps (median/max): 0.01 → 108/124, 0.1 → 88/95,
    #: 1 → 79/92, 3 → 81/97, off → 82/95 (at 0.01 phase 1 began with λ ≈ 2e3 and steps of 1e-3)
    t0_gap: float = 1.0
    #: phase 1 starts from this fraction of that t₀: it only has to reach s < 0, and from a
    #: larger t₀ its first centring took 18–22 Newton steps.  Stage 1, 96 points, two seeds,
    #: Newton steps summed over chunks of 8 (both phases): the GA's range 868 and 846 against
    #: 950 and 880 at 1, the search range of bench_lmi 853 and 805 against 911 and 868; phase 1
    #: median 26–27 against 31–32.  0.3: 895 and 880 (seed 2); 0.03 and 0.01 (64 points of the
    #: GA's range): 574 and 592 against 555 at 0.1 and 595 at 1; 10 and 100: 664 and 723
    t0_phase1: float = 0.1
    debug: bool = False  #: print every Newton step (development only)


# ---------------------------------------------------------------------------------------------
# One member (vmapped by the caller)


def _barrier(Fa, groups, c, G, m, z0, opts: IPMOptions, R1, R2):
    """Phase 1, then phase 2, in one loop from z0 = (x, s); returns (x, status, steps, f₀).

    ``Fa``: the blocks with s·I added (the last coordinate of z is s, in every block's
    :class:`~jaxsusp.lmi_terms.Group`); ``c`` (n+1,): phase 2's linear objective (c₀, c)
    over x, or None with ``G``: (−log det's tensor, its Group).  Phase 1 minimises s with
    the box |x_i| < R1; at its first iterate with s < 0 the member sets s = 0 (x is strictly
    feasible: F(x) ≻ −s·I) and goes on as phase 2, over x alone in the box |x_i| < R2, from a new t₀.  One loop, not
    two: the two phases' bodies compiled as one program took 8.6 s to compile, one of them
    4.9 s (stage 1, 2-core CPU), and every worker of a search compiles each stage once.
    """
    n1 = z0.shape[0]
    on_x = jnp.append(jnp.ones(n1 - 1), 0.0)  # the box and phase 2 act on x, never on s
    e_s = 1.0 - on_x
    c_x = None if c is None else jnp.append(c[1:], 0.0)

    def _room(z, R):
        """R ∓ z on the boxed coordinates, 1 on s (so that s never meets the box)."""
        return (jnp.where(on_x > 0, R - z, 1.0), jnp.where(on_x > 0, R + z, 1.0))

    def parts(z, two, R):
        """((f₀, ∇f₀, ∇²f₀, W of G), (∇, ∇², all blocks PD, W of the blocks)) at z, for the
        phase ``two`` (traced bool) is in; in phase 2 the s row and column are inert."""
        _, g, H, ok, Ws = logdet_terms(Fa, groups, z)
        u, v = _room(z, R)
        g = g + on_x * (1.0 / u - 1.0 / v)
        H = H + jnp.diag(on_x * (1.0 / u**2 + 1.0 / v**2))
        ok = ok & jnp.all((u > 0) & (v > 0))
        # phase 2 does not move s: its row and column of H become the identity's, its ∇ 0
        g = jnp.where(two, g * on_x, g)
        H = jnp.where(two, H * on_x[:, None] * on_x[None, :] + jnp.diag(e_s), H)
        if G is None:
            cv = jnp.where(two, c_x, e_s)
            f = (cv @ z + jnp.where(two, c[0], 0.0), cv, jnp.zeros_like(H), None)
        else:
            gv, gg, gH, gok, gW = logdet_terms([G[0][None]], [G[1]], z)
            f = (jnp.where(two, gv, z[-1]), jnp.where(two, gg, e_s),
                 jnp.where(two, gH, 0.0), gW)
            ok = ok & (gok | ~two)
        return f, (g, H, ok, Ws)

    def change(z, d, t, fpart, Ws, alphas, two, R):
        """Exact change of t·f₀ + barrier along z + α·d for each α (+inf outside)."""
        out = phi_change(Ws, groups, d, alphas)
        u, v = (r[None] for r in _room(z, R))
        a = alphas[:, None] * d[None] * on_x[None]
        ok = jnp.all((a < u) & (-a < v), axis=1)
        out = out + jnp.where(ok, -jnp.sum(on_x * (jnp.log1p(-a / u) + jnp.log1p(a / v)),
                                           axis=1), jnp.inf)
        if G is None:
            return out + t * alphas * (fpart[1] @ d)
        return out + t * jnp.where(two, phi_change(fpart[3], [G[1]], d, alphas),
                                   alphas * d[-1])

    def t_start(fv, fg, a, b, two):
        """t₀ minimising the Newton decrement of t·f₀ + barrier (Boyd & Vandenberghe 11.3.1),
        from a = −H⁻¹∇f₀ and b = −H⁻¹∇(barrier)."""
        t0 = jnp.clip(-(fg @ b) / jnp.minimum(fg @ a, -1e-300), 1e-6, 1e6)
        t0 = jnp.where(jnp.isfinite(t0), t0, 1.0)
        # ... but, for a linear f₀, no smaller than a start gap m/t₀ of t0_gap·(1 + |f₀|): at
        # the analytic centre of a wide box phase 1 wandered for 30 steps, and phase 2 then
        # started from γ² ≈ 8e5.  Not for −log det G: |f₀| says nothing of the distance to the
        # optimum there (at (0.3, 1e-4) that rule forced t₀ = 450 at log det Q̃ 23.7, 12 below
        # the box's optimum, and centring crept 0.02 a Newton step for 300 steps); there phase
        # 2 begins at t0_max_logdet instead (in ``body``)
        by_gap = jnp.maximum(t0, m / (opts.t0_gap * (1.0 + jnp.abs(fv))))
        return jnp.where(two, by_gap, opts.t0_phase1 * by_gap)

    tol = opts.tol if G is None or opts.tol_logdet is None else opts.tol_logdet

    def body(state):
        z, t, it, itp, _, two, fresh, path, path_f0 = state
        R = jnp.where(two, R2, R1)
        fpart, (bg, bH, ok, Ws) = parts(z, two, R)
        fv, fg, fH = fpart[:3]
        # One factorisation of the barrier's Hessian serves t₀ and, for a linear f₀ (whose
        # Hessian is 0), the Newton step at every t (d = t·a + b).  XLA did not merge the
        # factorisations of the same matrix that t_start made apart: stage 1 ran 9 Cholesky
        # factorisations per Newton step, 7 with this.
        if G is None:
            ab = newton_step(bH, jnp.stack([fg, bg], 1))
            t = jnp.where(fresh, t_start(fv, fg, ab[:, 0], ab[:, 1], two), t)
            step = lambda t: t * ab[:, 0] + ab[:, 1]  # noqa: E731
        else:
            # A −log det objective's Hessian depends on t, so the step at t and the step at
            # the next t factor two matrices.  Phase 2 begins at t0_max_logdet, which is known
            # before any factorisation; phase 1 (f₀ = s, ∇²f₀ = 0) factors the barrier's
            # Hessian whatever t is.  One factorisation then gives t₀ and the step at t:
            # two a Newton step instead of three
            t = jnp.where(fresh & two, opts.t0_max_logdet, t)
            ab = newton_step(t * fH + bH, jnp.stack([fg, bg], 1))
            t = jnp.where(fresh & ~two, t_start(fv, fg, ab[:, 0], ab[:, 1], two), t)
            step = lambda t: newton_step(t * fH + bH, t * fg + bg)  # noqa: E731
        d = t * ab[:, 0] + ab[:, 1]
        gap = m / t
        dec2 = -(t * fg + bg) @ d
        centred = dec2 < opts.center
        new = jnp.where(
            two,
            jnp.where((dec2 < opts.center_final) & (gap <= tol * (1.0 + jnp.abs(fv))),
                      OPTIMAL, RUNNING),
            jnp.where(z[-1] < 0.0, OPTIMAL,
                      jnp.where(centred & (z[-1] - 2.0 * gap > 0.0), INFEASIBLE, RUNNING)))
        raise_t = centred & (new == RUNNING)
        # the centred points of phase 2, from the first t on (PATH_POINTS of them at most)
        k = jnp.sum(jnp.isfinite(path_f0))
        keep = raise_t & two & (k < PATH_POINTS)
        path = jnp.where(keep, path.at[jnp.minimum(k, PATH_POINTS - 1)].set(z[:-1]), path)
        path_f0 = jnp.where(keep, path_f0.at[jnp.minimum(k, PATH_POINTS - 1)].set(fv), path_f0)
        t = jnp.where(raise_t, t * opts.mu, t)
        gr = t * fg + bg
        d = step(t)
        lam = jnp.sqrt(jnp.maximum(-gr @ d, 0.0))
        alphas = jnp.append(jnp.array(ALPHAS), 1.0 / (1.0 + lam))
        dphi = change(z, d, t, fpart, Ws, alphas, two, R)
        alpha = alphas[jnp.argmin(jnp.where(jnp.isfinite(dphi), dphi, jnp.inf))]
        finite = ok & jnp.isfinite(lam) & jnp.all(jnp.isfinite(d)) & jnp.isfinite(fv)
        new = jnp.where(finite, new, FAILED)
        if opts.debug:
            jax.debug.print("{p} it {i} t {t:.3e} f0 {f:.8e} lam {l:.3e} alpha {a:.3f} s {s:.3e} "
                            "st {st} imax {k} dmax {dm:.3e} zk {zk:.3e}", p=two, i=it, t=t,
                            f=fv, l=lam, a=alpha, s=z[-1], st=new, k=jnp.argmax(jnp.abs(d)),
                            dm=jnp.max(jnp.abs(alpha * d)), zk=z[jnp.argmax(jnp.abs(d))])
        z = jnp.where(new == RUNNING, z + alpha * d, z)
        # phase 1 found a strictly feasible x: phase 2 begins there, with s = 0
        switch = ~two & (new == OPTIMAL)
        z = jnp.where(switch, z * on_x, z)
        new = jnp.where(switch, RUNNING, new)
        itp = jnp.where(switch, 0, itp + 1)
        return (z, t, it + 1, itp, new.astype(jnp.int32), two | switch, switch, path, path_f0)

    def cond(state):
        return (state[4] == RUNNING) & (state[3] < opts.max_iter)

    ok0 = jnp.all(jnp.isfinite(z0))
    z0 = jnp.where(ok0, z0, 0.0)
    state = (z0, jnp.float64(1.0), jnp.int32(0), jnp.int32(0),
             jnp.where(ok0, RUNNING, FAILED).astype(jnp.int32), jnp.array(False), jnp.array(True),
             jnp.full((PATH_POINTS, n1 - 1), jnp.nan), jnp.full(PATH_POINTS, jnp.nan))
    z, _, it, _, status, _, _, path, path_f0 = jax.lax.while_loop(cond, body, state)
    status = jnp.where(status == RUNNING, FAILED, status)  # OPTIMAL only ever in phase 2
    f0 = parts(z, jnp.array(True), R2)[0][0]
    return z[:-1], status, it, f0, path, path_f0


def _solve(tensors, groups, c, G, phat, start, m: int, opts: IPMOptions):
    """Phase 1, then phase 2, for one member from its p̂ (P+1,).

    ``start`` (STARTS, n): points to begin phase 2 from, the first of them that is strictly
    inside every block and the box (NaN rows: none); phase 1 then ends at its first step, and
    runs from x = 0 where none is.  Returns x (n,), status, Newton
    steps of both phases, f₀(x).  ``tensors`` (k, P+1, n_g+1, s, s) depend on the coordinates
    of ``groups[g]`` only; ``G`` is None or (its tensor (P+1, n_G+1, s, s), its Group).
    """
    Fs = [jnp.einsum("j,kjiab->kiab", phat, C) for C in tensors]
    cm = phat @ c
    Gm = None if G is None else jnp.einsum("j,jiab->iab", phat, G[0])
    n = cm.shape[0] - 1
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in Fs + [cm]
                                + ([] if Gm is None else [Gm])]))
    Fs = [jnp.where(finite, F, 0.0) for F in Fs]
    # z = (x, s): every block gets + s·I; start x = 0, s above every block's Gershgorin bound
    Fa = [jnp.concatenate([F, jnp.broadcast_to(jnp.eye(F.shape[-1]), (F.shape[0], 1)
                                               + F.shape[-2:])], 1) for F in Fs]
    groups_a = tuple(g.with_identity(n) for g in groups)
    s0 = 1.0 + jnp.maximum(0.0, -jnp.min(jnp.array([jnp.min(gershgorin(F[:, 0])) for F in Fs])))
    box2 = opts.box if G is None or opts.box_logdet is None else opts.box_logdet

    def inside(x):  # strictly inside every block and the box (NaN: no)
        xs = jnp.where(jnp.isfinite(x), x, 0.0)
        return (jnp.all(jnp.isfinite(x)) & jnp.all(jnp.abs(xs) < box2)
                & jnp.all(jnp.array([jnp.all(logdet_small(M)[1])
                                     for M in blocks_at(Fs, groups, xs)])))

    ok = jax.vmap(inside)(start)
    use = jnp.any(ok)
    xs = jnp.where(use, start[jnp.argmax(ok)], 0.0)
    z0 = jnp.where(use, jnp.append(xs, -1e-300), jnp.append(jnp.zeros(n), s0))
    x, status, it, f0, path, path_f0 = _barrier(Fa, groups_a, None if G is not None else cm,
                                                None if G is None else (Gm, G[1]), m + 2 * n,
                                                z0, opts, jnp.where(use, box2, opts.box1), box2)
    return x, jnp.where(finite, status, FAILED), it, f0, path, path_f0


# ---------------------------------------------------------------------------------------------
# Batches


def _fields_of(r) -> tuple:
    """A dataclass's fields in order, not copied (``dataclasses.astuple`` deep-copies)."""
    return tuple(getattr(r, f.name) for f in fields(r))


@partial(jax.jit, static_argnames=("groups", "group_G", "m", "opts"))
def _solve_batch(tensors, c, G, phat, start, groups, group_G, m: int, opts: IPMOptions):
    """:func:`_solve` vmapped over the rows of p̂ (B, P+1) and start (B, STARTS, n); float64.
    ``groups``, ``group_G``: the :class:`~jaxsusp.lmi_terms.Group` of each tensor and of G."""
    GG = None if G is None else (G, group_G)
    return jax.vmap(lambda p, z: _solve(tensors, groups, c, GG, p, z, m, opts))(phat, start)


#: Rows per jitted call.  A stage-1 batch of 128 on this 2-core CPU never returned (every
#: XLA thread parked on a futex after 12 s of CPU, > 5 min), while batches of 32 ran in
#: 0.75 s (23.5 ms a point); larger batches are cut into chunks of this size.  Chunks of 64
#: do return, but were no cheaper per member and Newton step (189 against 175 µs, 64 points).
#: Chunks of 8 (the smallest bucket, so one compiled shape per formulation): 100 two-stage
#: designs, interleaved runs, median 49.7 designs/s against 45.1 (16) and 40.5 (32); stage 1
#: alone 0.62-0.66 s against 0.70-0.72 s for 64 points (a vmapped loop runs as long as its
#: slowest member, and smaller chunks wait less).
#: Why large batches hang: jaxlib 0.10's LAPACK kernels (the Cholesky factor here) split a
#: large enough batch over XLA's intra-op thread pool and wait for the parts, and when the
#: pool's threads are all taken by running programs nothing runs them (gdb on a hung run:
#: two threads in ``CholeskyFactorization`` → ``ParallelBatchMap``, two more blocked in
#: ``Execute``).  Two programs running side by side, each factoring a stack: 8 × 36², 12 × 36²,
#: 16 × 36² and 128 × 9² returned, 32 × 36² and 8 × 72² hung; chunks of 16 on both devices hung
#: in their first solve (16 × 36², 166 KB).  With chunks of 8 the engine's formulations
#: factor 8 × 24² (certify) to 8 × 41² (the weighted criterion, 108 KB, which ran: 40 points,
#: twice), and ``tests/test_lmi_ipm.py`` keeps each of them below :data:`MAX_FACTOR_BYTES`.
CHUNK = 8
#: Bytes of one chunk's Newton systems, at most: above the largest seen to return, below the
#: smallest seen to hang.
MAX_FACTOR_BYTES = 120_000


#: Whose turn it is among the host's devices: batches in flight side by side (submitted one
#: after the other) go on dealing their chunks in turn, instead of each beginning at the first
_TURN = itertools.count()


@dataclass(frozen=True)
class Result:
    """A batch's raw outcome: x (B, n), status (B,) codes, Newton steps (B,), f₀ (B,), and
    the centred points of phase 2 on the way (``path`` (B, PATH_POINTS, n), ``path_f0`` (B,
    PATH_POINTS), from the first t on; NaN where a member has fewer)."""

    x: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    f0: np.ndarray
    path: np.ndarray
    path_f0: np.ndarray

    def rows(self, index) -> "Result":
        """The members ``index`` (an index array or a slice)."""
        return Result(*(a[index] for a in _fields_of(self)))


class BatchedSDP:
    """One formulation's tensors on the device, and its batched solve."""

    def __init__(self, sdp: AffineSDP, opts: IPMOptions = IPMOptions()):
        self.sdp, self.opts = sdp, opts
        tensors, self._groups = split_blocks(sdp.groups, sdp.n)
        G, self._group_G = (None, None) if sdp.G is None else restricted(sdp.G)
        self._tensors = ([np.asarray(C) for C in tensors], np.asarray(sdp.c), G)
        self._on: dict = {}  # device → the tensors placed there
        self._run: dict = {}  # device → its chunks' program (programs.bind)

    def _placed(self, device):
        """The formulation's tensors on ``device`` (placed once)."""
        if device not in self._on:
            with jax.enable_x64(True):
                self._on[device] = jax.device_put(self._tensors, device)
        return self._on[device]

    def solve(self, phat: np.ndarray, start: np.ndarray | None = None) -> Result:
        """Solve for every row of ``phat`` (B, P+1); rows may hold NaN (that row FAILS).

        ``start`` (B, n) or (B, J ≤ STARTS, n), NaN for none: points to skip phase 1 from, for
        each row the first of them that is strictly feasible (the backend checks).
        In chunks of :data:`CHUNK` rows (the last padded, so one shape compiles), dealt out in
        turn to the host's devices and run side by side (measured, 64 two-stage designs of the
        search's range in one process, 3 interleaved runs: 99–104 designs/s against 51–54 with
        the chunks one after the other on one device; XLA ran each chunk on one core).
        """
        return self.submit(phat, start)()

    def submit(self, phat: np.ndarray, start: np.ndarray | None = None) -> Callable[[], Result]:
        """:meth:`solve`, begun: every chunk is dispatched now, and the function returned
        waits for them (JAX runs the dispatched programs asynchronously)."""
        phat = np.asarray(phat, float)
        start = (np.full((len(phat), 1, self.sdp.n), np.nan) if start is None
                 else np.asarray(start, float))
        start = start[:, None] if start.ndim == 2 else start
        if start.shape[1] > STARTS:
            raise ValueError(f"at most {STARTS} starts a row, got {start.shape[1]}")
        start = np.concatenate([start, np.full((len(start), STARTS - start.shape[1], self.sdp.n),
                                               np.nan)], axis=1)  # one shape compiles
        # Rows with a start first: a chunk runs as long as its slowest member, and a start
        # saves about a third of stage 1's Newton steps.  Stage 1 on 96 points of the GA's
        # range (60 and 44 of them with a start, two seeds), Newton steps summed over chunks:
        # 673 and 716 in this order, 798 and 808 in the given one, 846 and 848 without starts
        order = np.argsort(~np.any(np.all(np.isfinite(start), axis=2), axis=1), kind="stable")
        back = np.argsort(order)
        wait = self._submit_rows(phat[order], start[order])

        def result() -> Result:
            return wait().rows(back)
        return result

    def _submit_rows(self, phat: np.ndarray, start: np.ndarray) -> Callable[[], Result]:
        devices = jax.local_devices()
        pending = [self._dispatch(phat[k : k + CHUNK], start[k : k + CHUNK],
                                  devices[next(_TURN) % len(devices)])
                   for k in range(0, len(phat), CHUNK)]
        return lambda: self._gather(pending)

    def _gather(self, pending) -> Result:
        parts = [self._collect(*p) for p in pending]
        if not parts:
            n = self.sdp.n
            return Result(np.zeros((0, n)), np.zeros(0, int), np.zeros(0, int), np.zeros(0),
                          np.zeros((0, PATH_POINTS, n)), np.zeros((0, PATH_POINTS)))
        return Result(*(np.concatenate(a) for a in zip(*(_fields_of(r) for r in parts))))

    def _dispatch(self, phat: np.ndarray, start: np.ndarray, device):
        """One chunk's solve started on ``device`` (padded to CHUNK rows); returns (rows, outputs)."""
        B = phat.shape[0]
        k = CHUNK - B
        tensors, c, G = self._placed(device)
        with jax.enable_x64(True):
            rows = jax.device_put((np.concatenate([phat, np.repeat(phat[:1], k, 0)]),
                                   np.concatenate([start, np.repeat(start[:1], k, 0)])), device)
            dynamic = dict(tensors=tensors, c=c, G=G, phat=rows[0], start=rows[1])
            if device not in self._run:  # every chunk has the same shapes: found once
                self._run[device] = programs.bind(
                    _solve_batch, dynamic, dict(groups=self._groups, group_G=self._group_G,
                                                m=self.sdp.m, opts=self.opts), "lmi")
            out = self._run[device](dynamic)
        return B, out

    def _collect(self, B: int, out) -> Result:
        x, st, it, f0, path, path_f0 = (np.asarray(a)[:B] for a in out)
        return Result(x, st, it, self.sdp.sign * f0, path, self.sdp.sign * path_f0)
