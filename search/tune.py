"""Gradient-based gain tuning that stays certified (issue 6, SPEC §5).

Method: projected Adam in the LMI variables.  The certified set of (19), (23) is convex in
(Q, Y1, Y2, μ, γ²) at fixed (ε, ρ_p), not in K (K-space backtracking stalls, SPEC §5), so
Adam moves (Q, Y), the loss sees K_i = Y_i Q⁻¹, and each step is projected back onto the set
(cvxpy: min weighted ‖(Q, Y) − target‖² s.t. (19), (23), Q ≻ 0, γ² ≤ budget², weighted by
Adam's preconditioner so that the projected step stays a descent direction).  A step is kept
only if the projection's certificate passes :func:`jaxsusp.verify.verify_certificate`
(Clarabel, then SCS at tight tolerance; never a solver status), the gains pass
:func:`jaxsusp.synthesis.certify` within the budget, :func:`jaxsusp.stepsize.substeps_for`
can integrate them, and the training loss did not rise (else it is retracted and the same
direction retried at half length).  No certified point after ``max_halvings``: step skipped.

Coordinates: s = sqrt(diag Q₀) [state units] at the start certificate, Q̂ = Q/(s sᵀ) (unit
diagonal), Ŷ = Y/(c_y·s), c_y = rms(Y₀/s); K = c_y·Ŷ Q̂⁻¹/s.  The projection SDP is posed in
x = diag(s)·x̃ too: in the synthesis' default scaling its weighted objective spanned ~1e9 and
Clarabel's "optimal" projections moved a feasible point by 0.1 (in Q̂ units); here by 1e-5.

Loss (one vmapped call over the training roads, averaged): RMS sprung acceleration [m/s²]
+ w_sat·mean(relu(|u| − u_thr)/u_lim)² + w_force·mean(relu(|F_a| − F_thr)/800 N)²
+ w_defl·mean(relu(|x1| − d_thr)/rattle)², thresholds at (1 − margin) × each limit.  The
rollout is a scan of ``jax.checkpoint``-ed blocks of ~sqrt(n) samples: reverse-mode memory
grows like sqrt(n) (XLA temp 0.44 MB at 5 s, 1.0 MB at 20 s; 38 and 151 MB without).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxsusp.controllers import FuzzyPDC
from jaxsusp.dynamics import observe, step, system
from jaxsusp.errors import InputError
from jaxsusp.metrics import DEFAULT_DT, check_horizon
from jaxsusp.params import PlantParams, plant_params
from jaxsusp.roads import Road, iso8608_road, paper_road, stack_roads
from jaxsusp.stepsize import substeps_for
from jaxsusp.synthesis import LMIProblem, certify, check_eps_rho, lmi23_expr
from jaxsusp.verify import verify_certificate

#: Training set: road (25) and two class-B roads at 20 m/s (class C at 20 m/s drives paper24
#: itself to 60 V and 986 N, far outside the T-S region, so it cannot be a training target).
DEFAULT_TRAIN_ROADS = "paper,iso-B:1,iso-B:2"
DEFAULT_SPEED = 20.0  #: ISO road vehicle speed [m/s]
#: A γ² cap standing for "no budget" (γ ≤ 1000); keeps the SDP bounded.
_G_UNBOUNDED = 1e6


@dataclass(frozen=True)
class Weights:
    """Penalty weights and limits of the loss (dimensionless weights; SI limits)."""

    sat: float = 1000.0  #: on (|u| beyond the voltage threshold / u_lim)²
    force: float = 1000.0  #: on (|F_a| beyond the force threshold / F_region)²
    defl: float = 100.0  #: on (|x1| beyond the deflection threshold / rattle)²
    rattle: float = 0.05  #: suspension travel limit [m]
    margin: float = 0.05  #: penalties start at (1 − margin) × each limit


@dataclass(frozen=True)
class TuneConfig:
    eps: float
    rho: float
    steps: int = 60
    lr: float = 0.03  #: peak Adam step in normalised (Q̂, Ŷ) units
    gamma_budget: float | None = None  #: γ ≤ this; None: unbounded
    roads: str = DEFAULT_TRAIN_ROADS
    duration: float = 5.0  #: training horizon [s]
    dt: float = DEFAULT_DT  #: sample interval [s]
    weights: Weights = field(default_factory=Weights)
    clip: float = 1.0  #: global-norm gradient clipping
    max_halvings: int = 3
    min_trust: float = 1e-3  #: stop once retractions shrank the step below this fraction


# ---------------------------------------------------------------------------------------------
# Roads


def parse_roads(spec: str, speed: float = DEFAULT_SPEED) -> list[tuple[str, Road]]:
    """``"paper,iso-B:1,iso-C:3@10"`` → [(label, Road)]: ``iso-X[:seed][@speed m/s]``."""
    out = []
    for item in (s.strip() for s in str(spec).split(",")):
        if item == "paper":
            out.append((item, paper_road()))
        elif item:
            head, _, v = item.partition("@")
            name, _, seed = head.partition(":")
            if not (name.lower().startswith("iso-") and len(name) == 5):
                raise InputError(f"unknown road {item!r}: use paper or iso-A..iso-H[:seed][@speed]")
            try:
                sd, sp = int(seed or 0), float(v or speed)
            except ValueError:
                raise InputError(f"bad road seed or speed in {item!r}") from None
            label = f"iso-{name[-1].upper()}:{sd}" + (f"@{sp:g}" if sp != DEFAULT_SPEED else "")
            out.append((label, iso8608_road(name[-1], speed=sp, seed=sd)))
    if not out:
        raise InputError("the road set is empty")
    return out


# ---------------------------------------------------------------------------------------------
# Coordinates: K = c_y·Ŷ Q̂⁻¹ / s


@dataclass(frozen=True)
class Coords:
    """Normalisation of the LMI variables; ``s`` (6,) [state units], ``c_y`` [V·state units]."""

    s: np.ndarray
    c_y: float

    @staticmethod
    def at(Q: np.ndarray, Y: np.ndarray) -> "Coords":
        s = np.sqrt(np.diag(Q))
        return Coords(s, float(np.sqrt(np.mean((Y / s[None, :]) ** 2))))

    def normalise(self, Q: np.ndarray, Y: np.ndarray) -> dict:
        """Original-coordinate (Q (6,6), Y (2,6)) → optimiser params {"Q", "Y"}."""
        return {"Q": jnp.asarray(Q / np.outer(self.s, self.s)),
                "Y": jnp.asarray(Y / (self.c_y * self.s[None, :]))}

    def gains(self, X: dict):
        """Gains K (2, 6) [V per SI state unit] from params (jnp, differentiable)."""
        return _gains(X, jnp.asarray(self.s), self.c_y)


def _gains(X, s, c_y):
    """K = c_y·Ŷ Q̂⁻¹ / s, Q̂ symmetrised (the gradient w.r.t. Q̂ is then symmetric)."""
    return c_y * jnp.linalg.solve(0.5 * (X["Q"] + X["Q"].T), X["Y"].T).T / s[None, :]


# ---------------------------------------------------------------------------------------------
# Differentiable loss


def _chunk(n: int) -> int:
    """The divisor of n closest to sqrt(n): chunk length of the checkpointed scan."""
    divs = [d for d in range(1, int(math.isqrt(n)) + 1) if n % d == 0]
    cands = divs + [n // d for d in divs]
    return min(cands, key=lambda d: abs(d - math.sqrt(n)))


def rollout_terms(p: PlantParams, K, road: Road, dt: float, n_steps: int, substeps: int,
                  w: Weights, chunk: int):
    """Mean-square terms over the n samples t_k = k·dt: (4,) = [a², sat², force², defl²].

    Same RK4 and observation as :func:`jaxsusp.simulate.run_fixed_step` (built from the same
    :mod:`jaxsusp.dynamics` functions), but as a scan of checkpointed ``chunk``-sample blocks
    so that the backward pass stores ~n/chunk states plus one chunk.  a² in (m/s²)², the
    penalties dimensionless.
    """
    sys_, ctrl, h = system(p), FuzzyPDC(K), dt / substeps
    u_thr = (1.0 - w.margin) * p.ulim
    f_thr = (1.0 - w.margin) * p.force_region
    d_thr = (1.0 - w.margin) * w.rattle

    def interval(carry, k):
        x, acc = carry
        t0 = k * dt
        x = jax.lax.fori_loop(0, substeps, lambda j, x: step(sys_, ctrl, road, x, t0 + j * h, h), x)
        o = observe(sys_, ctrl, road, x, t0 + dt)
        terms = jnp.stack([
            o.accel**2,
            (jax.nn.relu(jnp.abs(o.voltage) - u_thr) / p.ulim) ** 2,
            (jax.nn.relu(jnp.abs(o.force) - f_thr) / p.force_region) ** 2,
            (jax.nn.relu(jnp.abs(o.deflection) - d_thr) / w.rattle) ** 2,
        ])
        return (x, acc + terms), None

    @jax.checkpoint
    def block(carry, c):
        return jax.lax.scan(interval, carry, c * chunk + jnp.arange(chunk))[0], None

    (_, acc), _ = jax.lax.scan(block, (jnp.zeros(6), jnp.zeros(4)), jnp.arange(n_steps // chunk))
    return acc / n_steps


def _loss(X, coords_s, c_y, p, roads, dt, n_steps, substeps, w: Weights, chunk):
    K = _gains(X, coords_s, c_y)
    terms = jax.vmap(lambda r: rollout_terms(p, K, r, dt, n_steps, substeps, w, chunk))(roads)
    rms = jnp.sqrt(terms[:, 0] + 1e-18)  # the floor keeps d sqrt finite at a = 0
    per_road = rms + w.sat * terms[:, 1] + w.force * terms[:, 2] + w.defl * terms[:, 3]
    return jnp.mean(per_road), rms


_value_and_grad = jax.jit(jax.value_and_grad(_loss, has_aux=True),
                          static_argnames=("dt", "n_steps", "substeps", "w", "chunk"))


class Objective:
    """The training loss over a stacked road set; value_and_grad w.r.t. the params."""

    def __init__(self, p: PlantParams, roads: Road, coords: Coords, duration: float, dt: float,
                 w: Weights, chunk: int | None = None):
        self.p, self.roads, self.coords, self.dt, self.w = p, roads, coords, float(dt), w
        self.n = check_horizon(duration, dt)
        self.chunk = _chunk(self.n) if chunk is None else int(chunk)
        if self.n % self.chunk:
            raise InputError(f"chunk {self.chunk} must divide the {self.n} samples")

    def _args(self, substeps):
        return dict(coords_s=jnp.asarray(self.coords.s), c_y=self.coords.c_y, p=self.p,
                    roads=self.roads, dt=self.dt, n_steps=self.n, substeps=int(substeps),
                    w=self.w, chunk=self.chunk)

    def value_and_grad(self, X, substeps):
        """((loss, rms per road (R,)), grads like X)."""
        return _value_and_grad(X, **self._args(substeps))


# ---------------------------------------------------------------------------------------------
# Projection onto the LMI set


class Projector:
    """min ‖Q̂ − Q̂ₜ‖² + ‖Ŷ − Ŷₜ‖² over (19), (23), Q ≻ 0, γ² ≤ cap; compiled once per plant.

    A projection lands ON the boundary of the set, where the synthesis' strictness margins
    (η = 1e-7, (23) tightened by 1e-6) leave Clarabel's rounding visible: at paper24 it
    returned "optimal" points whose (19) margin was +1.6e-8, which the verification rightly
    rejects.  So the projection is posed strictly inside: Φ ⪯ −η_p·blkdiag(W, I), Q ⪰ η_p·W
    and (23) tightened by ``TIGHTEN_PROJ``; with η_p = 1e-3 every trial projection verified.
    """

    ETA_PROJ = 1e-3
    TIGHTEN_PROJ = 1e-4

    def __init__(self, p: PlantParams | None = None, scaling=None):
        self.P = P = LMIProblem(p, scaling)
        self.Wq, self.Wy = cp.Parameter((6, 6), nonneg=True), cp.Parameter((2, 6), nonneg=True)
        self.Qt, self.Yt = cp.Parameter((6, 6)), cp.Parameter((2, 6))
        self.c = cp.Parameter(nonneg=True)  # (u_lim/ε)²/ρ_p, tightened
        Y = cp.vstack(P.Y)
        obj = (cp.sum_squares(cp.multiply(self.Wq, P.Q) - self.Qt)
               + cp.sum_squares(cp.multiply(self.Wy, Y) - self.Yt))
        Wb = np.block([[P.Wt, np.zeros((6, 3))], [np.zeros((3, 6)), np.eye(3)]])
        cons = [P.Q >> self.ETA_PROJ * P.Wt, P.g <= P.par.g_cap]
        cons += [F << -self.ETA_PROJ * Wb for F in P.phi]
        cons += [lmi23_expr(P.Q, Yi, self.c) >> 0 for Yi in P.Y]
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.solves = 0

    def __call__(self, X: dict, coords: Coords, eps: float, rho: float,
                 gamma_budget: float | None, metric: dict | None = None):
        """Verified (Q (6,6), Y (2,6), μ, γ) in original coordinates nearest X, or None.

        ``metric`` (like X, positive) weights the squared distance entry by entry: Adam's
        preconditioner, so that the projected step stays a descent direction.
        """
        P = self.P
        T = P.sc.T  # the synthesis' diagonal scaling x = T·x̃
        P.par.set(eps, rho, P.data.ulim)
        self.c.value = (P.data.ulim / eps) ** 2 / rho * (1.0 - self.TIGHTEN_PROJ)
        P.par.g_cap.value = _G_UNBOUNDED if gamma_budget is None else float(gamma_budget) ** 2
        # Q̂ = Q̃·T Tᵀ/(s sᵀ), Ŷ = Ỹ·T/(c_y s): weights on the solver's scaled variables.
        mq, my = ((np.ones((6, 6)), np.ones((2, 6))) if metric is None else
                  (np.sqrt(np.asarray(metric["Q"])), np.sqrt(np.asarray(metric["Y"]))))
        mq = 0.5 * (mq + mq.T)
        self.Wq.value = mq * np.outer(T, T) / np.outer(coords.s, coords.s)
        self.Wy.value = my * T[None, :] / (coords.c_y * coords.s[None, :])
        Qt = np.asarray(X["Q"])
        self.Qt.value, self.Yt.value = mq * 0.5 * (Qt + Qt.T), my * np.asarray(X["Y"])
        d = P.data
        for solver, opts in (("CLARABEL", {}),
                             ("SCS", {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 20000})):
            self.solves += 1
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    self.problem.solve(solver=solver, **opts)
            except cp.error.SolverError:
                continue
            if self.problem.status in ("optimal", "optimal_inaccurate") and P.Q.value is not None:
                cert = P.certificate()
                if verify_certificate(d.A, d.B1, d.B2, d.C, d.ulim, *cert, eps, rho,
                                      check_hinf=False).ok:
                    return cert
        return None


_PROJECTORS: dict = {}


def projector_for(p: PlantParams, scaling=None) -> Projector:
    key = (repr(p), None if scaling is None else tuple(np.round(np.log(scaling), 6)))
    if key not in _PROJECTORS:
        _PROJECTORS[key] = Projector(p, scaling)
    return _PROJECTORS[key]


# ---------------------------------------------------------------------------------------------
# Acceptance and the loop


def _metric(state) -> dict:
    """Adam's diagonal preconditioner sqrt(ν̂) + ε, normalised to mean 1 (like the params)."""
    adam = state[2][0]
    nu_hat = jax.tree_util.tree_map(lambda v: v / (1.0 - 0.999 ** adam.count), adam.nu)
    pre = jax.tree_util.tree_map(lambda v: np.sqrt(np.asarray(v)) + 1e-8, nu_hat)
    mean = np.mean(np.concatenate([np.ravel(v) for v in pre.values()]))
    return {k: v / mean for k, v in pre.items()}


def accept(K: np.ndarray, p: PlantParams, eps: float, rho: float, gamma_budget: float | None,
           dt: float):
    """(ok, γ, substeps): certified by synthesis.certify within the budget and integrable."""
    K = np.asarray(K, float)
    if not np.all(np.isfinite(K)):
        return False, None, -1
    sub = int(substeps_for(p, K[None], dt)[0])
    if sub <= 0:
        return False, None, sub
    r = certify(K[0], K[1], eps, rho, p=p)
    ok = bool(r.feasible) and (gamma_budget is None or r.gamma <= gamma_budget * (1 + 1e-9))
    return ok, r.gamma if r.feasible else None, sub


class _Point(NamedTuple):
    """An accepted iterate: params, gains (2, 6), certified γ, RK4 substeps."""

    X: dict
    K: np.ndarray
    gamma: float
    sub: int


@dataclass
class TuneResult:
    """Outcome of :func:`tune`.  ``K`` is the best certified iterate (lowest training loss)."""

    certified: bool
    K: np.ndarray | None
    gamma: float | None
    K0: np.ndarray
    gamma0: float | None
    reason: str = ""
    history: list = field(default_factory=list)  #: per step: dict(step, loss, rms, gamma, ...)
    accepted: int = 0  #: steps certified and kept
    rejected: int = 0  #: steps that found no certified point (after halvings)
    retracted: int = 0  #: certified steps undone because the loss rose
    steps_run: int = 0  #: steps taken (fewer than asked when converged)
    best_loss: float = float("nan")
    start_loss: float = float("nan")
    grad_time: float = 0.0  #: mean seconds per value_and_grad (after the first, compiling one)
    step_time: float = 0.0  #: mean wall seconds per tuning step (gradient + projection + certify)
    road_labels: list = field(default_factory=list)


def tune(K0, cfg: TuneConfig, p: PlantParams | None = None, on_step=None,
         project=None) -> TuneResult:
    """Projected Adam from gains ``K0`` (2, 6); see the module docstring.

    ``on_step(k, info)`` is called after every step (a progress bar); ``project`` replaces the
    projection (tests: a no-op projection must still never let an uncertified step in).
    """
    p = plant_params() if p is None else p
    eps, rho = check_eps_rho(cfg.eps, cfg.rho)
    budget = cfg.gamma_budget
    if budget is not None and not (np.isfinite(budget) and budget > 0):
        raise InputError(f"gamma budget must be a positive number, got {budget}")
    if not (isinstance(cfg.steps, int) and cfg.steps >= 0):
        raise InputError(f"steps must be an integer >= 0, got {cfg.steps}")
    K0 = np.asarray(K0, float).reshape(2, 6)
    labels, road_list = zip(*parse_roads(cfg.roads))
    roads = stack_roads(list(road_list))

    r0 = certify(K0[0], K0[1], eps, rho, p=p)
    res = TuneResult(False, None, None, K0, r0.gamma if r0.feasible else None,
                     road_labels=list(labels))
    if not r0.feasible:
        res.reason = f"start gains not certified at eps={eps:g}, rho={rho:g} ({r0.status})"
        return res
    coords = Coords.at(r0.Q, r0.Y)
    X = coords.normalise(r0.Q, r0.Y)
    project = projector_for(p, coords.s) if project is None else project
    gamma = r0.gamma
    if budget is not None and gamma > budget:  # move the start into the budget first
        cert = project(X, coords, eps, rho, budget)
        X = coords.normalise(cert[0], cert[1]) if cert else None
        ok, gamma, _ = (accept(np.asarray(coords.gains(X)), p, eps, rho, budget, cfg.dt)
                        if cert else (False, None, 0))
        if not ok:
            res.reason = (f"start gains certify with gamma {r0.gamma:.4g} > budget {budget:g}"
                          " and no certified point within the budget was found near them")
            return res
    K = np.asarray(coords.gains(X))
    sub = int(substeps_for(p, K[None], cfg.dt)[0])
    if sub <= 0:
        res.reason = "start gains too stiff or unstable for the fixed-step path"
        return res

    obj = Objective(p, roads, coords, cfg.duration, cfg.dt, cfg.weights)
    sched = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps, 1), alpha=0.1)
    opt = optax.chain(optax.zero_nans(), optax.clip_by_global_norm(cfg.clip), optax.adam(sched))
    cur = _Point(X, K, gamma, sub)
    state, last, trust, moved = opt.init(X), None, 1.0, True
    g_times, s_times = [], []
    for k in range(cfg.steps + 1):  # the last pass only evaluates the final point
        t0 = time.perf_counter()
        if moved:
            (loss, rms), g = obj.value_and_grad(cur.X, cur.sub)
            loss, rms = float(loss), np.asarray(rms).tolist()
            g_times.append(time.perf_counter() - t0)
        else:  # the last step found no certified point: same point, same gradient
            _, loss, rms, g, _ = last
        info = dict(step=k, loss=loss, rms=rms, gamma=cur.gamma, substeps=cur.sub,
                    K=cur.K.tolist(), certified=None, retracted=False, halvings=0)
        # Monotone descent: a certified step that raised the loss is retracted, and the same
        # Adam direction retried shorter (without this, projected Adam drifted up the loss
        # along the boundary of the set in late steps).
        if last is not None and not loss <= last[1]:
            info.update(retracted=True, tried_loss=loss)
            cur, loss, rms, g, state = last
            info.update(loss=loss, rms=rms, gamma=cur.gamma, substeps=cur.sub, K=cur.K.tolist())
            trust *= 0.5
            res.retracted += 1
        elif moved and k > 0:
            trust = min(1.0, 2.0 * trust)
        last = (cur, loss, rms, g, state)
        if k == 0:
            res.start_loss = loss
        done = k == cfg.steps or trust < cfg.min_trust  # converged: steps no longer help
        if not done:
            updates, new_state = opt.update(g, state, cur.X)
            scale = trust
            for h in range(cfg.max_halvings + 1):
                Xt = jax.tree_util.tree_map(lambda x, u: x + scale * u, cur.X, updates)
                cert = project(Xt, coords, eps, rho, budget, _metric(new_state))
                ok = cert is not None
                if ok:
                    Xn = coords.normalise(cert[0], cert[1])
                    Kn = np.asarray(coords.gains(Xn))
                    ok, gn, sn = accept(Kn, p, eps, rho, budget, cfg.dt)
                if ok:
                    cur, state = _Point(Xn, Kn, gn, sn), new_state
                    break
                scale *= 0.5
            trust = trust if ok else scale  # start the next try where this one gave up
            moved = ok
            info.update(certified=ok, halvings=h)
            res.rejected += not ok
        res.history.append(info)
        s_times.append(time.perf_counter() - t0)
        if on_step is not None:
            on_step(k, info)
        if done:
            break
    res.steps_run = k
    best = (last[1], last[0].K, last[0].gamma)  # monotone: the last kept point is the best
    res.accepted = k - res.rejected - res.retracted
    res.best_loss, res.K, res.gamma = best
    # Second opinion on the answer, independent of the loop's bookkeeping.
    ok, g_final, _ = accept(res.K, p, eps, rho, budget, cfg.dt)
    res.certified, res.gamma = ok, g_final
    if not ok:
        res.reason, res.K = "final gains failed certification", None
    res.grad_time = float(np.mean(g_times[1:])) if len(g_times) > 1 else float(g_times[0])
    res.step_time = float(np.mean(s_times[1:-1])) if len(s_times) > 2 else float(s_times[0])
    return res
