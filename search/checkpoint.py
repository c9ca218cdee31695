"""Run-directory files, each written atomically (write to a temporary file, fsync, rename).

A search's run directory holds ``checkpoint.json`` (the GA's complete state after the last finished
generation, as data: the configuration, every record, and the NSGA-II state — population
genes, objectives, constraints, ranks and crowding, the generation and evaluation counters
and the random generator's state), ``designs.csv`` (every evaluation), ``best.json``,
``validation.*``, ``metadata.json`` and the Pareto plot.  A crash at any moment leaves the
previous complete version of each file.  Opening a checkpoint runs no code (it is JSON), and
its format is versioned, so that a library upgrade cannot strand a run silently.  A grid's
holds ``grid_checkpoint.json`` (its configuration and the records of the cells done, after
each chunk) beside ``grid.csv``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from jaxsusp.errors import InputError
from jaxsusp.io import (json_default, nan_to_none, read_checkpoint, write_atomic, write_csv,  # noqa: F401 (re-exported)
                        write_json)

CHECKPOINT = "checkpoint.json"
CHECKPOINT_VERSION = 2
_KEYS = ("version", "config", "records", "generation", "algorithm")


def _dumps(payload: dict) -> str:
    """A checkpoint's text.  Numpy values go through json's hook, not a plain copy made first:
    a search rewrites its checkpoint after every generation with every record so far (2520
    records, 4.1 MB: 0.094–0.097 s against 0.138–0.150 s with the copy, the same bytes)."""
    return json.dumps(payload, default=json_default) + "\n"


def save_checkpoint(run_dir: str | Path, state: dict) -> Path:
    """Write ``state`` (config, records, generation, algorithm: all data) atomically."""
    return write_atomic(Path(run_dir) / CHECKPOINT, _dumps({"version": CHECKPOINT_VERSION, **state}))


def load_checkpoint(run_dir: str | Path) -> dict:
    """The state saved by :func:`save_checkpoint`; :class:`InputError` (one line, the folder
    untouched) if there is none, it is corrupted, or its format version is unknown."""
    state = read_checkpoint(run_dir, CHECKPOINT, CHECKPOINT_VERSION)
    missing = [k for k in _KEYS if k not in state]
    gen = state.get("generation")
    if missing or isinstance(gen, bool) or not isinstance(gen, int) or gen < 0 \
            or not isinstance(state.get("records"), list) or not isinstance(state.get("algorithm"), dict) \
            or not isinstance(state.get("config"), dict) or not isinstance(state["config"].get("generations"), int):
        raise InputError(f"--resume {run_dir}: {CHECKPOINT} is incomplete or corrupted"
                         + (f" (missing {', '.join(missing)})" if missing else ""))
    _restore_gains(state["records"], run_dir, CHECKPOINT)
    return state


GRID_CHECKPOINT = "grid_checkpoint.json"
GRID_CHECKPOINT_VERSION = 1


def save_grid_checkpoint(run_dir: str | Path, config: dict, records: list[dict]) -> Path:
    """A grid's configuration and the records of the cells done so far, atomically (data)."""
    payload = {"version": GRID_CHECKPOINT_VERSION, "config": config, "records": records}
    return write_atomic(Path(run_dir) / GRID_CHECKPOINT, _dumps(payload))


def load_grid_checkpoint(run_dir: str | Path) -> dict:
    """What :func:`save_grid_checkpoint` wrote; :class:`InputError` (one line) otherwise."""
    state = read_checkpoint(run_dir, GRID_CHECKPOINT, GRID_CHECKPOINT_VERSION)
    if not isinstance(state.get("config"), dict) or not isinstance(state.get("records"), list):
        raise InputError(f"--resume {run_dir}: {GRID_CHECKPOINT} is incomplete or corrupted")
    _restore_gains(state["records"], run_dir, GRID_CHECKPOINT)
    return state


def _restore_gains(records: list, run_dir, name: str) -> None:
    """Records' gains back to (2, 6) arrays, in place; InputError for a corrupted record."""
    for i, r in enumerate(records):
        if not isinstance(r, dict):
            raise InputError(f"--resume {run_dir}: {name} record {i} is not an object (corrupted)")
        if r.get("K") is not None:
            try:
                r["K"] = np.asarray(r["K"], dtype=float).reshape(2, 6)
            except (TypeError, ValueError):
                raise InputError(f"--resume {run_dir}: {name} record {i} has no (2, 6) gains "
                                 "(corrupted)") from None


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


def records_table(records: list[dict]) -> tuple[list[str], list[list]]:
    """Header and rows of designs.csv: scalars of each record, gains as K1_1..K2_6."""
    seen: dict = {}  # the records' keys in order of first appearance (a list's `in` was O(N·k²))
    for r in records:
        seen.update(dict.fromkeys(r))
    seen.pop("K", None)
    keys = list(seen)
    header = keys + [f"K{i}_{j}" for i in (1, 2) for j in range(1, 7)]
    rows = []
    no_gains = [""] * 12
    for r in records:
        K = r.get("K")
        gains = no_gains if K is None else [_cell(g) for g in np.asarray(K, dtype=float).ravel().tolist()]
        rows.append([_cell(r.get(k)) for k in keys] + gains)
    return header, rows


