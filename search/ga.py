"""NSGA-II over the design scalars (ε, log10 ρ_p, δ), driven through pymoo's ask/tell interface.

Genes: ε ∈ :data:`EPS_BOUNDS` (inside (0, 1)), log10 ρ_p ∈ :data:`LOG_RHO_BOUNDS` and the
stage-2 γ budget δ ∈ :data:`DELTA_BOUNDS` (γ ≤ (1 + δ)·γ*).  Objectives, both minimised, are a
pair of :data:`search.evaluate.OBJECTIVE_SETS`: by default comfort (mean ISO 2631-1 W_k RMS
over the training scenarios) against road holding (mean RMS dynamic tyre load over the static
load); ``objectives="mission"`` ranks by RMS acceleration and saturation instead.  The
operating envelope's constraints (saturation, certificate validity, tyre contact, travel:
each on every scenario) go to pymoo as inequality constraints, so NSGA-II's constraint
domination ranks designs that miss them after every one that meets them.

We own the loop (ask → evaluate the whole generation → tell → checkpoint), so that one
generation is one batched simulation, and the checkpoint — the NSGA-II state as data
(:func:`algorithm_state`, :func:`restore_algorithm`), with its ``numpy.random.Generator``
state — lets ``resume`` reproduce an uninterrupted run exactly.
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

from .checkpoint import load_checkpoint, records_table, save_checkpoint, write_csv
from .evaluate import (OBJECTIVE_SETS, OK, Envelope, EvalSetup, check_synth_options, evaluate_points,
                       new_run_options, objectives, prepare_simulation)
from .executors import DEFAULT_TIME_LIMIT, SolvePool
from .solving import WORKER_DEVICES, synthesize, warm_task

EPS_BOUNDS = (0.01, 0.99)  #: default ε range of the GA
LOG_RHO_BOUNDS = (-8.0, 2.0)  #: default log10 ρ_p range of the GA
DELTA_BOUNDS = (0.02, 1.0)  #: default stage-2 γ budget range of the GA
DEFAULT_POPULATION = 24
DEFAULT_GENERATIONS = 15


@dataclass
class SearchConfig:
    """Everything that determines a search's result (saved in the checkpoint and metadata)."""

    generations: int = DEFAULT_GENERATIONS
    population: int = DEFAULT_POPULATION
    seed: int = 0
    eps_bounds: tuple[float, float] = EPS_BOUNDS
    log_rho_bounds: tuple[float, float] = LOG_RHO_BOUNDS
    delta_bounds: tuple[float, float] = DELTA_BOUNDS
    scenarios: str = "train"  #: training scenario set (preset name or file)
    validation: str | None = "validation"  #: held-out set the non-dominated designs are re-run on
    objectives: str = "comfort"  #: comfort | mission
    envelope: Envelope = field(default_factory=Envelope)
    dt: float = 1e-3  #: metric sample interval [s]
    stiff: str = "flag"  #: too-stiff designs: ``flag`` (ranked last) or ``implicit`` (ROS2 path)
    #: keyword arguments of the synthesis (a new run's: the default LMI backend, jax)
    synth_options: dict = field(default_factory=lambda: new_run_options({}))
    time_limit: float = DEFAULT_TIME_LIMIT  #: per solve [s]

    def check(self) -> "SearchConfig":
        """Raise :class:`InputError` with one clear message for bad input; return self."""
        for name in ("generations", "population"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InputError(f"seed must be an integer >= 0, got {self.seed!r}")
        lo, hi = self.eps_bounds
        if not (0.0 < lo < hi < 1.0):
            raise InputError(f"eps range must satisfy 0 < low < high < 1, got [{lo}, {hi}]")
        for name, (lo, hi) in (("log10 rho", self.log_rho_bounds), ("delta", self.delta_bounds)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"{name} range must be finite with low < high, got [{lo}, {hi}]")
        if self.delta_bounds[0] < 0:
            raise InputError(f"delta range must be >= 0, got {list(self.delta_bounds)}")
        if self.objectives not in OBJECTIVE_SETS:
            raise InputError(f"unknown objectives {self.objectives!r}: use {', '.join(OBJECTIVE_SETS)}")
        self.setup().scenario_set()  # raises InputError for an unknown or malformed set
        if self.validation:
            self.validation_setup().scenario_set()
        if self.stiff not in ("flag", "implicit"):
            raise InputError(f"stiff must be flag or implicit, got {self.stiff!r}")
        if not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise InputError(f"time limit must be a finite number > 0 s, got {self.time_limit}")
        self.synth_options = check_synth_options(self.synth_options)
        return self

    def setup(self) -> EvalSetup:
        return EvalSetup(self.scenarios, self.objectives, self.envelope, self.dt, self.stiff)

    def validation_setup(self) -> EvalSetup:
        return EvalSetup(self.validation, self.objectives, self.envelope, self.dt, "implicit")

    @staticmethod
    def from_dict(d: dict) -> "SearchConfig":
        """Inverse of ``asdict`` (tuples and the envelope restored)."""
        d = dict(d)
        for k in ("eps_bounds", "log_rho_bounds", "delta_bounds"):
            d[k] = tuple(d[k])
        d["envelope"] = Envelope(**d["envelope"])
        d.setdefault("synth_options", {})  # saved before backends: it ran with cvxpy
        return SearchConfig(**d)


def make_algorithm(cfg: SearchConfig) -> NSGA2:
    """A seeded NSGA-II on the (ε, log10 ρ_p, δ) box, with no termination of its own."""
    xl = np.array([cfg.eps_bounds[0], cfg.log_rho_bounds[0], cfg.delta_bounds[0]])
    xu = np.array([cfg.eps_bounds[1], cfg.log_rho_bounds[1], cfg.delta_bounds[1]])
    n_con = max(1, len(cfg.envelope.names()))
    problem = Problem(n_var=3, n_obj=2, n_ieq_constr=n_con, xl=xl, xu=xu)
    algo = NSGA2(pop_size=cfg.population, eliminate_duplicates=True)
    algo.setup(problem, seed=cfg.seed, termination=NoTermination())
    return algo


def decode(X: np.ndarray) -> np.ndarray:
    """Genes ``(N, 3)`` = (ε, log10 ρ_p, δ) → design points ``(N, 3)`` = (ε, ρ_p, δ)."""
    X = np.asarray(X, dtype=float)
    return np.column_stack([X[:, 0], 10.0 ** X[:, 1], X[:, 2]])


def rank_records(records: list[dict], objectives: str = "comfort") -> list[dict]:
    """Set ``rank`` on every record: the non-dominated front index (0 = Pareto) of ``ok``
    records over the objective pair; every other record gets the worst rank + 1."""
    keys = OBJECTIVE_SETS[objectives]
    ok = [i for i, r in enumerate(records) if r["status"] == OK]
    last = 0
    if ok:
        F = np.array([[records[i][k] for k in keys] for i in ok])
        fronts = NonDominatedSorting().do(F)
        for k, front in enumerate(fronts):
            for j in front:
                records[ok[j]]["rank"] = k
        last = len(fronts)
    for r in records:
        if r["status"] != OK:
            r["rank"] = last
    return records


def pareto_set(records: list[dict], objectives: str = "comfort") -> list[dict]:
    """Rank-0 records, one per design point, sorted by the first objective then the second."""
    a, b = OBJECTIVE_SETS[objectives]
    seen, out = set(), []
    for r in sorted((r for r in records if r["status"] == OK and r.get("rank") == 0),
                    key=lambda r: (r[a], r[b], r["eps"], r["rho"], r["delta"])):
        key = (r["eps"], r["rho"], r["delta"])
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


@dataclass
class SearchResult:
    """The outcome: every record (with ``gen``, ``index``, ``rank``) and the Pareto set."""

    config: SearchConfig
    records: list[dict]
    generations_done: int
    seconds: float = 0.0

    @property
    def pareto(self) -> list[dict]:
        return pareto_set(self.records, self.config.objectives)


#: What NSGA-II keeps of each survivor between generations (pymoo's ``Individual``).
_INDIVIDUAL = ("X", "F", "G", "H", "CV")


def algorithm_state(algo: NSGA2) -> dict:
    """NSGA-II after ``tell`` as plain data: the survivors and the counters and generator."""
    pop = [{**{k: getattr(ind, k).tolist() for k in _INDIVIDUAL}, "evaluated": sorted(ind.evaluated),
            "data": {k: (v.item() if isinstance(v, np.generic) else v) for k, v in ind.data.items()}}
           for ind in algo.pop]
    return {"n_iter": int(algo.n_iter), "n_eval": int(algo.evaluator.n_eval),
            "rng": algo.random_state.bit_generator.state, "pop": pop}


def restore_algorithm(cfg: "SearchConfig", state: dict) -> NSGA2:
    """The NSGA-II that :func:`algorithm_state` described, ready for its next ``ask``."""
    from pymoo.core.individual import Individual
    from pymoo.core.population import Population

    algo = make_algorithm(cfg)
    try:
        inds = []
        for d in state["pop"]:
            ind = Individual(**{k: np.asarray(d[k], dtype=float) for k in _INDIVIDUAL})
            ind.evaluated = set(d["evaluated"])
            ind.data.update(d["data"])
            inds.append(ind)
        algo.pop = Population.create(*inds)
        algo.n_iter, algo.evaluator.n_eval = int(state["n_iter"]), int(state["n_eval"])
        algo.random_state.bit_generator.state = state["rng"]
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"the checkpoint's algorithm state is corrupted ({type(e).__name__}: {e})") from None
    algo.is_initialized = True
    algo._set_optimum()
    return algo


def _state(cfg, algo, records, gen) -> dict:
    return {"config": asdict(cfg), "algorithm": algorithm_state(algo), "records": records, "generation": gen}


def search_pool(cfg: SearchConfig, synth=synthesize, executor: str = "local", workers: int | None = None,
                scheduler: str | None = None) -> SolvePool:
    """The pool a search solves on (not started): each worker imports the synthesis and loads
    its solve programs (:func:`search.solving.warm_task`) before its first task; each has
    :data:`~search.solving.WORKER_DEVICES` host devices."""
    return SolvePool(executor, workers, scheduler, cfg.time_limit, warm_module="jaxsusp.synthesis",
                     warm_call=(warm_task, (synth, cfg.synth_options)), worker_devices=WORKER_DEVICES)


def run_search(cfg: SearchConfig, out_dir: str | Path | None = None, pool: SolvePool | None = None,
               synth=synthesize, resume: bool = False, progress=None, stop_after: int | None = None,
               executor: str = "local", scheduler: str | None = None, workers: int | None = None,
               on_solved=None, on_start=None) -> SearchResult:
    """Run (or, with ``resume``, continue) a search; checkpoint each generation in ``out_dir``.

    ``pool``: a started :class:`SolvePool` (else one is made from ``executor``, ``scheduler``,
    ``workers``).  ``synth``: the synthesis function (see :mod:`search.evaluate`).  On resume
    the saved configuration is used, except ``generations``, taken from ``cfg`` when larger.
    ``on_start(cfg, gen)`` is called once the state is restored (or made) and before the first
    solve — a progress bar drawn there never precedes an error of the checkpoint;
    ``progress(gen, records)`` is called after each generation, ``on_solved()`` after each
    solve; ``stop_after`` ends the run after that many generations in this call (tests).
    """
    t0 = time.perf_counter()
    if resume:
        if out_dir is None:
            raise InputError("resume needs the run directory")
        state = load_checkpoint(out_dir)
        saved = dict(state["config"])
        saved["generations"] = max(int(saved["generations"]), int(cfg.generations))
        try:
            cfg = SearchConfig.from_dict(saved).check()
        except (KeyError, TypeError) as e:
            raise InputError(f"--resume {out_dir}: the checkpoint's configuration is not this version's "
                             f"({type(e).__name__}: {e})") from None
        algo = restore_algorithm(cfg, state["algorithm"])
        records, gen = list(state["records"]), int(state["generation"])
        # designs.csv follows the checkpoint: a kill between the two writes left it a
        # generation behind, and a finished run resumed runs no generation to rewrite it.
        write_csv(Path(out_dir) / "designs.csv", *records_table(records))
    else:
        cfg.check()
        algo, records, gen = make_algorithm(cfg), [], 0
    own = pool is None
    if own and gen < cfg.generations:
        pool = search_pool(cfg, synth, executor, workers, scheduler).__enter__()
    try:
        if gen < cfg.generations:  # while the workers start (see SolvePool)
            prepare_simulation(cfg.setup(), cfg.population)
        if on_start is not None:
            on_start(cfg, gen)
        done_here = 0
        while gen < cfg.generations and (stop_after is None or done_here < stop_after):
            recs = _generation(algo, pool, cfg, synth, gen, on_solved)
            records += recs
            gen += 1
            done_here += 1
            rank_records(records, cfg.objectives)
            if out_dir is not None:
                save_checkpoint(out_dir, _state(cfg, algo, records, gen))
                write_csv(Path(out_dir) / "designs.csv", *records_table(records))
            if progress:
                progress(gen, records)
    finally:
        if own and pool is not None:
            pool.close()
    rank_records(records, cfg.objectives)
    return SearchResult(cfg, records, gen, time.perf_counter() - t0)


def _generation(algo: NSGA2, pool: SolvePool, cfg: SearchConfig, synth, gen: int, on_solved=None) -> list[dict]:
    """Ask for a generation, evaluate it (solves fanned out, one batched simulation), tell."""
    pop = algo.ask()
    setup = cfg.setup()
    recs = evaluate_points(decode(pop.get("X")), pool, setup, synth, cfg.synth_options, on_solved)
    F, G = objectives(recs, setup)
    Evaluator().eval(StaticProblem(algo.problem, F=F, G=G), pop)
    algo.tell(infills=pop)
    for i, r in enumerate(recs):
        r["gen"], r["index"] = gen, i
        r.pop("G", None)
    return recs
