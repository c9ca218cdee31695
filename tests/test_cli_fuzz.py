"""Generated bad values (hypothesis) on every sub-command's numeric options: exit 2, one line
on stderr, nothing on stdout, no file written — checked in-process through ``jaxsusp.cli.main``.

Each option is given a value outside what its help states (non-finite, non-numbers, out of
range, wrong sign, huge); the rest of the command line is valid, so that a value that slipped
through would start real work (and the test would notice the output or the time).
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxsusp.cli import main

GARBAGE = st.sampled_from(["nan", "inf", "-inf", "NaN", "abc", "", "1e", "0x10", "1,2", "1e999", "-1e999"])


def below(lo, *, open_=False):
    """Numbers below lo (or equal to it, for an open bound), as text."""
    v = st.floats(max_value=lo, allow_nan=False, allow_infinity=False, exclude_max=not open_)
    return v.map(repr)


def above(hi, *, open_=False):
    return st.floats(min_value=hi, allow_nan=False, allow_infinity=False, exclude_min=not open_).map(repr)


def non_integer(lo):
    return st.floats(min_value=lo + 0.01, max_value=1e6, allow_nan=False).filter(lambda x: x != int(x)).map(repr)


G = Path(__file__).parent / "data" / "short_scenarios.json"
#: (command line before the option, the option, strategy of bad values)
CASES = [
    (["simulate", "--road", "paper"], "--duration", GARBAGE | below(0.0, open_=True) | above(1e7)),
    (["simulate", "--road", "paper"], "--dt", GARBAGE | below(0.0, open_=True)),
    (["design", "--rho", "1e-5"], "--eps", GARBAGE | below(0.0, open_=True) | above(1.0, open_=True)),
    (["design", "--eps", "0.5"], "--rho", GARBAGE | below(0.0, open_=True)),
    (["design", "--eps", "0.5", "--rho", "1e-5"], "--delta", GARBAGE | below(0.0)),
    (["certify", "--gains", "paper24", "--rho", "1e-5"], "--eps", GARBAGE | below(0.0, open_=True)
     | above(1.0, open_=True)),
    (["search", "--scenarios", str(G)], "--population", GARBAGE | below(2) | above(4097) | non_integer(2)),
    (["search", "--scenarios", str(G)], "--generations", GARBAGE | below(1) | non_integer(1)),
    (["search", "--scenarios", str(G)], "--seed", GARBAGE | below(0) | non_integer(0)),
    (["grid", "--scenarios", str(G)], "--n-eps", GARBAGE | below(1) | above(1001) | non_integer(1)),
    (["grid", "--scenarios", str(G)], "--delta", GARBAGE | below(0.0) | above(100.0)),
    (["tune", "--from", "paper24", "--eps", "0.516", "--rho", "3.98e-5"], "--steps", GARBAGE | below(0)
     | non_integer(0)),
    (["tune", "--from", "paper24", "--eps", "0.516", "--rho", "3.98e-5"], "--lr", GARBAGE | below(0.0, open_=True)),
    (["bode", "--gains", "paper24"], "--points", GARBAGE | below(2) | non_integer(2)),
]


def _run(argv, cwd):
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        os.chdir(old)
    return rc, out.getvalue(), err.getvalue()


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_bad_numbers_on_every_command_exit_2_one_line_nothing_written(data, tmp_path):
    head, option, values = data.draw(st.sampled_from(CASES), label="case")
    value = data.draw(values, label="value")
    tmp_path = Path(tempfile.mkdtemp(dir=tmp_path))  # one folder per example
    out_dir = tmp_path / "out"
    extra = ["--out", str(out_dir)] if head[0] in ("search", "grid", "tune") else []
    argv = [*head, *extra, option, value] if not value.startswith("-") else [*head, *extra, f"{option}={value}"]
    rc, out, err = _run(argv, tmp_path)
    assert rc == 2, (argv, out[-300:], err[-300:])
    assert out == "" and len(err.strip().splitlines()) == 1 and err.startswith("jaxsusp: error:"), (argv, err)
    assert not out_dir.exists() or not any(out_dir.iterdir()), (argv, list(out_dir.iterdir()))
