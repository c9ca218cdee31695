"""Gradient-based gain tuning that stays certified: projected Adam in the LMI variables.

The certified set of (19), (23) is convex in (Q, Y1, Y2, μ, γ²) at fixed (ε, ρ_p), not in K
(backtracking gradient steps in K until ``certify`` passes stalled after a 3 % gain), so Adam
moves (Q̂, Ŷ) (:mod:`jaxsusp.tune_loss`), the loss sees K_i = Y_i Q⁻¹, and each step is
projected back onto the set (:mod:`jaxsusp.projection`: min weighted ‖(Q, Y) − target‖² s.t.
(19), (23), Q ≻ 0, γ² ≤ budget², weighted by Adam's preconditioner so that the projected step
stays a descent direction).  A step is kept only if

* the projection's certificate passes the independent verification,
* the gains pass :func:`jaxsusp.synthesis.certify` within the budget,
* :func:`jaxsusp.stepsize.substeps_for` can integrate them,
* the operating envelope (:mod:`jaxsusp.envelope`, :attr:`TuneConfig.envelope`), simulated
  exactly, breaks no constraint on a training scenario where the current point meets it and
  worsens none that it fails (the loss's penalties are smooth stand-ins: they steer, this
  decides), and
* the training loss did not rise (else it is retracted and the same direction retried at
  half length: without this, projected Adam drifted up the loss along the boundary of the set
  in late steps).

No certified point after ``max_halvings``: the step is skipped.  This module is a client of
the two engines: the rollout (through the loss) and the LMI engine (projection, certify).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import numpy as np
import optax

from .config import require_x64
from .envelope import Envelope, envelope_margins
from .errors import InputError
from .metrics import DEFAULT_DT
from .params import PlantParams, plant_params, stack_params
from .scenarios import ScenarioSet, load_scenarios, scenario
from .simulate import batch_substeps
from .lmi import GAMMA_MARGIN
from .synthesis import certify, check_eps_rho
from .tune_loss import OBJECTIVES, Coords, Objective, Weights

#: Default training roads (nominal plant, 5 s): road (25) and two class-B roads at 20 m/s.
#: (Class C at 20 m/s drives paper24 itself to 60 V and 986 N, far outside the T-S region.)
DEFAULT_TRAIN_ROADS = "paper,iso-B:1,iso-B:2"


def roads_scenarios(spec: str, duration: float = 5.0, p: PlantParams | None = None) -> ScenarioSet:
    """A scenario set from comma-separated roads in the road grammar, all on one plant."""
    items = [s.strip() for s in str(spec).split(",") if s.strip()]
    if not items:
        raise InputError("the road set is empty")
    over = {} if p is None else {k: float(getattr(p, k)) for k in p.names
                                 if float(getattr(p, k)) != float(getattr(PlantParams(), k))}
    return ScenarioSet("roads", tuple(scenario(r, duration, plant=over) for r in items))


@dataclass(frozen=True)
class TuneConfig:
    eps: float
    rho: float
    steps: int = 60
    lr: float = 0.03  #: peak Adam step in normalised (Q̂, Ŷ) units
    gamma_budget: float | None = None  #: γ ≤ this; None: unbounded
    scenarios: ScenarioSet | str | None = None  #: a set, a preset/file name; None: roads below
    roads: str = DEFAULT_TRAIN_ROADS  #: used when ``scenarios`` is None
    duration: float = 5.0  #: horizon of ``roads`` [s]
    objective: str = "wk"  #: ride objective: wk (ISO 2631-1 W_k RMS) | rms
    dt: float = DEFAULT_DT  #: sample interval [s]
    weights: Weights = field(default_factory=Weights)
    clip: float = 1.0  #: global-norm gradient clipping
    max_halvings: int = 3
    min_trust: float = 1e-3  #: stop once retractions shrank the step below this fraction
    #: hard constraints on every kept step (None: the penalties alone).  From the search's best
    #: on ``train``, the penalties alone took W_k 0.545 -> 0.462 in 16 steps but lifted the
    #: light car's tyre and saturated 1.9 % of the time on iso-C:5@12; with the envelope held,
    #: 0.545 -> 0.522 in 6, every training and validation scenario still inside it.
    envelope: Envelope | None = field(default_factory=Envelope)

    def scenario_set(self, p: PlantParams | None = None) -> ScenarioSet:
        if isinstance(self.scenarios, ScenarioSet):
            return self.scenarios
        if self.scenarios is not None:
            return load_scenarios(self.scenarios)
        return roads_scenarios(self.roads, self.duration, p)


class Point(NamedTuple):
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
    envelope_refused: int = 0  #: certified candidates refused because they broke the envelope
    steps_run: int = 0  #: steps taken (fewer than asked when converged)
    best_loss: float = float("nan")
    start_loss: float = float("nan")
    grad_time: float = 0.0  #: mean seconds per value_and_grad (after the first, compiling one)
    step_time: float = 0.0  #: mean wall seconds per tuning step (gradient + projection + certify)
    road_labels: list = field(default_factory=list)  #: the training scenarios' names
    certificate: object = None  #: certify's answer on ``K`` (the final check), when posed


def accept(K: np.ndarray, p: PlantParams, eps: float, rho: float, gamma_budget: float | None,
           dt: float, plants: PlantParams | None = None):
    """(ok, γ, substeps): certified by :func:`certify` within the budget, and integrable by
    RK4 on every plant of ``plants`` (a stack; default: ``p``)."""
    ok, r, sub = _accept(K, p, eps, rho, gamma_budget, dt, plants)
    return ok, r.gamma if r is not None and r.feasible else None, sub


def _accept(K, p, eps, rho, gamma_budget, dt, plants=None):
    """:func:`accept` with the certificate itself (None when it was not posed) for γ."""
    K = np.asarray(K, float)
    if not np.all(np.isfinite(K)):
        return False, None, -1
    stack = stack_params([p]) if plants is None else plants
    sub = int(batch_substeps(stack, K[None], dt, plant_batched=True)[0])
    if sub <= 0:
        return False, None, sub
    r = certify(K[0], K[1], eps, rho, p=p)
    # certify reports γ with its deliberate margin (1 + GAMMA_MARGIN): a point the projection
    # placed on the budget is within it.
    ok = bool(r.feasible) and (gamma_budget is None
                               or r.gamma <= gamma_budget * (1 + GAMMA_MARGIN) * (1 + 1e-9))
    return ok, r, sub


class EnvelopeGuard:
    """The envelope's margins g (C, S) of gains K (2, 6) on the training set, simulated
    exactly (the search's own test), and the rule a step must keep."""

    def __init__(self, sset: ScenarioSet, eps: float, dt: float, envelope: Envelope):
        self.sset, self.eps, self.dt, self.envelope = sset, float(eps), float(dt), envelope

    def margins(self, K: np.ndarray) -> np.ndarray:
        from .scenarios import simulate_scenarios

        m = simulate_scenarios(self.sset, np.asarray(K, float)[None], eps=self.eps, dt=self.dt)
        return envelope_margins(m, self.sset, self.envelope)[:, :, 0]

    @staticmethod
    def keeps(g_new: np.ndarray, g_cur: np.ndarray) -> bool:
        """No met constraint broken, no broken one worse (NaN: a run without metrics fails)."""
        return bool(np.all(g_new <= np.fmax(g_cur, 0.0)))


def _metric(state) -> dict:
    """Adam's diagonal preconditioner sqrt(ν̂) + ε, normalised to mean 1 (like the params)."""
    adam = state[2][0]
    nu_hat = jax.tree_util.tree_map(lambda v: v / (1.0 - 0.999 ** adam.count), adam.nu)
    pre = jax.tree_util.tree_map(lambda v: np.sqrt(np.asarray(v)) + 1e-8, nu_hat)
    mean = np.mean(np.concatenate([np.ravel(v) for v in pre.values()]))
    return {k: v / mean for k, v in pre.items()}


def default_projection(p: PlantParams, coords: Coords) -> Callable:
    """``project(X, coords, eps, rho, budget, metric) -> (Q, Y, μ, γ) | None`` by the engine."""
    from .projection import projector_for

    proj = projector_for(p, coords.s)

    def project(X, coords, eps, rho, budget, metric=None):
        return proj(np.asarray(X["Q"]), np.asarray(X["Y"]), coords.s, coords.c_y, eps, rho, budget,
                    None if metric is None else np.asarray(metric["Q"]),
                    None if metric is None else np.asarray(metric["Y"]))

    return project


@dataclass
class _Search:
    """The loop's state: the current point and the retraction memory (the last kept point
    with its loss, per-scenario ride, gradient and optimiser state)."""

    cur: Point
    state: object
    last: tuple | None = None  #: (point, loss, ride, grad, opt state)
    trust: float = 1.0
    moved: bool = True
    margins: np.ndarray | None = None  #: the envelope's margins at ``cur`` (None: not known)


def _checked_config(cfg: TuneConfig) -> tuple[float, float]:
    eps, rho = check_eps_rho(cfg.eps, cfg.rho)
    b = cfg.gamma_budget
    if b is not None and not (np.isfinite(b) and b > 0):
        raise InputError(f"gamma budget must be a positive number, got {b}")
    if isinstance(cfg.steps, bool) or not (isinstance(cfg.steps, int) and cfg.steps >= 0):
        raise InputError(f"steps must be an integer >= 0, got {cfg.steps}")
    if cfg.objective not in OBJECTIVES:
        raise InputError(f"unknown objective {cfg.objective!r}: use {', '.join(OBJECTIVES)}")
    return eps, rho


def _start(K0, p, cfg, eps, rho, project, res, plants):
    """The certified start point inside the budget (moved there by a projection if needed)."""
    r0 = certify(K0[0], K0[1], eps, rho, p=p)
    res.gamma0 = r0.gamma if r0.feasible else None
    if not r0.feasible:
        res.reason = f"start gains not certified at eps={eps:g}, rho={rho:g} ({r0.status})"
        return None, None, None
    coords = Coords.at(r0.Q, r0.Y)
    X = coords.normalise(r0.Q, r0.Y)
    project = default_projection(p, coords) if project is None else project
    gamma, budget = r0.gamma, cfg.gamma_budget
    if budget is not None and gamma > budget:  # move the start into the budget first
        cert = project(X, coords, eps, rho, budget)
        X = coords.normalise(cert[0], cert[1]) if cert else None
        ok, gamma, _ = (accept(np.asarray(coords.gains(X)), p, eps, rho, budget, cfg.dt, plants)
                        if cert else (False, None, 0))
        if not ok:
            res.reason = (f"start gains certify with gamma {r0.gamma:.4g} > budget {budget:g}"
                          " and no certified point within the budget was found near them")
            return None, None, None
    K = np.asarray(coords.gains(X))
    sub = int(batch_substeps(plants, K[None], cfg.dt, plant_batched=True)[0])
    if sub <= 0:
        res.reason = "start gains too stiff or unstable for the fixed-step path"
        return None, None, None
    return Point(X, K, gamma, sub), coords, project


def _try_step(s: _Search, opt, g, project, coords, p, cfg, eps, rho, plants, guard, res):
    """Adam's step from the current point, projected and accepted, halving on failure;
    ``guard`` (an :class:`EnvelopeGuard` or None) refuses candidates that break the envelope."""
    updates, new_state = opt.update(g, s.state, s.cur.X)
    scale = s.trust
    if guard is not None and s.margins is None:
        s.margins = guard.margins(s.cur.K)
    for h in range(cfg.max_halvings + 1):
        Xt = jax.tree_util.tree_map(lambda x, u: x + scale * u, s.cur.X, updates)
        cert = project(Xt, coords, eps, rho, cfg.gamma_budget, _metric(new_state))
        if cert is not None:
            Xn = coords.normalise(cert[0], cert[1])
            Kn = np.asarray(coords.gains(Xn))
            ok, gn, sn = accept(Kn, p, eps, rho, cfg.gamma_budget, cfg.dt, plants)
            g_new = guard.margins(Kn) if ok and guard is not None else None
            if g_new is not None and not guard.keeps(g_new, s.margins):
                ok = False
                res.envelope_refused += 1
            if ok:
                s.cur, s.state, s.margins = Point(Xn, Kn, gn, sn), new_state, g_new
                return True, h
        scale *= 0.5
    s.trust = scale  # start the next try where this one gave up
    return False, h


def tune(K0, cfg: TuneConfig, p: PlantParams | None = None, on_step=None,
         project=None, on_start=None, on_checkpoint=None, resume: dict | None = None) -> TuneResult:
    """Projected Adam from gains ``K0`` (2, 6) on the config's scenario set; see the module
    docstring.  ``p`` is the plant the certificate is for (default: the nominal one).

    ``on_step(k, info)`` is called after every step (a progress bar); ``project`` replaces the
    projection (tests: a no-op projection must still never let an uncertified step in).
    ``on_checkpoint(state)`` gets, after every step but the last, the loop's whole state as
    plain data (:mod:`jaxsusp.tune_checkpoint`); ``resume=state`` continues from it exactly as
    the uninterrupted loop would (there is no random generator: the loop is deterministic).
    ``on_start(done)`` is called once the start (or ``resume``) is in place, before step ``done``.
    """
    from .tune_checkpoint import loop_state, restore_loop

    require_x64()
    p = plant_params() if p is None else p
    eps, rho = _checked_config(cfg)
    sset = cfg.scenario_set(p)
    K0 = np.asarray(K0, float).reshape(2, 6)
    res = TuneResult(False, None, None, K0, None, road_labels=sset.names)
    obj_plants = stack_params([sc.params() for sc in sset])
    sched = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps, 1), alpha=0.1)
    opt = optax.chain(optax.zero_nans(), optax.clip_by_global_norm(cfg.clip), optax.adam(sched))
    if resume is None:
        start, coords, project = _start(K0, p, cfg, eps, rho, project, res, obj_plants)
        if start is None:
            return res
        s, first = _Search(start, opt.init(start.X)), 0
    else:
        first, coords, s = restore_loop(resume, opt, res, cfg.steps)
        project = default_projection(p, coords) if project is None else project
    obj = Objective(sset, coords, eps, cfg.weights, cfg.objective, cfg.dt)
    guard = None if cfg.envelope is None else EnvelopeGuard(sset, eps, cfg.dt, cfg.envelope)
    if on_start is not None:
        on_start(first)
    g_times, s_times = [], []
    for k in range(first, cfg.steps + 1):  # the last pass only evaluates the final point
        t0 = time.perf_counter()
        if s.moved:
            (loss, ride), g = obj.value_and_grad(s.cur.X, s.cur.sub)
            loss, ride = float(loss), np.asarray(ride).tolist()
            g_times.append(time.perf_counter() - t0)
        else:  # the last step found no certified point: same point, same gradient
            _, loss, ride, g, _ = s.last
        info = dict(step=k, loss=loss, rms=ride, gamma=s.cur.gamma, substeps=s.cur.sub,
                    K=s.cur.K.tolist(), certified=None, retracted=False, halvings=0)
        if s.last is not None and not loss <= s.last[1]:  # monotone descent: retract
            info.update(retracted=True, tried_loss=loss)
            s.cur, loss, ride, g, s.state = s.last
            s.margins = None  # the retracted-to point's: recomputed when next needed
            info.update(loss=loss, rms=ride, gamma=s.cur.gamma, substeps=s.cur.sub, K=s.cur.K.tolist())
            s.trust *= 0.5
            res.retracted += 1
        elif s.moved and k > 0:
            s.trust = min(1.0, 2.0 * s.trust)
        s.last = (s.cur, loss, ride, g, s.state)
        if k == 0:
            res.start_loss = loss
        done = k == cfg.steps or s.trust < cfg.min_trust  # converged: steps no longer help
        if not done:
            s.moved, halvings = _try_step(s, opt, g, project, coords, p, cfg, eps, rho, obj_plants,
                                          guard, res)
            info.update(certified=s.moved, halvings=halvings)
            res.rejected += not s.moved
        res.history.append(info)
        s_times.append(time.perf_counter() - t0)
        if on_step is not None:
            on_step(k, info)
        if done:
            break
        if on_checkpoint is not None:
            on_checkpoint(loop_state(k + 1, s, res, coords))
    res.steps_run = k
    res.accepted = k - res.rejected - res.retracted
    res.best_loss, res.K = s.last[1], s.last[0].K  # monotone: the last kept point is the best
    # Second opinion on the answer, independent of the loop's bookkeeping.
    ok, res.certificate, _ = _accept(res.K, p, eps, rho, cfg.gamma_budget, cfg.dt, obj_plants)
    res.gamma = res.certificate.gamma if res.certificate is not None and res.certificate.feasible else None
    res.certified = ok
    if not ok:
        res.reason, res.K = "final gains failed certification", None
    # Timings of this call only (a resumed call may have computed no gradient: NaN).
    res.grad_time = (float(np.mean(g_times[1:])) if len(g_times) > 1
                     else float(g_times[0]) if g_times else float("nan"))
    res.step_time = float(np.mean(s_times[1:-1])) if len(s_times) > 2 else float(s_times[0])
    return res
