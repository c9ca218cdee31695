"""Fitness of design points (ε, ρ_p, δ): synthesis per point, then one batched simulation on a
scenario set, objectives and the operating envelope's constraints.

A *synthesis function* has the signature ``synth(eps, rho, **options) -> dict`` with keys
``outcome`` (a :class:`jaxsusp.lmi.Status` value), ``gamma`` (float, NaN if none), ``K``
(``(2, 6)`` gains or ``None``), ``reason`` and ``status`` (text), and optionally
``guaranteed_road_energy`` and ``ellipsoid_in_ts_region`` (the certificate's scope).  The real
one is :data:`search.solving.synthesize`, the single adapter to :mod:`jaxsusp.synthesis`; tests
inject fakes.
A synthesis object may also offer ``many(points, **options) -> list[dict]`` over points
``(N, 3)`` = (ε, ρ_p, δ): :func:`evaluate_points` then hands each worker one chunk of the
generation (or grid) instead of one point, so that a batched LMI backend sees the whole chunk;
with ``granule(options) -> int`` (the points the backend solves as one batch) each chunk is
made of whole batches (:func:`search.solving.task_indices`).

Every point becomes one *record*, a flat dict (one row of designs.csv), whose ``status`` is

* ``ok``: certificate verified, every scenario simulated validly, every envelope constraint
  met on every scenario: ranked;
* ``constrained``: certified and valid, but a constraint fails on some scenario (``reason``
  names the constraint and the scenario);
* ``invalid``: a run left the model's validity (flags: divergence, |F_a| ≥ P_s·A_s, tyre
  lift-off, ...); ``finite`` is true when a tyre lift-off is its only fault (its metrics are
  finite, and the GA's constraint handling and :mod:`search.frontier` use them);
* ``infeasible`` / ``unverified``: the LMIs have no (verified) solution at this point;
* ``error`` / ``timeout`` / ``crash``: the solve produced nothing.

Only ``ok`` records are ranked; NSGA-II sees the others through pymoo's constraint handling
(constraint violation, not penalties on the objectives), so they rank after every ``ok`` one.
Every record carries both rankings' metrics: comfort (mean W_k RMS, mean RMS tyre-load ratio)
and the mission's (mean RMS acceleration, mean saturation).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from jaxsusp.envelope import Envelope, envelope_margins  # noqa: F401 (the search's envelope test)
from jaxsusp.metrics import FLAG_TYRE_LIFT, flag_reason

from .executors import SolvePool, TaskFailure
from .solving import solve_points, synthesize

OK = "ok"
#: The two objectives of each ranking, both minimised, as record keys (means over the set).
OBJECTIVE_SETS = {
    "comfort": ("wk_rms_accel", "rms_tyre_ratio"),  # ISO 2631-1 comfort against road holding
    "mission": ("rms_accel", "saturation_fraction"),  # simulated RMS acceleration and saturation
}
#: Metrics recorded as means over the scenarios.
MEAN_METRICS = ("wk_rms_accel", "rms_accel", "rms_tyre_ratio", "saturation_fraction", "cert_violation",
                "peak_accel", "rms_zs", "max_voltage", "max_force", "max_deflection", "ts_violation")
#: Of these, the peaks are aggregated over a set by their worst scenario (a "max |F_a|" over the
#: set is the largest force on any road); the rest by the mean over the scenarios.
WORST_METRICS = ("peak_accel", "max_voltage", "max_force", "max_deflection")


def set_metrics(m, j: int) -> dict:
    """Set-level values of member ``j`` of metrics ``m`` (arrays (S, N)): mean or worst."""
    return {k: float((np.max if k in WORST_METRICS else np.mean)(np.asarray(getattr(m, k))[:, j]))
            for k in MEAN_METRICS}


#: Value given to unranked records without finite metrics (pymoo needs finite numbers).
PENALTY = 1e6


@dataclass(frozen=True)
class EvalSetup:
    """What a generation is simulated on and ranked by."""

    scenarios: str = "train"  #: scenario set: a preset name or a JSON/TOML file
    objectives: str = "comfort"  #: a key of OBJECTIVE_SETS
    envelope: Envelope = field(default_factory=Envelope)
    dt: float = 1e-3  #: [s]
    #: designs too stiff for the fixed-step path: ``flag`` (ranked last) or ``implicit``
    stiff: str = "flag"

    def scenario_set(self):
        return _scenario_set(self.scenarios)


@functools.lru_cache(maxsize=16)
def _scenario_set(spec: str):
    from jaxsusp.scenarios import load_scenarios

    return load_scenarios(spec)


#: Options of :func:`~search.solving.synthesize` a search may set (``--synth NAME=VALUE``), with their parsers.
SYNTH_OPTIONS = ("criterion", "delta", "solver", "ellipsoid_in_region", "backend")
#: The LMI backend of a new search or grid: the batched barrier method, cvxpy/Clarabel for
#: the points it does not verify (every answer verified either way).  Measured in one sitting,
#: the demo's search (seed 0, 360 evaluations, train set): 33 s with it (warm compilation
#: cache; 73 s with an empty one) against 132 s with cvxpy alone.  A checkpoint without a backend ran with cvxpy and resumes so.
DEFAULT_BACKEND = "jax"


def new_run_options(options: dict | None) -> dict:
    """The synthesis options of a new run: ``options`` with the default backend unless given
    (a resumed run keeps what its checkpoint saved instead)."""
    return {"backend": DEFAULT_BACKEND, **dict(options or {})}


def check_synth_options(options: dict) -> dict:
    """Validated synthesis options: unknown names and bad values are an :class:`InputError`
    before any solve (otherwise every evaluation of a run would fail the same way)."""
    from jaxsusp.errors import InputError
    from jaxsusp.parsing import parse_number
    from jaxsusp.synthesis import CRITERIA, check_backend_solver

    out = {}
    for name, value in (options or {}).items():
        if name not in SYNTH_OPTIONS:
            raise InputError(f"unknown synthesis option {name!r}: use {', '.join(SYNTH_OPTIONS)}")
        if name == "criterion":
            if str(value) not in ("min_gamma", *CRITERIA):
                raise InputError(f"criterion must be one of min_gamma, {', '.join(CRITERIA)}; got {value!r}")
            out[name] = str(value)
        elif name == "delta":
            out[name] = float(parse_number(value, "synthesis delta", lo=0.0, hi=100.0))
        elif name == "solver":
            if str(value).lower() not in ("auto", "clarabel", "scs"):
                raise InputError(f"solver must be auto, clarabel or scs; got {value!r}")
            out[name] = str(value).lower()
        elif name == "backend":
            from jaxsusp.lmi_backends import BACKENDS

            if str(value).lower() not in BACKENDS:
                raise InputError(f"backend must be one of {', '.join(BACKENDS)}; got {value!r}")
            out[name] = str(value).lower()
        else:
            text = str(value).lower()
            if text not in ("true", "false", "1", "0", "1.0", "0.0"):
                raise InputError(f"ellipsoid_in_region must be true or false; got {value!r}")
            out[name] = text in ("true", "1", "1.0")
    check_backend_solver(out.get("backend", "cvxpy"), out.get("solver", "auto"))
    return out


def prepare_simulation(setup: EvalSetup, population: int) -> None:
    """Load the stored simulation programs a generation of up to ``population`` designs runs
    (RK4 at every padded group size, the stiff path at the smallest) without running them: the
    search calls it while its solve workers start, which this process would otherwise wait for.
    Measured, the demo's search with the caches filled, three interleaved pairs: 14.3–15.0 s
    against 15.4–16.0 s without this and the workers' warm-up (:func:`search.solving.warm_task`)."""
    from jaxsusp.scenarios import prepare_scenarios

    sset = setup.scenario_set()
    prepare_scenarios(sset, range(1, population + 1), setup.dt, methods=("rk4",))
    prepare_scenarios(sset, (1,), setup.dt, methods=("ros2",))


def _record_from_solve(point, solved) -> dict:
    """A record of one point (ε, ρ_p, δ) from its solve result (a dict or a TaskFailure)."""
    eps, rho, delta = (float(v) for v in point)
    rec = {"eps": eps, "rho": rho, "log10_rho": math.log10(rho), "delta": delta, "status": "",
           "reason": "", "gamma": math.nan, "solve_time": math.nan, "solver": "", "guaranteed_road_energy": math.nan,
           "ellipsoid_in_ts_region": None, "K": None}
    if isinstance(solved, TaskFailure):
        rec.update(status=solved.kind, reason=solved.reason)
        return rec
    rec["gamma"] = float(solved.get("gamma", math.nan))
    rec["solve_time"] = float(solved.get("solve_time", math.nan))
    rec["solver"] = str(solved.get("solver", ""))  # who answered for the kept design: JAX, CLARABEL or SCS
    g = solved.get("guaranteed_road_energy")
    rec["guaranteed_road_energy"] = math.nan if g is None else float(g)
    rec["ellipsoid_in_ts_region"] = solved.get("ellipsoid_in_ts_region")
    reason = solved.get("reason") or solved.get("status") or ""
    K = solved.get("K")
    outcome = solved.get("outcome")
    if outcome == "infeasible":
        rec.update(status="infeasible", reason=reason or "LMIs infeasible")
    elif outcome != "verified":
        rec.update(status="unverified", reason=reason or "no certificate passed the independent check")
    elif K is None or np.shape(K) != (2, 6):
        rec.update(status="error", reason=f"synthesis returned gains of shape {np.shape(K)}")
    else:
        rec.update(status=OK, K=np.asarray(K, dtype=float))
    return rec


def _worst(g: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """Per constraint, the worst value over scenarios of one member's g (C, S), and where."""
    vals, where = [], []
    for row in g:
        k = int(np.nanargmax(row)) if np.any(np.isfinite(row)) else 0
        vals.append(float(row[k]) if np.isfinite(row[k]) else PENALTY)
        where.append(names[k])
    return np.array(vals), where


def simulate_records(records: list[dict], setup: EvalSetup) -> None:
    """Simulate every ``ok`` record on the scenario set in ONE batched call; store metrics,
    constraint values ``g_<name>`` and the certificate-scope numbers in place."""
    from jaxsusp.scenarios import simulate_scenarios

    sset = setup.scenario_set()
    names = setup.envelope.names()
    for r in records:
        for k in MEAN_METRICS:
            r.setdefault(k, math.nan)
        for k in ("worst_saturation", "worst_cert_violation"):
            r.setdefault(k, math.nan)
        for n in names:
            r.setdefault(f"g_{n.replace(' ', '_')}", math.nan)
            r.setdefault(f"at_{n.replace(' ', '_')}", "")
        for sc in sset.names:
            r.setdefault(f"wk@{sc}", math.nan)
    idx = [i for i, r in enumerate(records) if r["status"] == OK]
    if not idx:
        return
    K = np.stack([records[i]["K"] for i in idx])
    eps = np.array([records[i]["eps"] for i in idx])
    m = simulate_scenarios(sset, K, eps=eps, dt=setup.dt, stiff=setup.stiff)  # (S, N)
    m = type(m)(*(np.asarray(v) for v in m))
    margins = envelope_margins(m, sset, setup.envelope)  # (C, S, N)
    for j, i in enumerate(idx):
        r = records[i]
        r.update(set_metrics(m, j))
        r["worst_saturation"] = float(np.max(m.saturation_fraction[:, j]))
        r["worst_cert_violation"] = float(np.max(m.cert_violation[:, j]))
        for s, sc in enumerate(sset.names):
            r[f"wk@{sc}"] = float(m.wk_rms_accel[s, j])
        g, where = _worst(margins[:, :, j], sset.names)
        r["G"] = g
        for n, v, w in zip(names, g, where):
            r[f"g_{n.replace(' ', '_')}"] = float(v)
            r[f"at_{n.replace(' ', '_')}"] = w  # the scenario of the worst margin
        bad = [s for s in range(len(sset)) if not m.valid[s, j]]
        if bad:
            flags = int(np.bitwise_or.reduce(m.flags[bad, j]))
            r.update(status="invalid", reason=f"{flag_reason(flags)} (scenario {', '.join(sset.names[s] for s in bad)})")
            if not flags & ~FLAG_TYRE_LIFT:  # metrics are finite: the GA can still learn from G
                r["finite"] = True
        elif np.any(g > 0):
            fails = [f"{n} on {w} ({v:+.3g})" for n, w, v in zip(names, where, g) if v > 0]
            r.update(status="constrained", reason="; ".join(fails))


def evaluate_points(points: np.ndarray, pool: SolvePool, setup: EvalSetup, synth=synthesize,
                    options: dict | None = None, on_solved=None) -> list[dict]:
    """Records of design points ``(N, 3)`` = (ε, ρ_p, δ) (or ``(N, 2)``: δ from ``options``).

    Solves fan out over ``pool``; then the ``ok`` designs are simulated in one batch.
    """
    points = np.asarray(points, dtype=float)
    opts = dict(options or {})
    if points.ndim == 2 and points.shape[1] == 2:
        points = np.column_stack([points, np.full(len(points), float(opts.get("delta", math.nan)))])
    points = points.reshape(-1, 3)
    solved = solve_points(points, pool, synth, opts, on_solved)
    records = [_record_from_solve(pt, s) for pt, s in zip(points, solved)]
    simulate_records(records, setup)
    return records


def objectives(records: list[dict], setup: EvalSetup) -> tuple[np.ndarray, np.ndarray]:
    """pymoo arrays: F ``(N, 2)`` (the setup's objective pair), G ``(N, C)`` (g ≤ 0 feasible).

    Records with finite metrics keep their objectives and constraint values, so that the
    constraint domination of NSGA-II ranks ``ok`` designs first and the others by how far they
    miss; records without metrics get F = G = PENALTY.
    """
    keys = OBJECTIVE_SETS[setup.objectives]
    n_con = max(1, len(setup.envelope.names()))
    F = np.full((len(records), 2), PENALTY)
    G = np.full((len(records), n_con), PENALTY)
    for i, r in enumerate(records):
        if r["status"] in (OK, "constrained") or r.get("finite"):
            F[i] = [r[k] for k in keys]
            if "G" in r and len(r["G"]):
                G[i] = np.minimum(r["G"], PENALTY)
            else:
                G[i] = 0.0
            if r["status"] != OK:  # invalid physics is never feasible, whatever G says
                G[i] = np.maximum(G[i], 1e-9)
    F = np.where(np.isfinite(F), F, PENALTY)
    G = np.where(np.isfinite(G), G, PENALTY)
    return F, G
