"""Result files, each written atomically, and the run directory's lock.

A file is written to a temporary ``.NAME.XXXX.part`` in the same folder, fsync-ed and renamed:
a crash (even SIGKILL) at any moment leaves the previous complete version of a file, never half
of a new one.  Files get the user's normal permissions (the umask), like any file the user
creates.  :func:`run_lock` makes one run at a time own an output directory (search, grid and
tune alike); :func:`track_given` and :func:`refuse_on_resume` let a resumed run refuse the
options that would change it.
"""

from __future__ import annotations

import argparse
import csv
import errno
import fcntl
import functools
import io
import json
import math
import os
import socket
import sys
import tempfile
from pathlib import Path

import numpy as np


#: Suffix of :func:`write_atomic`'s temporary files (what a kill in mid-write leaves behind).
TEMP_SUFFIX = ".part"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def json_default(v):
    """``json.dumps``'s ``default`` hook for what it cannot write itself: an array as a list, a
    numpy scalar as a Python one (NaN/inf kept as they are: Python's json writes and reads them
    back exactly); anything else is a TypeError."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def nan_to_none(v):
    """``v`` with every non-finite float (nested in dicts, lists, arrays) replaced by None."""
    if isinstance(v, dict):
        return {k: nan_to_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [nan_to_none(x) for x in v]
    if isinstance(v, np.ndarray):
        return nan_to_none(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_json(path: str | Path, obj) -> Path:
    """A JSON file (NaN written as null), atomically."""
    return write_atomic(path, json.dumps(nan_to_none(obj), indent=2, allow_nan=False) + "\n")


def write_csv(path: str | Path, header: list[str], rows: list[list]) -> Path:
    """A CSV file, atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return write_atomic(path, buf.getvalue())


def read_checkpoint(run_dir: str | Path, name: str, version: int, **marks) -> dict:
    """A run directory's JSON checkpoint ``name`` as a dict, or :class:`~jaxsusp.errors.InputError`
    (one line, nothing touched) when the folder or the file is missing, the file cannot be
    parsed, or its ``version`` (and any other ``marks``, e.g. ``kind="tune"``) is not this one's.
    The callers check their own keys."""
    from .errors import InputError

    path = Path(run_dir) / name
    if not Path(run_dir).is_dir():
        raise InputError(f"--resume {run_dir}: no such directory")
    if not path.is_file():
        raise InputError(f"--resume {run_dir}: no {name} in it (nothing to resume)")
    try:
        state = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise InputError(f"--resume {run_dir}: {name} cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("version") != version or any(
            state.get(k) != v for k, v in marks.items()):
        got = state.get("version") if isinstance(state, dict) else None
        raise InputError(f"--resume {run_dir}: {name} has format version {got!r}, "
                         f"this jaxsusp reads version {version}")
    return state


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """A matplotlib figure as PNG, atomically; the figure is closed."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return write_atomic(path, buf.getvalue())


def prepare_out_dir(path: str | Path, what: str = "--out") -> Path:
    """Create an output directory, or raise :class:`~jaxsusp.errors.InputError` naming why it
    cannot be used (a file is there, or it cannot be written): checked before any work."""
    from .errors import InputError

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{what} {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".jaxsusp-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"{what} {out}: cannot write there ({e.strerror})") from None
    return out


# --- the run directory's lock ------------------------------------------------------------

LOCK_NAME = ".jaxsusp.lock"


def _note(msg: str) -> None:
    print(f"jaxsusp: note: {msg}", file=sys.stderr)


def _read_holder(fd: int) -> dict:
    """The lock file's record of its holder ({} when empty or unreadable)."""
    try:
        d = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _pid_alive(pid) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


class RunLock:
    """An output directory held by this process (a POSIX record lock on ``DIR/.jaxsusp.lock``).

    The kernel drops the lock when its process ends, however it ends (SIGKILL included), and
    a fork does not inherit it, so solver worker processes never hold a directory.  Release
    (or leaving the ``with`` block) removes the lock file, so a finished run leaves the folder
    as it found it.
    """

    def __init__(self, path: Path, fd: int):
        self.path, self.fd = path, fd

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.path)
        except OSError:
            pass
        finally:
            os.close(self.fd)  # closing drops the record lock
            self.fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def run_lock(out_dir: str | Path, what: str = "--out", note=_note) -> RunLock:
    """Take ``out_dir`` (an existing directory) for this run, before any work.

    Another live run holding it: :class:`~jaxsusp.errors.InputError` naming its PID.  A lock
    left by a run that is gone (killed) is taken over, with a ``note``; the temporary files
    its writes left half-done (``.*.part``) are removed then, since no one else writes there.
    """
    from .errors import InputError

    path = Path(out_dir) / LOCK_NAME
    for _ in range(20):  # retried only when the lock file was replaced between open and lock
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise InputError(f"{what} {out_dir}: cannot create its lock file ({e.strerror})") from None
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _read_holder(fd)
            os.close(fd)
            if e.errno not in (errno.EACCES, errno.EAGAIN):
                raise InputError(f"{what} {out_dir}: cannot lock it ({e.strerror})") from None
            who = f"PID {holder.get('pid', '?')} on {holder.get('host', '?')}, since {holder.get('since', '?')}"
            raise InputError(f"{what} {out_dir} is in use by another run ({who}): wait for it, "
                             "or use another directory") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    else:  # pragma: no cover - twenty replacements in a row
        raise InputError(f"{what} {out_dir}: its lock file keeps changing")
    prev = _read_holder(fd)
    if prev.get("pid") is not None and prev.get("pid") != os.getpid():
        gone = "is gone" if not _pid_alive(prev.get("pid")) else "no longer holds it"
        note(f"{what} {out_dir}: took over the lock of PID {prev.get('pid')} (that run {gone})")
    import datetime as _dt

    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "argv": sys.argv[1:]}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
    for tmp in Path(out_dir).glob(f".*{TEMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)
    return RunLock(path, fd)


# --- options given on the command line (for --resume) ------------------------------------

_GIVEN = "_given_options"


@functools.cache
def _tracking(cls):
    class Tracked(cls):
        def __call__(self, parser, namespace, values, option_string=None):
            super().__call__(parser, namespace, values, option_string)
            given = namespace.__dict__.setdefault(_GIVEN, [])
            if self.option_strings[0] not in given:
                given.append(self.option_strings[0])

    Tracked.__name__ = f"Tracked{cls.__name__}"
    return Tracked


def track_given(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make ``parser`` record which options the command line gave (see :func:`given_options`):
    an option given with its default value is still given."""
    for a in parser._actions:
        if a.option_strings and not isinstance(a, argparse._HelpAction):
            a.__class__ = _tracking(type(a))
    return parser


def given_options(args: argparse.Namespace) -> list[str]:
    """The options (first spelling, e.g. ``--population``) the command line gave."""
    return list(vars(args).get(_GIVEN, []))


def refuse_on_resume(args: argparse.Namespace, allowed: tuple[str, ...]) -> None:
    """With ``--resume``: :class:`~jaxsusp.errors.InputError` naming every given option not in
    ``allowed`` (those would change a run that continues as it was configured)."""
    from .errors import InputError

    bad = [o for o in given_options(args) if o not in allowed and o != "--resume"]
    if bad:
        raise InputError(f"--resume continues the run as it was configured: {', '.join(bad)} would change it "
                         f"(with --resume only {', '.join(allowed)} may be given)")
