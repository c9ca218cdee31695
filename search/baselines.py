"""Baselines and validation: passive, skyhook and the paper's gains on a scenario set, and
the re-simulation of a search's non-dominated designs on held-out scenarios.

A *summary* (one dict per controller) holds, per scenario, the W_k RMS and the metrics the
envelope constrains, and over the set :func:`search.evaluate.set_metrics` (means, and the
worst scenario for peaks),
the worst saturation and certificate violation, and whether every envelope constraint holds.

The baselines depend only on the scenario set, the step, the envelope and the code, so
:func:`baseline_summaries` keeps them beside the stored programs
(:func:`jaxsusp.programs.cache_dir`) and a later search on the same set reads them back
instead of simulating them again.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import jax
import numpy as np

from jaxsusp import programs
from jaxsusp.controllers import PRESETS, Passive, Skyhook, load_gains
from jaxsusp.io import write_atomic
from .evaluate import EvalSetup, Envelope, envelope_margins, set_metrics

PER_SCENARIO = ("wk_rms_accel", "rms_accel", "rms_tyre_ratio", "saturation_fraction", "cert_violation",
                "max_force", "max_deflection", "peak_tyre_load", "road_energy", "valid")


def _summary(m, j: int, sset, envelope: Envelope, margins: np.ndarray) -> dict:
    """Summary of member ``j`` of metrics ``m`` (arrays (S, N)) on scenario set ``sset``;
    ``margins`` (C, S, N) from :func:`search.evaluate.envelope_margins`."""
    out = set_metrics(m, j)
    g = margins[:, :, j]  # (C, S)
    names = envelope.names()
    per = {}
    for s, sc in enumerate(sset):
        row = {k: (bool(np.asarray(getattr(m, k))[s, j]) if k == "valid" else float(np.asarray(getattr(m, k))[s, j]))
               for k in PER_SCENARIO}
        row["fails"] = ([] if row["valid"] else ["invalid run"]) + [n for n, v in zip(names, g[:, s]) if v > 0]
        per[sc.name] = row
    out["scenarios"] = per
    out["worst_saturation"] = max(r["saturation_fraction"] for r in per.values())
    out["worst_cert_violation"] = max(r["cert_violation"] for r in per.values())
    out["envelope_met"] = all(not r["fails"] for r in per.values())
    return out


def ideal_force_summary(ctrl, setup: EvalSetup) -> dict:
    """Summary of an ideal-force baseline (no voltage: saturation 0, certificate not applicable)."""
    from jaxsusp.metrics import Metrics
    from jaxsusp.scenarios import simulate_controller

    sset = setup.scenario_set()
    # all scenarios in one call: with one call per scenario and controller the baselines of
    # both sets took 1.91-1.92 s against 0.57-0.61 s (2-core CPU, 2026-12-22)
    m = simulate_controller(sset, ctrl, setup.dt)
    m = Metrics(*(np.asarray(v)[:, None] for v in m))  # (S, 1): one member
    return _summary(m, 0, sset, setup.envelope, envelope_margins(m, sset, setup.envelope))


def gains_summaries(K: np.ndarray, eps: np.ndarray, setup: EvalSetup) -> list[dict]:
    """Summaries of N PDC gain sets ``K`` (N, 2, 6) designed at sectors ``eps`` (N,)."""
    from jaxsusp.scenarios import simulate_scenarios

    sset = setup.scenario_set()
    m = simulate_scenarios(sset, K, eps=eps, dt=setup.dt, stiff="implicit")
    g = envelope_margins(m, sset, setup.envelope)
    return [_summary(m, j, sset, setup.envelope, g) for j in range(len(K))]


def baseline_summaries(setup: EvalSetup, presets=("paper24",)) -> dict[str, dict]:
    """Passive, skyhook and published gains (each at its own ε) on the setup's scenario set,
    read back from the cache when these baselines were simulated before (same scenarios, step,
    envelope, presets and code).  Why: a search's baselines on its two sets took 3.8 s of the
    demo's 31 s, the same every run; read back, the demo's search took 24.1–27.3 s wall against
    25.5–29.2 s (2-core CPU, 2026-12-25, three interleaved pairs)."""
    path = _stored_path(setup, presets)
    if path is not None:
        try:
            got = json.loads(path.read_text())
            if isinstance(got, dict) and set(got) == {"passive", "skyhook", *presets}:
                return got
        except (OSError, ValueError):  # none yet, or damaged: simulate them again
            pass
    out = simulate_baselines(setup, presets)
    if path is not None:
        try:
            write_atomic(path, json.dumps(out))  # NaN kept as NaN, floats exactly (repr)
        except (OSError, TypeError, ValueError):  # the cache only saves time
            pass
    return out


def _stored_path(setup: EvalSetup, presets) -> Path | None:
    """Where the baselines of ``setup`` are kept (None when the program cache is off): keyed by
    the scenarios (roads, horizons, plants, labels), dt, the envelope, the presets' gains and
    sectors, the source of ``jaxsusp`` and of this package, and the platform and device count
    (the batches' sharding, hence their rounding)."""
    where = programs.cache_dir()
    if where is None:
        return None
    h = hashlib.sha256()
    for part in (programs.source_digest(), _search_digest(), repr(setup.scenario_set().scenarios),
                 repr(float(setup.dt)), repr(dataclasses.astuple(setup.envelope)),
                 repr([(n, PRESETS[n]["eps"], load_gains(n).tolist()) for n in presets]),
                 f"{jax.default_backend()} {jax.device_count()}"):
        h.update(part.encode() + b"\0")
    return where / f"baselines-{h.hexdigest()[:40]}.json"


@functools.cache
def _search_digest() -> str:
    """A digest of this package's source (the summaries are computed here)."""
    return programs.files_digest(Path(__file__).resolve().parent)


def simulate_baselines(setup: EvalSetup, presets=("paper24",)) -> dict[str, dict]:
    """:func:`baseline_summaries`, always simulated."""
    out = {"passive": ideal_force_summary(Passive(), setup), "skyhook": ideal_force_summary(Skyhook(), setup)}
    if presets:
        K = np.stack([load_gains(n) for n in presets])
        eps = np.array([PRESETS[n]["eps"] for n in presets])
        out.update(zip(presets, gains_summaries(K, eps, setup)))
    return out
