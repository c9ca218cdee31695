"""Sums written out term by term, for the simulator's inner loop.

Under ``jax.vmap`` a matrix or vector product (``A @ x``, ``jnp.dot``) becomes a batched dot,
which XLA on a CPU runs as a kernel of its own (YNNPACK) that fuses with nothing; the
vector field, the W_k filter and the stiff path's solves would pay one such kernel per
product and stage, more than the rest of the step.  Written as left-to-right sums of
scalar products over the entries that are not structurally zero, each component of a stage
is part of one elementwise kernel.  One function, so that every such sum adds in the same
order (the simulator's results are compared bit for bit across versions).
"""

from __future__ import annotations

from typing import Sequence


def term_sum(terms: Sequence):
    """t₀ + t₁ + … added left to right (scalars or arrays alike; at least one term)."""
    acc = terms[0]
    for t in terms[1:]:
        acc = acc + t
    return acc


def scalar_dot(a: Sequence, b: Sequence):
    """Σ a_i·b_i over two sequences of scalars (or of arrays alike), term by term."""
    return term_sum([u * v for u, v in zip(a, b)])
