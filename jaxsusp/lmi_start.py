"""Strictly feasible starts for stage 1 (min γ²), so that the batched barrier method can skip
its phase 1.

Phase 1 of the barrier method starts from x = 0 and spends about 25 of stage 1's 60 Newton
steps reaching a strictly feasible point, most of them drifting along the directions in which
the set is unbounded.  Here one reference point per band of ε is computed once per plant and
scaling (cvxpy/Clarabel: the point deepest inside (19) at both ends of the band, with γ² = G0
and tr Q̃ ≤ TRACE), and each design point of the band starts from it, scaled into (23):

* (19) is affine in (1+ε)/2, so a point inside (19) at both ends of a band is inside it for
  every ε of the band; (2/(1−ε))² only grows with ε and multiplies −μ ≤ 0, so the band's
  lower end is the binding one.
* (Q̃, Ỹ, μ, γ²) → (λQ̃, λỸ, λμ, γ²/λ) with λ ≤ 1 keeps (19) (Schur complement: every term
  scales by λ or less), and makes Ỹ Q̃⁻¹ Ỹᵀ ≤ c of (23) hold from λ = c/(2·Ỹ Q̃⁻¹ Ỹᵀ) down;
  also the ellipsoid bound Q̃₅₅ ≤ e when it is posed.  Below λ = LAMBDA_MIN (large ρ_p) such a
  start was measured to save nothing, and the point gets none.

That point is far from the central path, and the first centring from it took about 18 of
stage 1's 35 Newton steps (a drift of Q̃₀₁ to near the box, and γ² from 1e3/λ down to
about 1.4·γ*²).  So each point is given, before it, up to :data:`CANDIDATES` *central
references*: per band, stage 1 solved once by the JAX rung at (the band's lower ε, ρ_ref)
for each ρ_ref of :data:`RHO_REFS`, and the centred point :data:`CENTRAL` of its path kept
(:func:`central_references`, stored beside the programs as ``central-KEY.npz``).  A point
gets those of its band with ρ_ref ≥ ρ_p, the nearest first: (23) is then looser for it than
for the reference at the same ε.  They carry no guarantee ((19) moves with ε inside the
band): they are candidates, and the backend takes the first that is strictly feasible.

A start is only a hint: the JAX backend uses the first candidate that is strictly inside
every block and the box (:func:`jaxsusp.lmi_ipm._solve`), and runs phase 1 where none is;
cvxpy's rungs ignore it.  What is accepted is unchanged (the same independent verification).
"""

from __future__ import annotations

import hashlib
import io
import warnings
from pathlib import Path
from typing import Sequence

import cvxpy as cp
import numpy as np

from . import programs
from .io import write_atomic
from .lmi import LMIPoint
from .lmi_blocks import phi19_expr
from .lmi_ipm import STARTS

#: edges of the ε bands, one reference point each; a point outside gets no start.  Stage 1 on
#: 96 points of the search's range, Newton steps summed over chunks of 8: one band
#: [0.05, 0.95] 607, these five 530, no start 805
BANDS = (0.01, 0.05, 0.3, 0.6, 0.8, 0.99)
#: the references' γ²: 1e3 gave 604, 3e3 638 and 1e4 689 (one band, the same points)
G0 = 1e3
TRACE = 1e4  #: tr Q̃ ≤ TRACE bounds the reference problem (scaled coordinates)
#: the smallest λ a start is given at.  The GA's range (ε ∈ [0.01, 0.99], ρ_p ∈ [1e-8, 1e2]),
#: 96 points, rows with a start solved first: 0 (all) 799, 1e-3 703, 1e-2 673, 1e-1 721,
#: no start 842
LAMBDA_MIN = 1e-2
#: ρ_p of the central references: per band, stage 1 solved at (band's lower ε, each of these)
#: by the JAX rung, once per plant, formulation and solver version (50 solves, one batch).
#: Stage 1 + stage 2 Newton steps summed over chunks of 8, 96 points (search's range | GA's),
#: with CENTRAL 2: 527 | 762 against 689 | 860 with the scaled reference points alone
RHO_REFS = tuple(10.0**k for k in range(-7, 3))
#: the centred point of each reference's path taken: the same points, 0: 543 | 733, 1: 523 |
#: 745, 2: 527 | 762, 3: 574 | 812 (with stage 2's STAGE2_START_SHARE at ½); 1 and ¾: 516 |
#: 729 (second seed 526 | 753)
CENTRAL = 1
#: central references a point is given at most (then its scaled reference point)
CANDIDATES = STARTS - 1


def _reference(sc, lo: float, hi: float) -> tuple | None:
    """(Q̃, μ, Ỹ1, Ỹ2) deepest inside (19) for ε ∈ [lo, hi] with γ² = G0, or None."""
    Q = cp.Variable((6, 6), symmetric=True)
    Y = [cp.Variable((1, 6)) for _ in range(2)]
    mu, t = cp.Variable(nonneg=True), cp.Variable()
    cons = [Q >> t * np.eye(6), cp.trace(Q) <= TRACE]
    b = (2.0 / (1.0 - lo)) ** 2
    for A, Yi in zip(sc.A, Y):
        for e in (lo, hi):
            cons.append(phi19_expr(A, sc.B1, sc.B2, sc.C, Q, Yi, 0.5 * (1.0 + e) * Yi, mu,
                                   cp.Constant(G0), b) << -t * np.eye(9))
    prob = cp.Problem(cp.Maximize(t), cons)
    try:
        with warnings.catch_warnings():  # "may be inaccurate": the backend checks each start
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or not (t.value or 0) > 0:
        return None
    return 0.5 * (Q.value + Q.value.T), float(mu.value), Y[0].value, Y[1].value


def _key(sc) -> str:
    h = hashlib.sha256(programs.source_digest().encode())  # the package's source, libraries
    h.update(repr((BANDS, G0, TRACE)).encode())
    for a in (*sc.A, sc.B1, sc.B2, sc.C):
        h.update(np.ascontiguousarray(a, float).tobytes())
    return h.hexdigest()[:32]


_memo: dict = {}  # key → the bank, once per process


def _cached(name: str, key: str, keys: Sequence[str], solve) -> dict:
    """The arrays ``keys`` stored beside the programs as ``NAME-KEY.npz`` (the program
    cache's folder), or ``solve()``'s, then stored there (the cache only saves time: an
    unreadable or incomplete file is solved again and replaced)."""
    folder = programs.cache_dir()
    path = None if folder is None else Path(folder) / f"{name}-{key}.npz"
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in keys}
        except (OSError, KeyError, ValueError):
            pass
    got = solve()
    if path is not None:
        buf = io.BytesIO()
        np.savez(buf, **got)
        try:
            write_atomic(path, buf.getvalue())
        except OSError:
            pass
    return got


def _bank_arrays(sc) -> dict:
    """The references of every band, solved, as arrays (``ok{k}`` False where none)."""
    arrays = {}
    for k, (lo, hi) in enumerate(zip(BANDS[:-1], BANDS[1:])):
        r = _reference(sc, lo, hi)
        arrays[f"ok{k}"] = np.array(r is not None)
        Q, mu, Y1, Y2 = r if r is not None else (np.zeros((6, 6)), 0.0, np.zeros((1, 6)),
                                                np.zeros((1, 6)))
        arrays.update({f"Q{k}": Q, f"mu{k}": np.array(mu), f"Y1{k}": Y1, f"Y2{k}": Y2})
    return arrays


def _stored_or_solved(key: str, sc) -> tuple:
    """The references of every band (None where there is none), from ``starts-KEY.npz``
    beside the programs when stored there, else solved and stored."""
    n = len(BANDS) - 1
    keys = [f"{v}{k}" for k in range(n) for v in ("ok", "Q", "mu", "Y1", "Y2")]
    z = _cached("starts", key, keys, lambda: _bank_arrays(sc))
    return tuple(None if not z[f"ok{k}"] else (z[f"Q{k}"], float(z[f"mu{k}"]), z[f"Y1{k}"],
                                               z[f"Y2{k}"]) for k in range(n))


def bank(engine) -> tuple:
    """The engine's reference points, one per band of :data:`BANDS` (None: none found)."""
    sc = engine.sc
    key = _key(sc)
    if key not in _memo:
        _memo[key] = _stored_or_solved(key, sc)
    return _memo[key]


def _central_solved(engine, form) -> dict:
    """The central references of every band and ρ_p of :data:`RHO_REFS`: arrays (bands,
    refs, ...) of Q̃, μ, g, Ỹ1, Ỹ2 and ``ok`` (False where the solve gave no such point)."""
    bands, refs = len(BANDS) - 1, len(RHO_REFS)
    pts = [LMIPoint(lo, r) for lo in BANDS[:-1] for r in RHO_REFS]
    first = stage1_starts(engine, form, pts, with_central=False)
    sols = engine.solve_many(form, pts, solver="jax", check_hinf=False, start=first)
    out = dict(ok=np.zeros(bands * refs, bool), Q=np.zeros((bands * refs, 6, 6)),
               mu=np.zeros(bands * refs), g=np.zeros(bands * refs),
               Y1=np.zeros((bands * refs, 1, 6)), Y2=np.zeros((bands * refs, 1, 6)))
    for j, s in enumerate(sols):
        if s.verified and s.path is not None and len(s.path) > CENTRAL:
            out["ok"][j] = True
            for name, v in zip(("Q", "mu", "g", "Y1", "Y2"), s.path.point(CENTRAL)):
                out[name][j] = v
    return {k: v.reshape((bands, refs) + v.shape[1:]) for k, v in out.items()}


def central_references(engine, form) -> dict:
    """:func:`_central_solved`, from the program cache's folder when stored there
    (``central-KEY.npz``), else solved and stored; once per process."""
    h = hashlib.sha256(_key(engine.sc).encode())
    h.update(repr((RHO_REFS, CENTRAL, bool(form.ellipsoid), engine.force_region,
                   getattr(engine.backend, "opts", None))).encode())
    key = h.hexdigest()[:32]
    if key not in _memo:
        _memo[key] = _cached("central", key, ("ok", "Q", "mu", "g", "Y1", "Y2"),
                             lambda: _central_solved(engine, form))
    return _memo[key]


def stage1_starts(engine, form, points: Sequence, with_central: bool = True) -> list:
    """Per point, starts for the stage-1 formulation ``form`` in the solver's coordinates
    (Q̃, μ, γ², Ỹ1, Ỹ2): a list of candidates, the central references of its band with
    ρ_ref ≥ ρ_p first (nearest first, :data:`CANDIDATES` at most; only hints: the backend
    uses the first that is strictly feasible) and then the band's scaled reference point, or
    None (none at all).  ``with_central=False``: the scaled reference point alone, or None (no
    band, or λ < :data:`LAMBDA_MIN`)."""
    if engine.fixed_gains:  # certification: Y = K·Q, no free Ỹ to start from
        return [None] * len(points)
    scaled = _scaled_starts(engine, form, points)
    if not with_central:
        return scaled
    C = central_references(engine, form)
    out = []
    for pt, s in zip(points, scaled):
        k = int(np.searchsorted(BANDS, float(pt.eps), side="right")) - 1
        cands = []
        if 0 <= k < len(BANDS) - 1:
            for j in np.flatnonzero(np.asarray(RHO_REFS) >= float(pt.rho) * (1 - 1e-12)):
                if C["ok"][k, j] and len(cands) < CANDIDATES:
                    cands.append(tuple(C[v][k, j] for v in ("Q", "mu", "g", "Y1", "Y2")))
        cands += [] if s is None else [s]
        out.append(cands or None)
    return out


def _scaled_starts(engine, form, points: Sequence) -> list[tuple | None]:
    """Per point, the band's reference point scaled into (23), or None."""
    refs = bank(engine)
    # each reference's max_i Ỹ_i Q̃⁻¹ Ỹ_iᵀ, which (23) bounds by c
    quads = [None if r is None else max((Yi @ np.linalg.solve(r[0], Yi.T)).item()
                                        for Yi in r[2:]) for r in refs]
    out: list[tuple | None] = []
    for pt in points:
        k = int(np.searchsorted(BANDS, float(pt.eps), side="right")) - 1
        ref = refs[k] if 0 <= k < len(refs) else None
        if ref is None:
            out.append(None)
            continue
        Q, mu, Y1, Y2 = ref
        vals = engine.assign(form, pt)
        lam = min(1.0, 0.5 * vals[engine.par.c] / quads[k])
        if form.ellipsoid:
            lam = min(lam, 0.5 * vals[engine.par.e] / Q[4, 4])
        out.append(None if not lam >= LAMBDA_MIN else
                   (lam * Q, lam * mu, G0 / lam, lam * Y1, lam * Y2))
    return out
