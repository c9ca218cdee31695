"""Traced programs kept on disk across processes (``jax.export``), beside the compiled ones.

JAX's persistent compilation cache (:func:`jaxsusp.configure`) saves compiling, but every new
process still traces each program again: the simulator's vmapped rollout took 0.6–2 s to
trace per group size, and a warm ``jaxsusp grid`` 40 × 40 spent 5.5 s of its 56 s tracing.
:func:`call` runs a jitted function from its exported StableHLO instead, stored under
``<compilation cache>/programs`` and keyed by everything the trace depends on: the source of
this package, the versions of jax, jaxlib, equinox and numpy, the static arguments, the
dynamic arguments' tree, shapes, dtypes and shardings, the device count and platform, and
float64.  A new process then loads the program (measured: 0.46 s against 1.01 s for a
search group's first call, both with the compiled program cached), and the results are the
same program's.

What the key cannot see is a module constant changed at run time (a test's monkeypatch):
``JAXSUSP_PROGRAM_CACHE=off`` turns this cache off (the test suite does), as does turning off
the compilation cache; ``JAXSUSP_PROGRAM_CACHE=DIR`` keeps the programs in DIR instead.
Anything that fails here (no ``flatbuffers``, a program that does not export, an unreadable
file) runs the function as it is: the cache only saves time.  The LMI engine keeps the
tensors it reads off its formulations in the same folder (:func:`jaxsusp.lmi_affine.extract`).
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from .io import write_atomic

ENV = "JAXSUSP_PROGRAM_CACHE"
_OFF = ("0", "off", "none", "false", "no")
_memo: dict = {}


def cache_dir() -> Path | None:
    """Where programs are kept: ``JAXSUSP_PROGRAM_CACHE`` if it names a directory, else
    ``programs`` in the compilation cache (:func:`jaxsusp.configure`); None when off."""
    request = os.environ.get(ENV, "").strip()
    if request.lower() in _OFF:
        return None
    if request:
        return Path(request).expanduser()
    xla = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    return Path(xla) / "programs" if xla else None


@functools.cache
def source_digest() -> str:
    """A digest of this package's source and of the libraries that trace it."""
    import equinox
    import jaxlib

    h = hashlib.sha256()
    for v in (jax.__version__, jaxlib.__version__, equinox.__version__, np.__version__):
        h.update(v.encode() + b"\0")
    h.update(files_digest(Path(__file__).resolve().parent).encode())
    return h.hexdigest()


def files_digest(root: Path) -> str:
    """A digest of the Python files under ``root``: their paths (relative) and contents."""
    h = hashlib.sha256()
    for path in sorted(Path(root).rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def _leaf_key(v) -> tuple:
    sharding = getattr(v, "sharding", None)
    spec = getattr(sharding, "spec", None)
    dtype = v.dtype if hasattr(v, "dtype") else np.result_type(type(v))  # arrays, or Python scalars
    return (np.shape(v), str(dtype), type(sharding).__name__, str(spec))


_paths: dict = {}


def _path(tree, leaves, statics: dict, name: str) -> Path | None:
    """Where the program for these arguments is stored (None when the cache is off).

    Memoised on the arguments' structure and the process's precision, backend and device
    count: its repr and digest took 0.4 ms a call (the LMI solver's statics hold every block's
    coordinates), 26 calls in a batch of 100 designs.  The memo compares statics by ``==``
    (with their top-level types), the digest by ``repr``: nested values that are equal but
    print apart (1 and 1.0) share a path."""
    where = cache_dir()
    if where is None:
        return None
    try:
        memo = (where, name, tree, tuple((k, type(v), v) for k, v in sorted(statics.items())),
                tuple(_leaf_key(v) for v in leaves), bool(jax.config.jax_enable_x64),
                jax.default_backend(), jax.device_count())
        hash(memo)
    except TypeError:  # an unhashable static: no memo
        memo = None
    if memo is not None and memo in _paths:
        return _paths[memo]
    got = _digest_path(where, tree, leaves, statics, name)
    if memo is not None:
        _paths[memo] = got
    return got


def _digest_path(where: Path, tree, leaves, statics: dict, name: str) -> Path:
    key = hashlib.sha256(repr((
        source_digest(), name, sorted(statics.items()), str(tree), [_leaf_key(v) for v in leaves],
        jax.device_count(), jax.default_backend(), bool(jax.config.jax_enable_x64),
    )).encode()).hexdigest()
    return where / f"{name}-{key[:40]}.jaxexport"


def _stored(fun, tree, leaves, statics: dict, path: Path | None):
    """The jitted call of ``fun``'s program stored at ``path`` (memoised), or None when the
    cache is off (no path) or the program does not export."""
    if path is None:
        return None
    if path not in _memo:
        _memo[path] = _load_or_export(fun, tree, leaves, statics, path)
    return _memo[path]


def call(fun, dynamic: dict, statics: dict, name: str) -> list:
    """``fun(**dynamic, **statics)``'s output leaves (a list), from a stored program if one
    matches; ``fun`` is jitted with ``statics`` static.  ``name`` names the stored files."""
    return bind(fun, dynamic, statics, name)(dynamic)


def bind(fun, dynamic: dict, statics: dict, name: str) -> Callable[[dict], list]:
    """:func:`call` for arguments like ``dynamic`` (the same structure, shapes, dtypes and
    shardings), found once: the function returned runs it on such arguments.

    Why: finding the program keys every argument (shape, dtype, sharding) and the statics, 0.3
    to 0.8 ms a call; the LMI solver calls one program 26 times a batch of 100 designs."""
    leaves, tree = jax.tree_util.tree_flatten(dynamic)
    run = _stored(fun, tree, leaves, statics, _path(tree, leaves, statics, name))
    if run is None:  # off, or it did not export: the function as it is
        return lambda d: jax.tree_util.tree_leaves(fun(**d, **statics))
    return lambda d: list(run(*jax.tree_util.tree_leaves(d)))


def prepare(fun, dynamic: dict, statics: dict, name: str) -> bool:
    """Load the program :func:`call` would run for arguments like ``dynamic`` (same shapes,
    dtypes and shardings; their values are not used), if it is stored, and compile it
    without running it, so that the call later runs at once; True if it did.

    Why: a new process pays each program's load when it first calls it (0.3–0.5 s for a
    simulation program, mostly XLA reading the compiled executable; ``perf`` on one such load
    put about half of XLA's part in rebuilding the optimised HLO module from its proto), which a
    caller that knows what it will run can pay while it waits for something else.  A program not
    stored yet is left to the call: compiling it ahead costs what the call would, and it
    competed with the work it was meant to overlap (measured, the demo's search with empty
    caches: its four simulation programs compiled in 35 s beside the solve workers' first
    compilations (alone, 18 s), and the workers were ready after 72 s instead of 51 s).  Failures
    are ignored: the call would then load it itself."""
    leaves, tree = jax.tree_util.tree_flatten(dynamic)
    try:
        path = _path(tree, leaves, statics, name)
        if path is None or not path.is_file():
            return False
        run = _stored(fun, tree, leaves, statics, path)
        if run is None:
            return False
        run.lower(*leaves).compile()
        return True
    except Exception:  # noqa: BLE001 - only saves time
        return False


def _load_or_export(fun, tree, leaves, statics, path: Path):
    """The jitted call of the stored program at ``path``, exported and written first if
    there is none; None if it cannot be exported."""
    try:
        from jax import export

        if path.is_file():
            try:
                return jax.jit(export.deserialize(bytearray(path.read_bytes())).call)
            except Exception:  # noqa: BLE001 - a damaged or foreign file: export it again
                pass

        def flat(*values):
            return tuple(jax.tree_util.tree_leaves(fun(**jax.tree_util.tree_unflatten(tree, values), **statics)))

        exported = export.export(jax.jit(flat))(*leaves)
        blob = exported.serialize()
    except Exception:  # noqa: BLE001 - no flatbuffers, or a program export refuses
        return None
    try:
        write_atomic(path, blob)  # whole or not at all, whoever writes it at the same time
    except OSError:
        pass
    return jax.jit(exported.call)
