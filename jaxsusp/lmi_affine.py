"""A compiled cvxpy SDP read back as bilinear coefficient tensors, for a batched solver.

The engine's formulations (:mod:`jaxsusp.lmi`) are DPP: every constraint block is an affine
function of the decision variables whose coefficients are affine in the Parameters.  With
x ∈ Rⁿ the free coordinates of all variables and p̂ = (1, p_1, …, p_P) the flattened
Parameter entries, every block is

    F_k(x; p) = Σ_j p̂_j (C_k[j, 0] + Σ_i x_i C_k[j, i]),      C_k: (P+1, n+1, s_k, s_k)

and the objective is c(p)ᵀx + c₀(p) (Minimize; Maximize is negated) or −log det G(x; p)
(Maximize(log_det(G))), G bilinear the same way.  :func:`extract` gets the tensors
numerically, by setting Parameter and Variable values to basis vectors and reading the
constraint expressions' values, and then checks the bilinear model at a random (p, x) against
cvxpy's own evaluation.  Whatever does not fit (equalities, other atoms or cones, a mismatch)
raises :class:`Unsupported`, and the caller uses cvxpy instead: no LMI is re-derived here.

Blocks (all must be ⪰ 0): ``A >> B`` gives A − B; a scalar or elementwise inequality
``lhs <= rhs`` gives one 1×1 block rhs − lhs per entry; a variable with ``nonneg=True`` adds
x ≥ 0 per entry.  Symmetric variables use the basis E_ii, E_ij + E_ji (i < j).
"""

from __future__ import annotations

import functools
import hashlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cvxpy as cp
import numpy as np

from .io import write_atomic

#: The bilinear model must reproduce cvxpy's values to this relative accuracy (a few hundred
#: rounding errors of the entries; a genuine non-bilinearity is off by O(1)).
BILINEAR_RTOL = 1e-9
_OK_ATTRIBUTES = {"nonneg", "symmetric", "real"}


class Unsupported(ValueError):
    """The formulation is not a bilinear SDP this module can read; use cvxpy."""


@dataclass(frozen=True)
class VarMap:
    """Where a cvxpy variable's value lives in x: value = Σ_i x[offset + i]·basis[i]."""

    offset: int
    basis: np.ndarray  #: (m, *shape)

    @functools.cached_property
    def solver(self) -> np.ndarray:
        """(m, size): the least-squares map from a flattened value to the m coordinates
        (a pseudo-inverse, once: ``coordinates`` ran 995 lstsq calls in a batch of 100).

        For a basis of disjoint supports (every one :func:`_basis` makes) that is the basis
        divided by each member's squared norm, exactly (entries 1 and 1/2): a batch's
        coordinates are then the same bit for bit whatever the number of rows (numpy's
        pseudo-inverse left entries like 1e-17 that BLAS summed in another order for one row)."""
        Bf = self.basis.reshape(len(self.basis), -1)
        gram = Bf @ Bf.T
        if np.array_equal(gram, np.diag(np.diagonal(gram))) and np.all(np.diagonal(gram) > 0):
            return Bf / np.diagonal(gram)[:, None]
        return np.linalg.pinv(Bf.T)


@dataclass(frozen=True)
class AffineSDP:
    """The coefficient tensors of one formulation, grouped by block size.

    ``groups`` maps a block size s to C of shape (k_s, P+1, n+1, s, s) (all blocks ⪰ 0);
    ``c`` (P+1, n+1) is the linear objective (minimised; all zero for a log-det one);
    ``G`` (P+1, n+1, s, s) or None: the objective is −log det G; ``sign`` is +1 for Minimize,
    −1 for Maximize (the cvxpy objective value is sign·f₀).  ``params`` are the Parameters in
    p̂ order, ``sizes`` their entry counts; ``vars`` maps each Variable to its coordinates.
    """

    n: int
    groups: dict
    c: np.ndarray
    G: np.ndarray | None
    sign: float
    params: tuple
    sizes: tuple
    vars: dict

    @property
    def m(self) -> int:
        """Barrier parameter: the sum of all block sizes (the duality gap is ≤ m/t)."""
        return int(sum(s * C.shape[0] for s, C in self.groups.items()))

    def phat_many(self, assignments: Sequence) -> np.ndarray:
        """p̂ (B, P+1) of many assignments, one array per parameter; a row that
        :meth:`phat` refuses (a missing or unusable value) is NaN."""
        B, width = len(assignments), 1 + sum(self.sizes)
        try:
            out = np.concatenate([np.ones((B, 1))] + [
                np.array([np.asarray(a[par], float).reshape(-1) for a in assignments]).reshape(B, -1)
                for par in self.params], axis=1)
            if out.shape == (B, width):
                return out
        except (KeyError, ValueError, TypeError):
            pass
        rows = np.full((B, width), np.nan)  # row by row, to find the bad ones
        for j, a in enumerate(assignments):
            try:
                rows[j] = self.phat(a)
            except (Unsupported, ValueError, TypeError):
                pass
        return rows

    def phat(self, assignment) -> np.ndarray:
        """p̂ (P+1,) of one assignment {Parameter: value}; a missing value raises."""
        out = [np.ones(1)]
        for par in self.params:
            if par not in assignment:
                raise Unsupported(f"no value for parameter {par.name()}")
            out.append(np.asarray(assignment[par], float).reshape(-1))
        return np.concatenate(out)

    def coordinates(self, values) -> np.ndarray:
        """x (n,) from {Variable: value}; variables not given are 0 (least squares per basis)."""
        return self.coordinates_many(list(values), [tuple(values.values())])[0]

    def coordinates_many(self, read, rows: Sequence[tuple]) -> np.ndarray:
        """x (B, n) from B tuples of values of the variables ``read`` (in that order), one
        product per variable (the others 0): :meth:`coordinates` of each row."""
        x = np.zeros((len(rows), self.n))
        for i, v in enumerate(read):
            if v in self.vars:
                m = self.vars[v]
                vals = np.array([np.asarray(r[i], float).reshape(-1) for r in rows])
                x[:, m.offset:m.offset + len(m.basis)] = vals @ m.solver.T
        return x

    def values(self, x: np.ndarray, read) -> tuple:
        """The variables in ``read`` at the coordinates x (n,), or stacked (B, *shape) each
        for a stack x (B, n)."""
        return tuple(np.tensordot(x[..., m.offset:m.offset + len(m.basis)], m.basis, 1)
                     for m in (self.vars[v] for v in read))


def _basis(v: cp.Variable) -> np.ndarray:
    shape = v.shape
    if v.attributes.get("symmetric"):
        k = shape[0]
        out = []
        for i in range(k):
            for j in range(i, k):
                E = np.zeros(shape)
                E[i, j] = E[j, i] = 1.0
                out.append(E)
        return np.array(out)
    size = int(np.prod(shape, dtype=int))
    return np.eye(size).reshape((size, *shape))


def _blocks(problem: cp.Problem):
    """Functions of nothing that return each block's current value (after values are set)."""
    out = []
    for con in problem.constraints:
        if isinstance(con, cp.constraints.PSD):
            e = con.args[0]
            if len(e.shape) != 2 or e.shape[0] != e.shape[1]:
                raise Unsupported("non-square PSD constraint")
            out.append((e.shape[0], lambda e=e: np.asarray(e.value, float)))
        elif isinstance(con, cp.constraints.Inequality):  # lhs <= rhs: rhs − lhs ≥ 0
            lhs, rhs = con.args
            for k in range(int(np.prod(con.shape, dtype=int))):
                out.append((1, lambda l=lhs, r=rhs, k=k, sh=con.shape: np.reshape(
                    np.ravel((np.asarray(r.value, float) - np.asarray(l.value, float))
                             * np.ones(sh))[k], (1, 1))))
        else:
            raise Unsupported(f"constraint {type(con).__name__}")
    for v in problem.variables():
        if v.attributes.get("nonneg"):
            for k in range(v.size):
                out.append((1, lambda v=v, k=k: np.reshape(np.ravel(v.value)[k], (1, 1))))
    return out


def _objective(problem: cp.Problem):
    obj = problem.objective
    sign = 1.0 if isinstance(obj, cp.Minimize) else -1.0
    e = obj.args[0]
    if sign < 0 and isinstance(e, cp.atoms.log_det):
        G = e.args[0]
        return sign, None, (G.shape[0], lambda: np.asarray(G.value, float))
    if not e.is_affine() or e.size != 1:
        raise Unsupported(f"objective {type(obj).__name__}({type(e).__name__})")
    return sign, (lambda: sign * float(np.asarray(e.value).reshape(()))), None


def extract(problem: cp.Problem, seed: int = 0, cache: Path | None = None) -> AffineSDP:
    """The bilinear tensors of ``problem`` (restores nothing: values are left set).

    ``cache``: a folder where extractions are kept (:func:`jaxsusp.programs.cache_dir`).  The
    tensors take (P+1)·(n+1) evaluations of cvxpy's expressions (0.45 s for each of the two
    design stages, in every process that solves: a search's workers included); a stored set
    is found by the problem's structure and its values at one fixed generic point, and used
    only after the same check at a random point that a new extraction passes.
    """
    m = _Model(problem)
    path = None if cache is None else Path(cache) / f"lmi-{m.digest()}.npz"
    if path is not None and path.is_file():
        try:
            with np.load(path) as f:
                E = [f[f"E{k}"] for k in range(len(m.blocks))]
                c, G = f["c"], (f["G"] if "G" in f else None)
            return m.assemble(E, c, G, seed)
        except (OSError, ValueError, KeyError, Unsupported):  # damaged or foreign: extract again
            pass
    E, c, G = m.tensors()
    sdp = m.assemble(E, c, G, seed)
    if path is not None:
        buf = io.BytesIO()
        np.savez(buf, c=c, **({} if G is None else {"G": G}), **{f"E{k}": T for k, T in enumerate(E)})
        try:
            write_atomic(path, buf.getvalue())
        except OSError:  # the cache only saves time
            pass
    return sdp


class _Model:
    """One problem's coordinates, blocks and objective, set and evaluated through cvxpy."""

    def __init__(self, problem: cp.Problem):
        self.variables, self.params = problem.variables(), problem.parameters()
        for v in self.variables:
            bad = {k for k, a in v.attributes.items() if a and k not in _OK_ATTRIBUTES}
            if bad or not v.is_real():
                raise Unsupported(f"variable {v.name()} with {sorted(bad) or 'complex'}")
        for par in self.params:
            if not par.is_real():
                raise Unsupported(f"complex parameter {par.name()}")
        self.bases = [_basis(v) for v in self.variables]
        self.offsets = np.cumsum([0] + [len(b) for b in self.bases])
        self.n = int(self.offsets[-1])
        self.sizes = tuple(int(p.size) for p in self.params)
        self.P = int(sum(self.sizes))
        self.blocks = _blocks(problem)
        self.sign, self.lin, self.logdet = _objective(problem)

    def set_x(self, x):
        for v, b, o in zip(self.variables, self.bases, self.offsets):
            v.value = np.tensordot(x[o:o + len(b)], b, 1)

    def set_p(self, p):
        k = 0
        for par, s in zip(self.params, self.sizes):
            par.value = np.reshape(p[k:k + s], par.shape)
            k += s

    def evaluate(self):
        mats = [f() for _, f in self.blocks]
        return mats, (self.lin() if self.lin else 0.0), (self.logdet[1]() if self.logdet else None)

    def generic_point(self, seed: int):
        """A generic (p, x): p in [0.5, 2], x of either sign (nonnegative variables: ≥ 0.5)."""
        rng = np.random.default_rng(seed)
        signs = np.concatenate([np.full(len(b), 1.0) if v.attributes.get("nonneg")
                                else rng.choice([-1.0, 1.0], len(b)) for v, b in zip(self.variables, self.bases)])
        return rng.uniform(0.5, 2.0, self.P), signs * rng.uniform(0.5, 2.0, self.n)

    def digest(self) -> str:
        """The structure and the values at one fixed generic point, with this module's source."""
        p, x = self.generic_point(20_260_101)
        self.set_p(p)
        self.set_x(x)
        mats, f, g = self.evaluate()
        h = hashlib.sha256(Path(__file__).read_bytes())
        h.update(repr((self.n, self.sizes, self.sign, [s for s, _ in self.blocks],
                       None if self.logdet is None else self.logdet[0])).encode())
        for a in mats + [np.asarray(f, float)] + ([] if g is None else [g]):
            h.update(np.ascontiguousarray(a, float).tobytes())
        return h.hexdigest()[:40]

    def tensors(self):
        """E per block (P+1, n+1, s, s), c (P+1, n+1), G or None: coefficients of p̂ and x̂."""
        n, P = self.n, self.P
        E = [np.zeros((P + 1, n + 1, s, s)) for s, _ in self.blocks]
        c = np.zeros((P + 1, n + 1))
        G = None if self.logdet is None else np.zeros((P + 1, n + 1, self.logdet[0], self.logdet[0]))
        for j in range(P + 1):  # p = 0, then each unit vector: p̂ = (1, e_j)
            p = np.zeros(P)
            if j:
                p[j - 1] = 1.0
            self.set_p(p)
            for i in range(n + 1):
                x = np.zeros(n)
                if i:
                    x[i - 1] = 1.0
                self.set_x(x)
                mats, f, g = self.evaluate()
                for Ek, M in zip(E, mats):
                    Ek[j, i] = M
                c[j, i] = f
                if G is not None:
                    G[j, i] = g
        for T in E + [c] + ([] if G is None else [G]):  # constant parts out of the others
            T[:, 1:] -= T[:, :1]
            T[1:] -= T[:1]
        return E, c, G

    def assemble(self, E, c, G, seed: int) -> AffineSDP:
        """The :class:`AffineSDP` of tensors that reproduce cvxpy at a generic point, or
        :class:`Unsupported`."""
        shapes = [(self.P + 1, self.n + 1, s, s) for s, _ in self.blocks]
        if [T.shape for T in E] != shapes or c.shape != (self.P + 1, self.n + 1):
            raise Unsupported("tensors of another problem")
        p, x = self.generic_point(seed)  # the model must hold at a generic point
        self.set_p(p)
        self.set_x(x)
        mats, f, g = self.evaluate()
        ph, xh = np.concatenate([[1.0], p]), np.concatenate([[1.0], x])
        model = [np.einsum("j,i,jiab->ab", ph, xh, T) for T in E]
        checks = list(zip(mats, model)) + [(np.array(f), ph @ c @ xh)]
        if (G is None) != (g is None):
            raise Unsupported("tensors of another problem")
        if G is not None:
            checks.append((g, np.einsum("j,i,jiab->ab", ph, xh, G)))
        for direct, mod in checks:
            scale = 1.0 + np.max(np.abs(direct))
            if np.shape(direct) != np.shape(mod) or not np.all(np.isfinite(direct)) \
                    or np.max(np.abs(direct - mod)) > BILINEAR_RTOL * scale:
                raise Unsupported("the problem is not bilinear in (parameters, variables)")
        groups: dict = {}
        for (s, _), T in zip(self.blocks, E):
            if np.max(np.abs(T - np.swapaxes(T, -1, -2))) > 0:
                T = 0.5 * (T + np.swapaxes(T, -1, -2))
            groups.setdefault(s, []).append(T)
        vars_ = {v: VarMap(int(o), b) for v, b, o in zip(self.variables, self.bases, self.offsets)}
        return AffineSDP(self.n, {s: np.stack(Ts) for s, Ts in sorted(groups.items())}, c, G, self.sign,
                         tuple(self.params), self.sizes, vars_)
