"""Backends of :class:`jaxsusp.lmi.LMIEngine`: who solves a compiled problem, and the ladder.

A backend receives a compiled cvxpy problem (DPP: its cone data is an affine function of the
Parameters), a list of parameter assignments and one rung of the retry ladder, and returns
one :class:`Answer` per assignment.  :class:`CvxpyBackend` solves them one after the other
with cvxpy's solvers; ``"jax"`` (:class:`jaxsusp.lmi_jax.JaxBackend`) reads the affine map
once and solves all assignments in one batched barrier method, with cvxpy's ladder behind
it for whatever it does not verify.  A backend
never decides what is certified: the engine verifies every answer.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Mapping, Protocol, Sequence

import cvxpy as cp
import numpy as np

from .errors import InputError

SOLVERS = ("CLARABEL", "SCS")


class TryOutcome(Enum):
    """What one backend attempt produced (before any verification)."""

    SOLVED = "solved"  #: a point is available
    INFEASIBLE = "infeasible"  #: the solver claims infeasibility
    FAILED = "failed"  #: neither


@dataclass(frozen=True)
class Attempt:
    """One rung of the retry ladder: a solver name and its options."""

    solver: str
    options: Mapping = field(default_factory=dict)


@dataclass(frozen=True)
class Answer:
    """What one attempt at one point returned; ``values`` (scaled coordinates) when SOLVED."""

    outcome: TryOutcome
    solver_status: str  #: the backend's own word: for the notes, never for a decision
    values: tuple | None = None  #: values of the variables asked for, in that order
    seconds: float = 0.0
    #: an interior-point backend's centred points on the way to ``values``; None for the others
    path: "Path | None" = None


@dataclass(frozen=True)
class Path:
    """Centred points of a barrier method on its way to an answer, the most central first.

    ``f0`` (k,): the objective at each (NaN for an unused slot); ``values``: the variables
    asked for, each stacked (k, *shape), as :attr:`Answer.values` holds one point.
    """

    f0: np.ndarray
    values: tuple

    def __len__(self) -> int:
        return int(np.sum(np.isfinite(self.f0)))

    def point(self, k: int) -> tuple:
        """The k-th point's values, as :attr:`Answer.values`."""
        return tuple(v[k] for v in self.values)

    def first_below(self, limit: float) -> tuple | None:
        """The most central point whose objective is below ``limit``, or None."""
        below = np.flatnonzero(self.f0 < limit)
        return self.point(int(below[0])) if below.size else None


class Backend(Protocol):
    """Solves a compiled problem at many parameter assignments, one ladder rung at a time."""

    name: str

    def attempts(self, solver: str) -> Sequence[Attempt]:
        """The retry ladder for ``solver`` ('auto' or one name); InputError if unknown."""

    def solve(self, problem: cp.Problem, assignments: Sequence[Mapping], attempt: Attempt,
              read: Sequence[cp.Variable], start=None) -> list[Answer]:
        """One :class:`Answer` per assignment (Parameter → value), values of ``read``.

        ``start``: optional per assignment, values of ``read`` (or None, or a list of such
        candidates) a backend may begin from (a hint: an interior-point backend uses the first
        that is strictly feasible).
        """


#: Clarabel's exponential cone (logdet) sometimes stops with a NumericalError at default
#: settings and converges with shorter steps, without equilibration or at looser tolerances;
#: every answer is verified anyway.  SCS (first order) rarely verifies here; it is the last
#: resort, at tight tolerance (it solved projections Clarabel had declared infeasible).
_LADDER = {
    "CLARABEL": (Attempt("CLARABEL"),
                 Attempt("CLARABEL", {"max_step_fraction": 0.9}),
                 Attempt("CLARABEL", {"equilibrate_enable": False}),
                 Attempt("CLARABEL", {"tol_gap_rel": 1e-4, "tol_gap_abs": 1e-4, "tol_feas": 1e-6})),
    "SCS": (Attempt("SCS", {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 10000}),),
}
_CVXPY_OUTCOME = {cp.OPTIMAL: TryOutcome.SOLVED, cp.OPTIMAL_INACCURATE: TryOutcome.SOLVED,
                  cp.INFEASIBLE: TryOutcome.INFEASIBLE,
                  cp.INFEASIBLE_INACCURATE: TryOutcome.INFEASIBLE}


class CvxpyBackend:
    """cvxpy's own solvers, one assignment after the other."""

    name = "cvxpy"

    def attempts(self, solver: str) -> Sequence[Attempt]:
        order = SOLVERS if solver in (None, "auto") else (str(solver).upper(),)
        if order[0] not in SOLVERS:
            raise InputError(f"unknown solver {solver!r}; use auto, {', '.join(SOLVERS)}")
        return [a for name in order for a in _LADDER[name]]

    def solve(self, problem, assignments, attempt, read, start=None):
        out = []
        for values in assignments:
            for par, v in values.items():
                par.value = v
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():  # "may be inaccurate": the verification decides
                    warnings.simplefilter("ignore")
                    problem.solve(solver=attempt.solver, **attempt.options)
            except cp.error.SolverError as e:
                word = str(e).split(".")[0][:60]  # cvxpy's "Solver 'X' failed"
                out.append(Answer(TryOutcome.FAILED, f"solver_error ({word})",
                                  seconds=time.perf_counter() - t0))
                continue
            outcome = _CVXPY_OUTCOME.get(problem.status, TryOutcome.FAILED)
            vals = tuple(None if v.value is None else np.array(v.value) for v in read)
            if outcome is TryOutcome.SOLVED and any(v is None for v in vals):
                outcome = TryOutcome.FAILED
            out.append(Answer(outcome, str(problem.status),
                              vals if outcome is TryOutcome.SOLVED else None,
                              time.perf_counter() - t0))
        return out


def _jax_backend() -> Backend:
    """The batched JAX barrier method (imported on first use: it pulls in jax.numpy)."""
    from .lmi_jax import JaxBackend

    return JaxBackend()


BACKENDS: dict[str, Callable[[], Backend]] = {"cvxpy": CvxpyBackend, "jax": _jax_backend}


def batch_rows(backend: str) -> int:
    """Points ``backend`` solves side by side in one batch (its batches are padded to
    multiples of this): the JAX barrier method's chunk; 1 for cvxpy, which solves one at a time."""
    if backend == "jax":
        from .lmi_ipm import CHUNK

        return CHUNK
    return 1
