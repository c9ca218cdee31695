"""Run-directory files, each written atomically (write to a temporary file, fsync, rename).

A run directory holds ``checkpoint.pkl`` (the GA's complete state after the last finished
generation: the pickled pymoo algorithm with its random generator, every record, the
configuration), ``designs.csv`` (every evaluation), ``best.json``, ``metadata.json`` and the
Pareto plot.  A crash at any moment leaves the previous complete version of each file.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np

from jaxsusp.errors import InputError
from jaxsusp.io import nan_to_none, write_atomic, write_csv, write_json  # noqa: F401 (re-exported)

CHECKPOINT = "checkpoint.pkl"
CHECKPOINT_VERSION = 1


def save_checkpoint(run_dir: str | Path, state: dict) -> Path:
    """Pickle ``state`` (a dict) as the run's checkpoint, atomically."""
    payload = {"version": CHECKPOINT_VERSION, **state}
    return write_atomic(Path(run_dir) / CHECKPOINT, pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))


def load_checkpoint(run_dir: str | Path) -> dict:
    """The state saved by :func:`save_checkpoint`; :class:`InputError` if there is none."""
    path = Path(run_dir) / CHECKPOINT
    if not Path(run_dir).is_dir():
        raise InputError(f"--resume {run_dir}: no such directory")
    if not path.is_file():
        raise InputError(f"--resume {run_dir}: no {CHECKPOINT} in it (nothing to resume)")
    try:
        state = pickle.loads(path.read_bytes())
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad checkpoint
        raise InputError(f"--resume {run_dir}: {CHECKPOINT} cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise InputError(f"--resume {run_dir}: {CHECKPOINT} has an unknown format")
    return state


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


def records_table(records: list[dict]) -> tuple[list[str], list[list]]:
    """Header and rows of designs.csv: scalars of each record, gains as K1_1..K2_6."""
    keys: list[str] = []
    for r in records:
        keys += [k for k in r if k != "K" and k not in keys]
    header = keys + [f"K{i}_{j}" for i in (1, 2) for j in range(1, 7)]
    rows = []
    for r in records:
        K = r.get("K")
        gains = list(np.ravel(K)) if K is not None else [None] * 12
        rows.append([_cell(r.get(k)) for k in keys] + [_cell(float(g)) if g is not None else "" for g in gains])
    return header, rows


