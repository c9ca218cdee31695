"""The JAX rung of the LMI engine: the batched barrier method (:mod:`jaxsusp.lmi_ipm`) behind
the engine's :class:`~jaxsusp.lmi_backends.Backend` interface, cvxpy's rungs after it."""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from . import programs
from .lmi_affine import Unsupported, extract
from .lmi_backends import Answer, Attempt, CvxpyBackend, Path, TryOutcome
from .lmi_ipm import FAILED, INFEASIBLE, OPTIMAL, BatchedSDP, IPMOptions

_WORDS = {OPTIMAL: "optimal", INFEASIBLE: "infeasible", FAILED: "failed"}


class JaxBackend:
    """:class:`~jaxsusp.lmi_backends.Backend` with the batched barrier method as first rung.

    Ladder: 'auto' = JAX, then cvxpy's (Clarabel rungs, SCS) for whatever did not verify;
    'jax' = JAX alone; 'clarabel' / 'scs' = cvxpy's rungs alone.  A formulation that
    :func:`~jaxsusp.lmi_affine.extract` cannot read gets FAILED answers at the JAX rung
    (the next rungs then solve it), so nothing a client builds is refused.
    """

    name = "jax"

    def __init__(self, opts: IPMOptions = IPMOptions()):
        self.opts = opts
        self._cvxpy = CvxpyBackend()
        self._compiled: dict = {}  # id(problem) → (problem, BatchedSDP or the reason why not)

    def attempts(self, solver: str) -> Sequence[Attempt]:
        name = "AUTO" if solver is None else str(solver).upper()
        if name == "JAX":
            return [Attempt("JAX")]
        if name == "AUTO":
            return [Attempt("JAX"), *self._cvxpy.attempts("auto")]
        return self._cvxpy.attempts(solver)

    def batched(self, problem) -> BatchedSDP | str:
        """The formulation's tensors (extracted once per problem), or why it cannot be read."""
        key = id(problem)
        if key not in self._compiled:
            try:
                got: BatchedSDP | str = BatchedSDP(extract(problem, cache=programs.cache_dir()), self.opts)
            except Unsupported as e:
                got = str(e)
            self._compiled[key] = (problem, got)
        return self._compiled[key][1]

    def solve(self, problem, assignments, attempt, read, start=None) -> list[Answer]:
        """One rung for all assignments; ``start`` (optional): per assignment, values of
        ``read`` (or None, or a list of such candidates, at most ``lmi_ipm.STARTS``) to begin
        phase 2 from, the first of them that is strictly feasible."""
        return self.submit(problem, assignments, attempt, read, start)()

    def submit(self, problem, assignments, attempt, read, start=None):
        """:meth:`solve`, begun: the JAX rung's chunks are dispatched to the devices now, and
        the function returned waits for them (cvxpy's rungs run when it is called).

        Each answer's ``seconds`` is its share of the time this call and the wait for its
        answers took: while batches are in flight side by side, the time the caller spends on
        other work in between (verifying another batch) is not counted again here."""
        if attempt.solver != "JAX":
            return lambda: self._cvxpy.solve(problem, assignments, attempt, read)
        t0 = time.perf_counter()
        S = self.batched(problem)
        if isinstance(S, str):
            out = [Answer(TryOutcome.FAILED, f"unsupported formulation ({S})")] * len(assignments)
            return lambda: out
        rows = S.sdp.phat_many(assignments)  # a member without usable values: a NaN row
        # per assignment None, values of ``read``, or a list of such candidates (the first
        # strictly feasible one is used)
        cands = [[] if v is None else list(v) if isinstance(v, list) else [v]
                 for v in (start or [None] * len(rows))]
        x0 = np.full((len(rows), max([1] + [len(c) for c in cands]), S.sdp.n), np.nan)
        where = [(j, k) for j, c in enumerate(cands) for k in range(len(c))]
        if where:  # one product per variable for the batch
            j, k = np.array(where).T
            x0[j, k] = S.sdp.coordinates_many(read, [cands[a][b] for a, b in where])
        wait = S.submit(rows, x0)
        t_submit = time.perf_counter() - t0
        return lambda: self._answers(S, wait, t_submit, len(assignments), read)

    def _answers(self, S, wait, t_submit: float, n: int, read) -> list[Answer]:
        t0 = time.perf_counter()
        res = wait()
        dt = (t_submit + time.perf_counter() - t0) / max(n, 1)  # the batch's share
        out = []
        stacked = S.sdp.values(res.x, read)  # one product per variable for the whole batch
        on_path = S.sdp.values(res.path, read)
        for j, (st, it) in enumerate(zip(res.status, res.iterations)):
            word = f"{_WORDS.get(int(st), 'failed')} ({int(it)} Newton steps)"
            if st == OPTIMAL:
                path = Path(res.path_f0[j], tuple(v[j] for v in on_path))
                out.append(Answer(TryOutcome.SOLVED, word, tuple(v[j] for v in stacked), dt,
                                  path))
            else:
                out.append(Answer(TryOutcome.INFEASIBLE if st == INFEASIBLE else
                                  TryOutcome.FAILED, word, seconds=dt))
        return out
