"""Run-directory files, each written atomically (write to a temporary file, fsync, rename).

A run directory holds ``checkpoint.pkl`` (the GA's complete state after the last finished
generation: the pickled pymoo algorithm with its random generator, every record, the
configuration), ``designs.csv`` (every evaluation), ``best.json``, ``metadata.json`` and the
Pareto plot.  A crash at any moment leaves the previous complete version of each file.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import pickle
import tempfile
from pathlib import Path

import numpy as np

from jaxsusp.errors import InputError

CHECKPOINT = "checkpoint.pkl"
CHECKPOINT_VERSION = 1


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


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


def write_csv(path: str | Path, header: list[str], rows: list[list]) -> Path:
    """A CSV file, atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return write_atomic(path, buf.getvalue())


def write_json(path: str | Path, obj) -> Path:
    """A JSON file (NaN written as null), atomically."""
    return write_atomic(path, json.dumps(_nan_to_none(obj), indent=2, allow_nan=False) + "\n")


def nan_to_none(v):
    """``v`` with every non-finite float (nested in dicts, lists, arrays) replaced by None."""
    return _nan_to_none(v)


def _nan_to_none(v):
    if isinstance(v, dict):
        return {k: _nan_to_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_nan_to_none(x) for x in v]
    if isinstance(v, np.ndarray):
        return _nan_to_none(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
