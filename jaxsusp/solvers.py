"""Integrators as data, in the way diffrax's solvers are: the rollout reads which one to use.

* :class:`RK4`: classical fixed-step Runge–Kutta 4 with ``substeps`` steps per sample interval
  (chosen per gain set from the closed-loop spectra: :mod:`jaxsusp.stepsize`).  A Python int
  is static (the substep loop is unrolled, and ``jax.grad`` goes through it); a JAX integer is
  traced, so that one compiled program serves every substep count (forward only).
* :class:`Rosenbrock`: the L-stable, linearly implicit ROS2 at a fixed step, for gain sets
  too stiff for RK4 (closed-loop poles near −1e7 s⁻¹).  No Newton iteration and no step-size
  control: each step costs the same (one 6×6 Jacobian, one LU, two solves), so a stiff member
  of a batch costs a bounded multiple of an ordinary one instead of minutes.
* :class:`Adaptive`: one of diffrax's adaptive solvers (the implicit Kvaerno5 by default) with
  error control: the accurate, unbounded-cost path, kept for checks and for users.

All are pytrees (``eqx.Module``); under ``eqx.filter_jit`` their Python fields are static.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .terms import scalar_dot


class RK4(eqx.Module):
    """Fixed-step RK4 at h = dt / ``substeps``; ``refine`` > 0: a sample interval in which the
    spool displacement x6 changes sign is integrated again at ``refine × substeps`` steps.

    Why: at x6 = 0 the sign in f of (4) flips; f jumps (2975 ↔ 3440 √Pa at |F_a| = 500 N),
    and so do the memberships and the PDC voltage: the closed-loop field is discontinuous
    there, and RK4 loses its order at each crossing.  On road (25) those 58 crossings in 5 s set the error
    (a paper24-like set at 3 substeps: RMS acceleration 1.2e-6 off scipy; at 6, 12, 24
    substeps throughout 2.2e-7, 1.1e-7, 5.7e-8: first order).  A member takes the repeat only
    where it crossed itself, so its result does not depend on its batch; the repeat is
    computed whenever any member of the batch crossed (``axes``: the names of the vmap axes
    of that batch; ``()``: the member's own decision, a real branch for one run and a select,
    computed every interval, under an unnamed vmap), for the members that crossed only
    (gathered from a batch of 128 or more per device, up to an eighth of it) or for all.
    That is cheap because the crossings of similar gain sets cluster in time: 80 of 5000
    intervals for 256 bench sets.  With
    ``refine_below``, only a count of substeps below it repeats: at finer steps the crossings'
    first-order error is already small (see ``jaxsusp.routes.REFINE_BELOW``), and a batch of
    diverse gain sets, in which some member crosses in almost every interval, paid the repeat
    nearly everywhere.
    """

    substeps: int | jax.Array = 1
    refine: int = eqx.field(static=True, default=0)
    axes: tuple = eqx.field(static=True, default=())
    #: the repeat only while ``substeps`` < this (None: at every count)
    refine_below: int | None = eqx.field(static=True, default=None)
    #: the four stages unrolled (see :func:`rk4_step`): for tiny batches, whose cost is the
    #: kernels launched per step, not the arithmetic
    unroll_stages: bool = eqx.field(static=True, default=False)

    #: Where in a step the road velocity is needed, in half steps (start, middle, end).
    nodes = (0, 1, 2)


class Rosenbrock(eqx.Module):
    """ROS2 (Verwer, Spee, Blom & Hundsdorfer 1999) at h = dt / ``substeps``.

    Second order for *any* matrix in place of the Jacobian (a W-method), so leaving out the
    road's ∂f/∂t costs no order; L-stable with γ = 1 + 1/√2, so a pole at −1e7 s⁻¹ is damped at
    any step instead of limiting it.  The Jacobian is the exact one at each step's start
    (``jax.jacfwd``): a frozen one would freeze the spool whenever the valve saturates.

    L-stable is not accurate: at a step far beyond a fast mode's time constant the run can
    leave the true trajectory (a design of the grid, (ε 0.02, ρ_p 7.4e-4) on iso-C:5@12: peak
    voltage 41.6 V at 8 steps per ms, 4.95 V at 64 and by Kvaerno5; saturation 0.52 % against
    0.08 %).  So each step also gives the embedded first-order solution x + h·k1, and a run
    whose commanded voltage differs between the two by ``voltage_tol``·u_lim or more in any
    step is flagged (:data:`jaxsusp.metrics.FLAG_STIFF_STEP`).  Measured, 8 stiff designs of the
    grid's range (ε 0.02–0.2, ρ_p 1e-7–1e-3) on the 7 train scenarios at 8 steps: that
    estimate was at most 0.47 V (mostly below 0.05 V) on the 35 runs whose peak voltage and
    saturation agreed with 64 steps, and 20 V or more on the 21 whose saturation did not
    (1.3–4× off); u_lim is 2.5 V.
    """

    substeps: int = 8
    #: flag a run once one step's voltage error estimate reaches this × u_lim (None: never)
    voltage_tol: float | None = eqx.field(static=True, default=1.0)

    nodes = (0, 2)


class Adaptive(eqx.Module):
    """A diffrax solver with a PID step-size controller; states saved on the sample grid."""

    method: str = "kvaerno5"  #: kvaerno5 (implicit, stiff) | tsit5 | dopri8 (explicit)
    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 200_000  #: a run that needs more is flagged, never returned as valid


def rk4_step(field, x, h, w0, wm, w1, unroll: bool = False, increment: bool = False):
    """One RK4 step of ``ẋ = field(x, w)`` with step ``h`` [s], given the road velocity at the
    step's start, middle and end [m/s]:

        k_s = field(x + c_s·k_{s−1}, w_s),  c = (0, h/2, h/2, h),
        x⁺ = x + h/6·(k1 + 2k2 + 2k3 + k4).

    ``x`` is an array or a pytree of arrays (the rollout gives the tuple of the 6 state
    components); ``field`` returns the same structure.  The two middle stages run as a loop
    (``fori_loop``, static bounds: differentiable) carrying k and the weighted sum, so that
    XLA materialises each stage's k: unrolled, XLA on a CPU fuses the whole step into each
    component's kernel and recomputes every earlier stage in every later one (the fused code
    grew ~10× and ran 1.6–2× slower; a matrix product per stage, the previous form, cut the
    recomputation by being unfusable, but as a batched dot it cost more than the field).
    ``unroll``: the stages unrolled, for tiny batches, whose cost is the kernels launched per
    step rather than the arithmetic.  First measured on a search generation (24 gain sets on
    the 7 scenarios of ``train``): 1.65 s against 3.08 s; since then the loop is cheaper (the
    first and last stages outside it, below), and unrolling pays only below about 48 members a
    device (``jaxsusp.simulate.UNROLL_STAGES_BELOW``, with the measurements): at 112 and more
    the loop ran 1.2–2.7× faster, as it did at 1024 sets on one road.
    The arithmetic is the textbook expression's, term by term, in its order.
    ``increment``: return x⁺ − x = h/6·(k1 + 2k2 + 2k3 + k4) instead of x⁺ (for a caller that
    adds it to a compensated sum, :func:`compensated_add`).
    """
    tm = jax.tree_util.tree_map
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(x))
    c = jnp.array([0.0, 0.5 * h, 0.5 * h, h], dtype)
    weight = jnp.array([1.0, 2.0, 2.0, 1.0], dtype)
    w = jnp.stack([jnp.asarray(w0, dtype), jnp.asarray(wm, dtype), jnp.asarray(wm, dtype),
                   jnp.asarray(w1, dtype)])

    def stage(s, carry):
        k, total = carry  # k_{s−1}, Σ weights·k so far
        k = field(tm(lambda y, q: y + c[s] * q, x, k), w[s])
        return k, tm(lambda t, q: t + weight[s] * q, total, k)

    # The first and last stages outside the loop: a loop from zeros had each step copy a
    # broadcast zero into its 12 carried arrays, and each pass through the loop copies its
    # carried k (the next k reads them all); the middle two stages in the loop keep the stages
    # apart (measured, 4096 paper24-like sets, road (25): 2426–2468 against 2109–2150
    # design-sims/s, metrics within 5.5e-16 relative: the rounding of another fusion)
    k1 = field(x, w[0])  # x + 0·k is x, and 0 + 1·k1 is k1
    k3, total = jax.lax.fori_loop(1, 3, stage, (k1, k1), unroll=unroll)
    _, total = stage(3, (k3, total))
    if increment:
        return tm(lambda t: (h / 6.0) * t, total)
    return tm(lambda y, t: y + (h / 6.0) * t, x, total)


def compensated_add(x, c, dx):
    """(x + dx, its rounding error) by Kahan's compensated summation, for pytrees ``x`` (the
    running sum), ``c`` (the error carried so far, subtracted from the next increment) and
    ``dx``: ``x`` then drifts by O(ε) over a run instead of O(√n·ε) for n steps.

    Why: in float32 a state advanced by ~15 000 small increments (5 s at 3 substeps per ms)
    loses their low bits at each addition; the slow positions (z_s) drift most.  Measured, 256
    paper24-like sets, float32 against float64, 5 s: RMS z_s 1.1e-6 off on road (25) and
    7.9e-6 on a bump, the other RMS metrics ≤ 7.5e-7, before this.  XLA does not reassociate
    floating-point arithmetic (no fast-math), so ``(s − x) − y`` is not simplified to 0.
    """
    tm = jax.tree_util.tree_map
    y = tm(lambda d, e: d - e, dx, c)
    s = tm(lambda a, b: a + b, x, y)
    return s, tm(lambda a, b, d: (a - b) - d, s, x, y)


#: γ of ROS2: 1 + 1/√2 makes the method L-stable.
ROS2_GAMMA = 1.0 + 0.5**0.5


class LowRankJacobian(eqx.Module):
    """The Jacobian as J(x) = A + Σ_r e_r·d_r(x)ᵀ: a constant matrix ``A`` [6×6] and state-
    dependent ``rows`` only (this plant: the f·x6 term in row 5 and the valve voltage in
    row 6).  Then I − γhJ = M − U·Vᵀ with M = I − γhA inverted once per run, U = γh·[e_r]
    and Vᵀ = [d_r]ᵀ from one vector-Jacobian product per row, and the ROS2 solves are
    Woodbury's with a 2×2 system per step, instead of a batched 6×6 LU (measured on 256
    vmapped members, one CPU core: ROS2 at 4 steps per ms cost 14× RK4 at 3 steps with the
    LU's LAPACK calls, 1.9× with this solve, the same states to 1e-15).
    """

    A: jax.Array
    Minv: jax.Array  #: (I − γhA)⁻¹
    Z: jax.Array  #: Minv·U, (6, len(rows))
    rows: tuple = eqx.field(static=True)

    @staticmethod
    def build(A, h, rows) -> "LowRankJacobian":
        n = A.shape[0]
        Minv = jnp.linalg.inv(jnp.eye(n, dtype=A.dtype) - (ROS2_GAMMA * h) * A)
        U = (ROS2_GAMMA * h) * jnp.eye(n, dtype=A.dtype)[:, list(rows)]
        return LowRankJacobian(A, Minv, Minv @ U, tuple(rows))


def ros2_step(field, x, h, w0, w1, jac: LowRankJacobian | None = None, embedded: bool = False):
    """One ROS2 step of ``ẋ = field(x, w)`` with step ``h`` [s], road velocity ``w0``/``w1``
    at the step's start/end [m/s]:

        (I − γhJ) k1 = f(x, w0),   (I − γhJ) k2 = f(x + h k1, w1) − 2 k1,
        x⁺ = x + h (3/2 k1 + 1/2 k2),           J = ∂f/∂x at (x, w0).

    ``jac`` (:class:`LowRankJacobian`): solve by its structure, on the state as the tuple of
    its 6 components (an array ``(6,)`` is split into one), returning a tuple; None: a dense
    6×6 LU on the array ``x`` ``(6,)``, returning an array.  ``embedded``: return
    (x⁺, x + h k1), the step and its embedded first-order solution (an error estimate).
    """
    if jac is None:
        n = x.shape[0]
        f0, jvp = jax.linearize(lambda y: field(y, w0), x)
        J = jax.vmap(jvp, out_axes=1)(jnp.eye(n, dtype=x.dtype))
        lu = jax.scipy.linalg.lu_factor(jnp.eye(n, dtype=x.dtype) - (ROS2_GAMMA * h) * J)
        k1 = jax.scipy.linalg.lu_solve(lu, f0)
        k2 = jax.scipy.linalg.lu_solve(lu, field(x + h * k1, w1) - 2.0 * k1)
        x1 = x + h * (1.5 * k1 + 0.5 * k2)
        return (x1, x + h * k1) if embedded else x1
    # Every product below is a sum of scalar products over the components, not a matrix
    # product: under jax.vmap a matrix product is a batched dot, a kernel of its own that
    # fuses with nothing (see jaxsusp.dynamics._affine).  Measured, the stiff grid designs of
    # a 40 × 40 grid on the 7 train scenarios (second and third calls): 192 of them (padded
    # to 256) in 2.9 s against 5.6–5.8 s with matrix products, 128 in 1.74–1.84 against
    # 2.59–2.72 s, 16 in 0.55 against 0.81 s.
    x = tuple(x)  # an array (6,) iterates into its components
    n, rows = len(x), jac.rows

    def f(y, w):
        return tuple(field(y, w))

    f0, vjp = jax.vjp(lambda y: f(y, w0), x)
    # d_rᵀ = ∂f_r/∂x − A_r: one vector-Jacobian product per nonlinear row
    Vt = [tuple(g - jac.A[r, j] for j, g in enumerate(vjp(tuple(
        jnp.ones_like(v) if i == r else jnp.zeros_like(v) for i, v in enumerate(f0)))[0]))
        for r in rows]
    C = [[(1.0 if a == b else 0.0) - scalar_dot(Vt[a], [jac.Z[j, b] for j in range(n)]) for b in range(len(rows))]
         for a in range(len(rows))]  # the capacitance I − Vᵀ·Minv·U, (k, k)

    def solve(r):
        y = [scalar_dot([jac.Minv[i, j] for j in range(n)], r) for i in range(n)]
        s = _solve_small(C, [scalar_dot(v, y) for v in Vt])
        return [y[i] + scalar_dot([jac.Z[i, b] for b in range(len(rows))], s) for i in range(n)]

    k1 = solve(f0)
    first = tuple(x[i] + h * k1[i] for i in range(n))  # the embedded first-order solution
    f1 = f(first, w1)
    k2 = solve([f1[i] - 2.0 * k1[i] for i in range(n)])
    x1 = tuple(x[i] + h * (1.5 * k1[i] + 0.5 * k2[i]) for i in range(n))
    return (x1, first) if embedded else x1


def _solve_small(C, b):
    """C⁻¹ b for the k×k capacitance matrix (nested lists of scalars, ``b`` a list of k); k = 2
    in closed form (a batched LAPACK call per stage would cost more than the whole step)."""
    if len(b) == 2:
        det = C[0][0] * C[1][1] - C[0][1] * C[1][0]
        return [(C[1][1] * b[0] - C[0][1] * b[1]) / det, (C[0][0] * b[1] - C[1][0] * b[0]) / det]
    sol = jnp.linalg.solve(jnp.stack([jnp.stack(row) for row in C]), jnp.stack(b))
    return [sol[i] for i in range(len(b))]


def diffrax_solver(method: str):
    """The diffrax solver class of ``method`` (diffrax is imported only when needed)."""
    import diffrax

    solvers = {"kvaerno5": diffrax.Kvaerno5, "tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}
    if method not in solvers:
        from .errors import InputError

        raise InputError(f"unknown adaptive method {method!r}: use {', '.join(solvers)}")
    return solvers[method]()
