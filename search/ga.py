"""NSGA-II over the a-priori design scalars (ε, ρ_p), driven through pymoo's ask/tell interface.

Genes: ε ∈ :data:`EPS_BOUNDS` (inside (0, 1)) and log10 ρ_p ∈ :data:`LOG_RHO_BOUNDS` = [−8, 2]:
wide enough to hold feasible designs (the paper's ρ_p ≈ 1e-5…4e-5) and infeasible ones (the
paper reports ρ_p = 1e8 infeasible; γ* rises towards ρ_p ~ 0.1).  Objectives, both minimised:
RMS sprung acceleration [m/s²] and saturation fraction, means over the road set.  Designs that
are not synthesised, not certified or not validly simulated get constraint violation 1, so
NSGA-II's constraint domination ranks them after every ranked design; their reason is kept.

We own the loop (ask → evaluate the whole generation → tell → checkpoint), so that one
generation is one batched simulation, and the checkpoint — the pickled algorithm with its
``numpy.random.Generator`` — lets ``resume`` reproduce an uninterrupted run exactly.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.evaluator import Evaluator
from pymoo.core.problem import Problem
from pymoo.core.termination import NoTermination
from pymoo.problems.static import StaticProblem
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

from jaxsusp.errors import InputError
from jaxsusp.roads import make_road

from .checkpoint import load_checkpoint, records_table, save_checkpoint, write_csv
from .evaluate import LIMITS, OK, SimSetup, apply_limits, evaluate_points, objectives, synthesize
from .executors import DEFAULT_TIME_LIMIT, SolvePool

EPS_BOUNDS = (0.01, 0.99)  #: default ε range of the GA
LOG_RHO_BOUNDS = (-8.0, 2.0)  #: default log10 ρ_p range of the GA
DEFAULT_POPULATION = 24  #: with 15 generations: ~4 min on a 2-core machine (measured)
DEFAULT_GENERATIONS = 15


@dataclass
class SearchConfig:
    """Everything that determines a search's result (saved in the checkpoint and metadata)."""

    generations: int = DEFAULT_GENERATIONS
    population: int = DEFAULT_POPULATION
    seed: int = 0
    eps_bounds: tuple[float, float] = EPS_BOUNDS
    log_rho_bounds: tuple[float, float] = LOG_RHO_BOUNDS
    roads: tuple[str, ...] = ("paper",)
    road_seed: int = 0
    speed: float = 20.0  #: vehicle speed of ISO roads [m/s]
    duration: float = 5.0  #: simulated horizon [s]
    dt: float = 1e-3  #: metric sample interval [s]
    stiff: str = "flag"  #: too-stiff designs: ``flag`` (ranked last) or ``implicit`` (slow)
    synth_options: dict = field(default_factory=dict)  #: keyword arguments of the synthesis
    limits: dict = field(default_factory=dict)  #: e.g. {"max_force": 800.0}: see evaluate.LIMITS
    time_limit: float = DEFAULT_TIME_LIMIT  #: per solve [s]

    def validate(self) -> "SearchConfig":
        """Raise :class:`InputError` with one clear message for bad input; return self."""
        for name in ("generations", "population"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}")
        lo, hi = self.eps_bounds
        if not (0.0 < lo < hi < 1.0):
            raise InputError(f"eps range must satisfy 0 < low < high < 1, got [{lo}, {hi}]")
        lo, hi = self.log_rho_bounds
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"log10 rho range must be finite with low < high, got [{lo}, {hi}]")
        if not self.roads:
            raise InputError("at least one road is needed")
        for r in self.roads:
            make_road(r, seed=self.road_seed, speed=self.speed)  # raises InputError if unknown
        if not (self.duration > 0 and 0 < self.dt <= self.duration):
            raise InputError(f"need duration > 0 and 0 < dt <= duration, got {self.duration}, {self.dt}")
        for name, v in self.limits.items():
            if name not in LIMITS:
                raise InputError(f"unknown limit {name!r}: use {', '.join(LIMITS)}")
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise InputError(f"limit {name} must be a finite number >= 0, got {v!r}")
        if self.stiff not in ("flag", "implicit"):
            raise InputError(f"stiff must be flag or implicit, got {self.stiff!r}")
        if not self.time_limit > 0:
            raise InputError(f"time limit must be > 0 s, got {self.time_limit}")
        self.roads = tuple(self.roads)
        return self

    def sim_setup(self) -> SimSetup:
        return SimSetup(self.roads, self.road_seed, self.speed, self.duration, self.dt, stiff=self.stiff)


def make_algorithm(cfg: SearchConfig) -> NSGA2:
    """A seeded NSGA-II, set up on the (ε, log10 ρ_p) box, with no termination of its own."""
    xl = np.array([cfg.eps_bounds[0], cfg.log_rho_bounds[0]])
    xu = np.array([cfg.eps_bounds[1], cfg.log_rho_bounds[1]])
    problem = Problem(n_var=2, n_obj=2, n_ieq_constr=1, xl=xl, xu=xu)
    algo = NSGA2(pop_size=cfg.population, eliminate_duplicates=True)
    algo.setup(problem, seed=cfg.seed, termination=NoTermination())
    return algo


def decode(X: np.ndarray) -> np.ndarray:
    """Genes ``(N, 2)`` = (ε, log10 ρ_p) → design points ``(N, 2)`` = (ε, ρ_p)."""
    X = np.asarray(X, dtype=float)
    return np.column_stack([X[:, 0], 10.0 ** X[:, 1]])


def rank_records(records: list[dict]) -> list[dict]:
    """Set ``rank`` on every record: the non-dominated front index (0 = Pareto) of ``ok``
    records over (rms_accel, saturation_fraction); every other record gets the worst rank + 1.
    Returns ``records``."""
    ok = [i for i, r in enumerate(records) if r["status"] == OK]
    last = 0
    if ok:
        F = np.array([[records[i]["rms_accel"], records[i]["saturation_fraction"]] for i in ok])
        fronts = NonDominatedSorting().do(F)
        for k, front in enumerate(fronts):
            for j in front:
                records[ok[j]]["rank"] = k
        last = len(fronts)
    for r in records:
        if r["status"] != OK:
            r["rank"] = last
    return records


def pareto_set(records: list[dict]) -> list[dict]:
    """Rank-0 records, one per (ε, ρ_p), sorted by RMS acceleration then saturation."""
    seen, out = set(), []
    for r in sorted((r for r in records if r["status"] == OK and r.get("rank") == 0),
                    key=lambda r: (r["rms_accel"], r["saturation_fraction"], r["eps"], r["rho"])):
        key = (r["eps"], r["rho"])
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


@dataclass
class SearchResult:
    """The outcome: every record (with ``gen``, ``index``, ``rank``), the Pareto set, the best."""

    config: SearchConfig
    records: list[dict]
    generations_done: int
    seconds: float = 0.0

    @property
    def pareto(self) -> list[dict]:
        return pareto_set(self.records)

    @property
    def best(self) -> dict | None:
        """The Pareto design of lowest RMS acceleration (None if nothing was ranked)."""
        p = self.pareto
        return p[0] if p else None


def _state(cfg, algo, records, gen) -> dict:
    return {"config": asdict(cfg), "algorithm": algo, "records": records, "generation": gen}


def run_search(cfg: SearchConfig, out_dir: str | Path | None = None, pool: SolvePool | None = None,
               synth=synthesize, resume: bool = False, progress=None, stop_after: int | None = None,
               executor: str = "local", scheduler: str | None = None, workers: int | None = None) -> SearchResult:
    """Run (or, with ``resume``, continue) a search; checkpoint each generation in ``out_dir``.

    ``pool``: a started :class:`SolvePool` (else one is made from ``executor``, ``scheduler``,
    ``workers``).  ``synth``: the synthesis function (see :mod:`search.evaluate`).  On resume
    the saved configuration is used, except ``generations``, taken from ``cfg`` when larger.
    ``progress(gen, records)`` is called after each generation; ``stop_after`` ends the run
    after that many generations in this call (an interruption, for tests).
    """
    t0 = time.perf_counter()
    if resume:
        if out_dir is None:
            raise InputError("resume needs the run directory")
        state = load_checkpoint(out_dir)
        saved = dict(state["config"])
        saved["generations"] = max(int(saved["generations"]), int(cfg.generations))
        saved["eps_bounds"], saved["log_rho_bounds"] = tuple(saved["eps_bounds"]), tuple(saved["log_rho_bounds"])
        cfg = SearchConfig(**{**saved, "roads": tuple(saved["roads"])}).validate()
        algo, records, gen = state["algorithm"], list(state["records"]), int(state["generation"])
    else:
        cfg.validate()
        algo, records, gen = make_algorithm(cfg), [], 0
    own = pool is None
    if own and gen < cfg.generations:
        pool = SolvePool(executor, workers, scheduler, cfg.time_limit, warm_module="jaxsusp.synthesis").__enter__()
    try:
        done_here = 0
        while gen < cfg.generations and (stop_after is None or done_here < stop_after):
            recs = _generation(algo, pool, cfg, synth, gen)
            records += recs
            gen += 1
            done_here += 1
            rank_records(records)
            if out_dir is not None:
                save_checkpoint(out_dir, _state(cfg, algo, records, gen))
                write_csv(Path(out_dir) / "designs.csv", *records_table(records))
            if progress:
                progress(gen, records)
    finally:
        if own and pool is not None:
            pool.close()
    rank_records(records)
    return SearchResult(cfg, records, gen, time.perf_counter() - t0)


def _generation(algo: NSGA2, pool: SolvePool, cfg: SearchConfig, synth, gen: int) -> list[dict]:
    """Ask for a generation, evaluate it (solves fanned out, one batched simulation), tell."""
    pop = algo.ask()
    X = pop.get("X")
    recs = evaluate_points(decode(X), pool, cfg.sim_setup(), synth, cfg.synth_options)
    apply_limits(recs, cfg.limits)
    F, G = objectives(recs)
    Evaluator().eval(StaticProblem(algo.problem, F=F, G=G), pop)
    algo.tell(infills=pop)
    for i, r in enumerate(recs):
        r["gen"], r["index"] = gen, i
    return recs
