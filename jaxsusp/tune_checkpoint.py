"""A tuning run's checkpoint as data: ``DIR/tune_checkpoint.json``, format version 1.

It holds the configuration — the scenario sets themselves, not the names of their files, so a
file edited since cannot change a resumed run — the start gains, and the loop's state after
the last finished step: the current and the last kept point (normalised LMI variables, gains,
γ, RK4 substeps), Adam's state and the last gradient (typed arrays), the trust fraction, the
counters and the history.  The loop draws no random numbers, so that is all of it.

Opening it runs no code (it is JSON, never a pickle), floats round-trip exactly (Python's
``repr``), and a wrong version or a damaged file is an :class:`~jaxsusp.errors.InputError`
with one line.  The command removes the file once every result is written: a checkpoint in
a folder means a run that did not finish.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import read_checkpoint, write_atomic

TUNE_CHECKPOINT = "tune_checkpoint.json"
VERSION = 1
_KEYS = ("version", "kind", "config", "start", "validation", "loop")
#: dtypes a saved array may have (optax's states: float64 moments, int32 counts, bool flags).
_DTYPES = ("float64", "float32", "int64", "int32", "bool")


def tree_data(tree) -> list[dict]:
    """The leaves of a pytree of arrays as ``[{"dtype", "shape", "data"}]`` (flat lists)."""
    import jax

    out = []
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        out.append({"dtype": a.dtype.name, "shape": list(a.shape), "data": a.ravel().tolist()})
    return out


def tree_from_data(template, data: list[dict]):
    """The pytree shaped like ``template`` with the leaves of ``data`` (dtype and shape checked)."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree_util.tree_flatten(template)
    if not isinstance(data, list) or len(data) != len(leaves):
        raise ValueError(f"{len(leaves)} arrays expected")
    new = []
    for ref, d in zip(leaves, data):
        ref = np.asarray(ref)
        if d["dtype"] not in _DTYPES or d["dtype"] != ref.dtype.name or list(d["shape"]) != list(ref.shape):
            raise ValueError(f"array {d['dtype']}{d['shape']} where {ref.dtype.name}{list(ref.shape)} belongs")
        new.append(jnp.asarray(np.asarray(d["data"], dtype=d["dtype"]).reshape(ref.shape)))
    return jax.tree_util.tree_unflatten(treedef, new)


def _point_data(pt) -> dict:
    return {"X": {k: np.asarray(v).tolist() for k, v in pt.X.items()}, "K": np.asarray(pt.K).tolist(),
            "gamma": float(pt.gamma), "sub": int(pt.sub)}


def _point(d: dict):
    import jax.numpy as jnp

    from .tune import Point

    X = {k: jnp.asarray(np.asarray(d["X"][k], dtype=float).reshape(shape)) for k, shape in
         (("Q", (6, 6)), ("Y", (2, 6)))}
    return Point(X, np.asarray(d["K"], dtype=float).reshape(2, 6), float(d["gamma"]), int(d["sub"]))


def loop_state(next_step: int, s, res, coords) -> dict:
    """The tuning loop's state before step ``next_step`` (``s``: its ``_Search``) as data."""
    pt, loss, ride, g, st = s.last
    return {"step": int(next_step), "coords": {"s": np.asarray(coords.s).tolist(), "c_y": float(coords.c_y)},
            "gamma0": res.gamma0, "start_loss": float(res.start_loss), "rejected": int(res.rejected),
            "retracted": int(res.retracted), "envelope_refused": int(res.envelope_refused),
            "history": res.history, "trust": float(s.trust),
            "moved": bool(s.moved), "cur": _point_data(s.cur), "opt_state": tree_data(s.state),
            "last": {"point": _point_data(pt), "loss": float(loss), "ride": list(ride), "grad": tree_data(g),
                     "opt_state": tree_data(st)}}


def restore_loop(state: dict, opt, res, steps: int):
    """(next step, coords, ``_Search``) from :func:`loop_state`'s data; ``res`` gets the
    counters and history back.  :class:`InputError` if the state is damaged."""
    from .tune import _Search
    from .tune_loss import Coords

    try:
        k = state["step"]
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= steps:
            raise ValueError(f"step {k!r} outside 1..{steps}")
        coords = Coords(np.asarray(state["coords"]["s"], dtype=float).reshape(6), float(state["coords"]["c_y"]))
        cur, last = _point(state["cur"]), _point(state["last"]["point"])
        template = opt.init(cur.X)
        s = _Search(cur, tree_from_data(template, state["opt_state"]))
        s.last = (last, float(state["last"]["loss"]), [float(v) for v in state["last"]["ride"]],
                  tree_from_data(cur.X, state["last"]["grad"]), tree_from_data(template, state["last"]["opt_state"]))
        s.trust, s.moved = float(state["trust"]), bool(state["moved"])
        res.gamma0 = None if state["gamma0"] is None else float(state["gamma0"])
        res.start_loss, res.rejected, res.retracted = float(state["start_loss"]), int(state["rejected"]), \
            int(state["retracted"])
        res.envelope_refused = int(state.get("envelope_refused", 0))
        if not isinstance(state["history"], list) or len(state["history"]) != k:
            raise ValueError("history does not match the step")
        res.history = list(state["history"])
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise InputError(f"the tune checkpoint's loop state is corrupted ({type(e).__name__}: {e})") from None
    return k, coords, s


def config_data(cfg, train) -> dict:
    """A :class:`~jaxsusp.tune.TuneConfig` as data, its training set ``train`` written out."""
    from dataclasses import asdict

    d = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    d.update(scenarios=train.as_dict(), weights=asdict(cfg.weights),
             envelope=None if cfg.envelope is None else asdict(cfg.envelope))
    return d


def scenario_set_from_data(d: dict):
    """The :class:`~jaxsusp.scenarios.ScenarioSet` that ``ScenarioSet.as_dict`` wrote."""
    from .scenarios import ScenarioSet, scenario

    return ScenarioSet(str(d["name"]), tuple(scenario(str(s["road"]), s["duration"], str(s["label"]),
                                                      plant=dict(s["plant"])) for s in d["scenarios"]))


def config_from_data(d: dict):
    """Inverse of :func:`config_data`."""
    from .envelope import Envelope
    from .tune import TuneConfig
    from .tune_loss import Weights

    env = d.get("envelope")  # absent: a checkpoint written before the tuner held the envelope
    return TuneConfig(**{**d, "scenarios": scenario_set_from_data(d["scenarios"]), "weights": Weights(**d["weights"]),
                         "envelope": None if env is None else Envelope(**env)})


def save_tune_checkpoint(run_dir: str | Path, payload: dict) -> Path:
    """Write ``payload`` (config, start, validation, loop: all data) atomically."""
    return write_atomic(Path(run_dir) / TUNE_CHECKPOINT,
                        json.dumps({"version": VERSION, "kind": "tune", **payload}) + "\n")


def load_tune_checkpoint(run_dir: str | Path) -> dict:
    """The payload of :func:`save_tune_checkpoint` with its configuration rebuilt (``cfg``, a
    TuneConfig; ``K0`` (2, 6); ``valid``, a ScenarioSet or None).  :class:`InputError`, one line
    and the folder untouched, when there is none, it is damaged or of an unknown version."""
    from .controllers import gains_array

    state = read_checkpoint(run_dir, TUNE_CHECKPOINT, VERSION, kind="tune")
    missing = [k for k in _KEYS if k not in state]
    try:
        if missing:
            raise KeyError(", ".join(missing))
        state["cfg"] = config_from_data(state["config"])
        state["K0"] = gains_array(*state["start"]["K"])
        state["from"] = str(state["start"]["from"])
        state["valid"] = None if state["validation"] is None else scenario_set_from_data(state["validation"])
        if state["loop"] is not None and not isinstance(state["loop"], dict):
            raise TypeError("loop is not an object")
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as e:
        raise InputError(f"--resume {run_dir}: {TUNE_CHECKPOINT} is incomplete or corrupted "
                         f"({type(e).__name__}: {e})") from None
    return state
