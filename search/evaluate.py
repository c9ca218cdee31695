"""Fitness of a set of design points (ε, ρ_p): synthesis per point, then one batched simulation.

A *synthesis function* has the signature ``synth(eps, rho, **options) -> dict`` with keys
``feasible`` (bool), ``verified`` (bool), ``gamma`` (float, NaN if none), ``K`` (``(2, 6)``
gains [V/state unit] or ``None``), ``reason`` (str) and ``status`` (solver status).  The real
one is :func:`synthesize`, the single adapter to :mod:`jaxsusp.synthesis`; tests inject fakes.

Every point becomes one *record*, a flat dict (one row of designs.csv).  ``status`` is one of

* ``ok``: synthesised, certificate verified, simulation valid on every road: ranked;
* ``infeasible`` / ``unverified``: the LMIs have no (verified) solution at this point;
* ``error`` / ``timeout`` / ``crash``: the solve produced nothing (see ``reason``);
* ``invalid``: certified, but a simulation left the model's validity (``reason`` says how).

Only ``ok`` records are ranked; the others are ranked last with their reason.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from jaxsusp.metrics import flag_reason
from jaxsusp.params import plant_params
from jaxsusp.roads import make_road, stack_roads
from jaxsusp.simulate import simulate_batch

from .executors import SolvePool, TaskFailure

#: Metrics copied into each record (mean over roads; rms_accel also per road).
RECORD_METRICS = ("rms_accel", "saturation_fraction", "max_force", "max_deflection", "peak_accel",
                  "rms_zs", "max_voltage", "ts_violation")
OK = "ok"


def synthesize(eps: float, rho: float, **options) -> dict:
    """Adapter to :func:`jaxsusp.synthesis.design`: the one place that knows its API.

    Returns the synthesis-function dict of the module docstring.
    """
    from jaxsusp import synthesis

    res = synthesis.design(float(eps), float(rho), **options)
    K = getattr(res, "K", None)
    gamma = getattr(res, "gamma", None)
    status = str(getattr(res, "status", "") or "")
    return {
        # "feasible": the solver found a point (verified or not); "infeasible" only if it says so
        "feasible": "infeasible" not in status.lower() or bool(res.verified),
        "verified": bool(res.verified),
        "gamma": float(gamma) if gamma is not None else math.nan,
        "K": None if K is None else np.asarray(K, dtype=float).reshape(2, 6),
        "reason": str(getattr(res, "reason", "") or ""),
        "status": status,
    }


def solve_task(synth, eps: float, rho: float, options: dict) -> dict:
    """Worker side: run ``synth`` and time it [s].  Exceptions propagate (the pool records them)."""
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # solver chatter; the result's reason says what matters
        warnings.simplefilter("ignore")
        out = dict(synth(eps, rho, **options))
    out["solve_time"] = time.perf_counter() - t0
    return out


@dataclass(frozen=True)
class SimSetup:
    """What the batched simulation needs: road names, their seed and speed, the horizon."""

    roads: tuple[str, ...] = ("paper",)
    road_seed: int = 0
    speed: float = 20.0  #: vehicle speed of ISO roads [m/s]
    duration: float = 5.0  #: [s]
    dt: float = 1e-3  #: [s]
    plant: dict = field(default_factory=dict)  #: plant parameter overrides
    #: designs too stiff for the fixed-step path: ``flag`` (ranked last) or ``implicit``
    #: (integrated by the simulator's implicit fallback: minutes per design)
    stiff: str = "flag"

    def road_stack(self):
        """The roads as one stacked pytree (leading axis R = len(roads))."""
        return stack_roads([make_road(r, seed=self.road_seed, speed=self.speed) for r in self.roads])


def _record_from_solve(eps: float, rho: float, solved) -> dict:
    """A record of one point from its solve result (a dict or a :class:`TaskFailure`)."""
    rec = {"eps": float(eps), "rho": float(rho), "log10_rho": math.log10(rho), "status": "",
           "reason": "", "gamma": math.nan, "solve_time": math.nan, "K": None}
    if isinstance(solved, TaskFailure):
        rec.update(status=solved.kind, reason=solved.reason)
        return rec
    rec["gamma"] = float(solved.get("gamma", math.nan))
    rec["solve_time"] = float(solved.get("solve_time", math.nan))
    reason = solved.get("reason") or solved.get("status") or ""
    K = solved.get("K")
    if not solved.get("feasible"):
        rec.update(status="infeasible", reason=reason or "LMIs infeasible")
    elif not solved.get("verified"):
        rec.update(status="unverified", reason=reason or "certificate failed the eigenvalue check")
    elif K is None or np.shape(K) != (2, 6):
        rec.update(status="error", reason=f"synthesis returned gains of shape {np.shape(K)}")
    else:
        rec.update(status=OK, K=np.asarray(K, dtype=float))
    return rec


def simulate_records(records: list[dict], setup: SimSetup) -> None:
    """Simulate every ``ok`` record in ONE batched call and store metrics in place.

    Metrics are means over the roads; ``rms_accel@ROAD`` per road.  A run invalid on any road
    turns its record ``invalid`` with the flags' reason; its metrics stay NaN in its own row.
    """
    idx = [i for i, r in enumerate(records) if r["status"] == OK]
    for r in records:
        for name in RECORD_METRICS:
            r.setdefault(name, math.nan)
        for road in setup.roads:
            r.setdefault(f"rms_accel@{road}", math.nan)
    if not idx:
        return
    K = np.stack([records[i]["K"] for i in idx])
    m = simulate_batch(plant_params(setup.plant or None), K, setup.road_stack(), setup.duration,
                       setup.dt, road_batched=True, stiff=setup.stiff)  # arrays (R, N)
    flags = np.bitwise_or.reduce(np.asarray(m.flags), axis=0)
    valid = np.asarray(m.valid).all(axis=0)
    for j, i in enumerate(idx):
        r = records[i]
        for name in RECORD_METRICS:
            r[name] = float(np.mean(np.asarray(getattr(m, name))[:, j]))
        for k, road in enumerate(setup.roads):
            r[f"rms_accel@{road}"] = float(np.asarray(m.rms_accel)[k, j])
        if not valid[j]:
            bad = [road for k, road in enumerate(setup.roads) if not m.valid[k, j]]
            r.update(status="invalid", reason=f"{flag_reason(int(flags[j]))} (road {', '.join(bad)})")


def evaluate_points(points: np.ndarray, pool: SolvePool, setup: SimSetup, synth=synthesize,
                    options: dict | None = None, on_solved=None) -> list[dict]:
    """Records of design points ``points`` ``(N, 2)`` = (ε, ρ_p), in order.

    Solves fan out over ``pool``; then the ``ok`` designs are simulated in one batch.
    ``on_solved(i)`` is called as each solve finishes (progress).
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    opts = dict(options or {})
    solved = pool.map(solve_task, [(synth, e, r, opts) for e, r in points], on_done=on_solved)
    records = [_record_from_solve(e, r, s) for (e, r), s in zip(points, solved)]
    simulate_records(records, setup)
    return records


#: Limits a ranked design must respect: name -> (record metric, unit).
LIMITS = {"max_force": ("max_force", "N"), "max_saturation": ("saturation_fraction", ""),
          "max_deflection": ("max_deflection", "m")}


def apply_limits(records: list[dict], limits: dict | None) -> None:
    """Turn ``ok`` records that exceed a limit (e.g. ``{"max_force": 800}``) into
    ``constrained``, reason stated; they are then ranked last like every unranked record."""
    for name, bound in (limits or {}).items():
        metric, unit = LIMITS[name]
        for r in records:
            if r["status"] == OK and r[metric] > bound:
                r.update(status="constrained", reason=f"{metric} {r[metric]:.4g} {unit} > limit {bound:g} {unit}".replace("  ", " "))


#: Objective value given to unranked records (pymoo needs finite numbers).
PENALTY = 1e6


def objectives(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """pymoo arrays: F ``(N, 2)`` = (RMS accel [m/s²], saturation fraction), G ``(N, 1)``.

    ``ok`` records: G = 0.  Others: F = PENALTY, G = 1, so constraint domination ranks them
    after every ``ok`` design.
    """
    F = np.full((len(records), 2), PENALTY)
    G = np.ones((len(records), 1))
    for i, r in enumerate(records):
        if r["status"] == OK:
            F[i] = (r["rms_accel"], r["saturation_fraction"])
            G[i] = 0.0
    return F, G


def baseline_metrics(setup: SimSetup, presets=("paper24",)) -> dict[str, dict]:
    """Passive, skyhook and published-gain metrics on the road set (means over roads).

    Passive and skyhook have no saturation: their ``saturation_fraction`` is NaN.
    """
    from jaxsusp.controllers import load_gains, make_controller
    from jaxsusp.roads import make_road
    from jaxsusp.simulate import simulate

    p = plant_params(setup.plant or None)
    out: dict[str, dict] = {}
    for name in ("passive", "skyhook"):
        ms = [simulate(p, make_controller(name), make_road(r, seed=setup.road_seed, speed=setup.speed),
                       setup.duration, setup.dt)[0] for r in setup.roads]
        out[name] = {k: float(np.mean([float(getattr(m, k)) for m in ms])) for k in ("rms_accel", "max_force")}
        out[name]["saturation_fraction"] = math.nan
    if presets:
        K = np.stack([load_gains(n) for n in presets])
        m = simulate_batch(p, K, setup.road_stack(), setup.duration, setup.dt, road_batched=True)
        for j, name in enumerate(presets):
            out[name] = {k: float(np.mean(np.asarray(getattr(m, k))[:, j]))
                         for k in ("rms_accel", "saturation_fraction", "max_force")}
    return out
