"""Generated input (hypothesis): every value either parses to a valid object or raises
:class:`~jaxsusp.errors.InputError` — never another exception.

Covered: the number and NAME=VALUE parser, the road grammar (round trip through its label,
refusals), gains files (any JSON, any bytes, any shape), plant parameters, and scenario files.
Each property checks what it accepts against an independent reading (Python's own ``float``,
the grammar's definition, the physical bounds) rather than trusting the parser.  Examples are
kept modest so that the file runs in well under a minute.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from jaxsusp.controllers import PRESETS, load_gains, load_gains_and_sector
from jaxsusp.errors import InputError
from jaxsusp.params import PARAM_NAMES, PlantParams, check_params, plant_params
from jaxsusp.parsing import parse_assignments, parse_number
from jaxsusp.roads import ISO8608_GD0, RoadSpec, parse_road_spec
from jaxsusp.scenarios import MAX_DURATION, ScenarioSet, load_scenarios

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: Any JSON value (what a hand-edited file may hold), big integers and non-finite floats included.
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-10**400, max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=7) | st.dictionaries(st.text(max_size=6), kids, max_size=5),
    max_leaves=30,
)
#: Anything a caller may pass where a number is meant.
NUMBERISH = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(min_value=-10**400, max_value=10**400)
             | st.text(max_size=12) | st.booleans() | st.none()
             | st.sampled_from(["1e308", "-1e309", "nan", "inf", " 3 ", "0x10", "1_000", "2.5", "-0", "", "1e-320"]))


def _independent_float(v):
    """Python's own reading of a number, or None (what parse_number must agree with)."""
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError, OverflowError):
        return None
    return f if math.isfinite(f) else None


@SETTINGS
@given(v=NUMBERISH, lo=st.none() | st.floats(-1e6, 1e6), hi=st.none() | st.floats(-1e6, 1e6),
       positive=st.booleans(), integer=st.booleans())
def test_parse_number_agrees_with_float_or_refuses(v, lo, hi, positive, integer):
    f = _independent_float(v)
    ok = (f is not None and (not integer or f == int(f)) and (not positive or f > 0)
          and (lo is None or f >= lo) and (hi is None or f <= hi))
    try:
        got = parse_number(v, "x", lo=lo, hi=hi, positive=positive, integer=integer)
    except InputError:
        assert not ok
        return
    assert ok and got == f and isinstance(got, int if integer else float)


@SETTINGS
@given(items=st.lists(st.text(max_size=12) | NUMBERISH, max_size=5), numeric=st.booleans())
def test_parse_assignments_parses_or_refuses(items, numeric):
    try:
        out = parse_assignments(items, "--set", numeric=numeric)
    except InputError:
        return
    assert isinstance(out, dict) and all(k and k == k.strip() for k in out)
    names = {str(i).partition("=")[0].strip() for i in items}
    assert set(out) <= names and all(math.isfinite(v) for v in out.values() if numeric)


@SETTINGS
@given(pairs=st.dictionaries(st.from_regex(r"[a-z_][a-z0-9_]{0,8}", fullmatch=True),
                             st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=4))
def test_parse_assignments_round_trips(pairs):
    assert parse_assignments([f"{k}={v!r}" for k, v in pairs.items()]) == pairs


#: Values %g writes without loss (six significant digits), so that a label round-trips.
SIX_DIGITS = st.integers(1, 999999).flatmap(lambda m: st.integers(-6, 3).map(lambda e: float(f"{m}e{e}")))
ROAD_SPECS = (st.just(RoadSpec("paper"))
              | st.builds(lambda c, s, v: RoadSpec("iso", c, s, v), st.sampled_from(sorted(ISO8608_GD0)),
                          st.integers(0, 2**40), SIX_DIGITS)
              | st.builds(lambda h, ln, v: RoadSpec("bump", height=h, length=ln, speed=v), SIX_DIGITS, SIX_DIGITS,
                          SIX_DIGITS))


@SETTINGS
@given(spec=ROAD_SPECS)
def test_road_label_round_trips(spec):
    assert parse_road_spec(spec.label) == spec
    assert parse_road_spec(f"  {spec.label.upper() if spec.kind == 'paper' else spec.label} ") == spec


ROAD_TEXT = st.one_of(
    st.text(max_size=20),
    st.builds(lambda name, parts, at: name + "".join(":" + p for p in parts) + at,
              st.sampled_from(["paper", "iso-a", "iso-C", "iso-Z", "iso-", "bump", "BUMP", "iso-CC", "sine"]),
              st.lists(st.sampled_from(["1", "-1", "0", "2.5", "x", "", "nan", "1e999", "0.01", "99999999999"]),
                       max_size=3),
              st.sampled_from(["", "@", "@20", "@0", "@-3", "@inf", "@abc", "@1e-3", "@20@3"])),
)


@SETTINGS
@given(text=ROAD_TEXT, seed=st.integers(-3, 10**6), speed=st.none() | NUMBERISH)
@example(text="iso-C:-1", seed=0, speed=None)
@example(text="iso-C", seed=-1, speed=None)
def test_road_grammar_parses_to_a_valid_spec_or_refuses(text, seed, speed):
    try:
        spec = parse_road_spec(text, seed=seed, speed=speed)
    except InputError:
        return
    assert isinstance(spec, RoadSpec) and spec.kind in ("paper", "iso", "bump")
    if spec.kind == "iso":
        assert spec.road_class in ISO8608_GD0 and isinstance(spec.seed, int) and spec.seed >= 0
    if spec.kind != "paper":
        assert math.isfinite(spec.speed) and spec.speed > 0
    if spec.kind == "bump":
        assert spec.height > 0 and spec.length > 0 and math.isfinite(spec.height * spec.length)
    again = parse_road_spec(spec.label)  # the canonical text is itself in the grammar ...
    assert again.label == spec.label  # ... and a fixed point of it


def _write(tmp: Path, name: str, payload) -> str:
    f = tmp / name
    f.write_bytes(payload if isinstance(payload, bytes) else json.dumps(payload).encode())
    return str(f)


def _expected_gains(data, with_eps=True):
    """The (2, 6) gains a file holding ``data`` must give, or None where it must be refused
    (``with_eps``: also refused for an ``eps`` outside (0, 1), as the sector is read too)."""
    if not isinstance(data, dict) or "K1" not in data or "K2" not in data:
        return None
    if data.get("certified") is False or data.get("verified") is False:
        return None
    rows = []
    for key in ("K1", "K2"):
        row = data[key]
        if not isinstance(row, list) or len(row) != 6:
            return None
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in row):
            return None
        vals = [_independent_float(v) for v in row]
        if any(v is None for v in vals):
            return None
        rows.append(vals)
    eps = data.get("eps")
    if with_eps and eps is not None and (isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0 < eps < 1):
        return None
    return np.array(rows)


GAINS_FILES = st.one_of(
    JSON,
    st.fixed_dictionaries({"K1": JSON, "K2": JSON}, optional={"eps": JSON, "certified": JSON}),
    st.fixed_dictionaries({
        "K1": st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**400, 10**400), min_size=5,
                       max_size=7),
        "K2": st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6)},
        optional={"eps": st.floats(-1, 2) | st.booleans(), "verified": st.booleans()}),
)


@SETTINGS
@given(data=GAINS_FILES)
@example(data={"K1": [10**400] * 6, "K2": [1] * 6})
@example(data={"K1": [1.0] * 6, "K2": [1.0] * 6, "eps": 0.5})
def test_gains_files_load_or_refuse(data):
    with tempfile.TemporaryDirectory() as tmp:
        f = _write(Path(tmp), "g.json", data)
        for with_eps in (False, True):
            want = _expected_gains(data, with_eps)
            try:
                K, eps = load_gains_and_sector(f) if with_eps else (load_gains(f), None)
            except InputError:
                assert want is None
                continue
            assert want is not None and K.shape == (2, 6) and K.dtype == np.float64
            np.testing.assert_array_equal(K, want)
            if with_eps:
                assert eps == (1.0 if data.get("eps") is None else float(data["eps"]))


@SETTINGS
@given(raw=st.binary(max_size=64) | st.sampled_from([b"[" * 100000, b"\xff\xfe{}", b'{"K1": [1,2,3,4,5,6], "K2": '
                                                      b'[1,2,3,4,5,NaN]}']),
       name=st.sampled_from(["g.json", "g.txt", "g"]))
def test_any_bytes_as_a_gains_file_load_or_refuse(raw, name):
    with tempfile.TemporaryDirectory() as tmp:
        f = _write(Path(tmp), name, raw)
        try:
            K = load_gains(f)
        except InputError:
            return
        assert K.shape == (2, 6) and np.all(np.isfinite(K))


@pytest.mark.parametrize("spec", ["missing.json", "paper99", "", ".", "/", "/proc/self/mem.json"])
def test_unknown_or_unreadable_gains_names_are_refused(spec, tmp_path):
    with pytest.raises(InputError):
        load_gains(spec)
    d = tmp_path / "dir.json"
    d.mkdir()
    with pytest.raises(InputError):
        load_gains(str(d))
    assert set(PRESETS) and all(load_gains(n).shape == (2, 6) for n in PRESETS)


#: Physical bounds written out again (not the module's tables): masses, stiffnesses, areas,
#: pressures and time constants > 0, damping and gains >= 0, 0 < fmin < fmax.
def _physical(p: PlantParams) -> bool:
    v = {n: float(getattr(p, n)) for n in PARAM_NAMES}
    return all(math.isfinite(x) for x in v.values()) and 0 < v["fmin"] < v["fmax"] and v["ms"] > 0 \
        and v["mu"] > 0 and v["kt"] > 0 and v["ks"] > 0 and v["force_region"] > 0


@SETTINGS
@given(over=st.dictionaries(st.sampled_from(PARAM_NAMES) | st.text(max_size=5), NUMBERISH, max_size=4))
@example(over={"ms": 10**400})
@example(over={"fmin": 5.0, "fmax": 1.0})
def test_plant_overrides_give_physical_params_or_refuse(over):
    try:
        p = plant_params(over)
    except InputError:
        return
    assert _physical(p) and check_params(p) is p
    for k, v in over.items():
        assert float(getattr(p, k)) == _independent_float(v)


SCENARIO_ENTRY = st.fixed_dictionaries(
    {"road": st.sampled_from(["paper", "iso-B:1@20", "bump:0.05:3@6", "iso-Q", "x"]) | JSON},
    optional={"duration": NUMBERISH | JSON, "plant": st.dictionaries(st.sampled_from(["ms", "kt", "zz"]), NUMBERISH,
                                                                    max_size=2) | JSON,
              "label": JSON, "extra": JSON})
SCENARIO_FILES = JSON | st.fixed_dictionaries({"scenarios": st.lists(SCENARIO_ENTRY, max_size=3) | JSON},
                                              optional={"name": JSON})


@SETTINGS
@given(data=SCENARIO_FILES)
@example(data={"scenarios": [{"road": "paper", "duration": 10**400}]})
@example(data=b"[" * 100000)
@example(data={"scenarios": [{"road": "paper", "plant": {"ms": -1}}]})
def test_scenario_files_load_or_refuse(data):
    with tempfile.TemporaryDirectory() as tmp:
        f = _write(Path(tmp), "s.json", data)
        try:
            sset = load_scenarios(f)
        except InputError:
            return
    assert isinstance(sset, ScenarioSet) and len(sset) == len(data["scenarios"]) >= 1
    for sc, entry in zip(sset, data["scenarios"]):
        assert 0 < sc.duration <= MAX_DURATION and sc.duration == _independent_float(entry.get("duration", 5.0))
        assert parse_road_spec(sc.road.label) == sc.road
        assert _physical(sc.params())


CHECKPOINTS = st.one_of(
    JSON, st.binary(max_size=40),
    st.fixed_dictionaries({"version": st.sampled_from([1, 2, "2", True]) | JSON, "config": JSON,
                           "records": st.lists(JSON, max_size=3) | JSON, "generation": JSON, "algorithm": JSON}),
    st.fixed_dictionaries({"version": st.just(1), "kind": st.sampled_from(["tune", "search"]) | JSON,
                           "config": JSON, "start": JSON, "validation": JSON, "loop": JSON}),
)


@SETTINGS
@given(data=CHECKPOINTS)
@example(data={"version": 2, "config": {"generations": 3}, "records": [1], "generation": 1, "algorithm": {}})
@example(data={"version": 2, "config": {"generations": 3}, "records": [{"K": [[1, "x"]]}], "generation": 1,
               "algorithm": {}})
def test_checkpoints_load_or_refuse(data):
    """Any file as a search or tune checkpoint: read back as data, or one InputError."""
    from search.checkpoint import CHECKPOINT, load_checkpoint

    from jaxsusp.tune_checkpoint import TUNE_CHECKPOINT, load_tune_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        _write(Path(tmp), CHECKPOINT, data)
        _write(Path(tmp), TUNE_CHECKPOINT, data)
        for load in (load_checkpoint, load_tune_checkpoint):
            try:
                state = load(tmp)
            except InputError:
                continue
            assert isinstance(state, dict) and state["version"] in (1, 2)


_NUMPY_LEAVES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**40, 2**40), st.booleans(), st.none(),
    st.text(max_size=4),
    st.floats(allow_nan=True, width=64).map(np.float64), st.floats(allow_nan=True, width=32).map(np.float32),
    st.integers(-2**40, 2**40).map(np.int64), st.booleans().map(np.bool_),
    st.lists(st.floats(allow_nan=True), max_size=4).map(np.array),
    st.lists(st.integers(-9, 9), min_size=12, max_size=12).map(lambda v: np.array(v, float).reshape(2, 6)),
)
_NUMPY_STATES = st.recursive(
    _NUMPY_LEAVES,
    lambda kids: st.lists(kids, max_size=3) | st.lists(kids, max_size=3).map(tuple)
    | st.dictionaries(st.text(max_size=4), kids, max_size=3), max_leaves=12)


@SETTINGS
@given(state=st.dictionaries(st.text(max_size=6), _NUMPY_STATES, max_size=4))
def test_a_checkpoint_is_the_json_of_its_plain_copy(state):
    """Both checkpoints write numpy arrays and scalars through json's hook: each file must be
    the JSON of a plain copy of its state made here (arrays to lists, numpy scalars to Python
    ones), byte for byte (float32, int64, bool_, NaN, arrays, tuples), and read back as it."""
    from search.checkpoint import (CHECKPOINT, CHECKPOINT_VERSION, GRID_CHECKPOINT, GRID_CHECKPOINT_VERSION,
                                   save_checkpoint, save_grid_checkpoint)

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v.tolist() if isinstance(v, (np.ndarray, np.generic)) else v

    state.pop("version", None)
    records = list(state.values())
    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(tmp, state)
        save_grid_checkpoint(tmp, state, records)
        written = [(Path(tmp) / name).read_text() for name in (CHECKPOINT, GRID_CHECKPOINT)]
    expected = [json.dumps({"version": CHECKPOINT_VERSION, **plain(state)}) + "\n",
                json.dumps({"version": GRID_CHECKPOINT_VERSION, "config": plain(state),
                            "records": plain(records)}) + "\n"]
    assert written == expected
    assert [json.dumps(json.loads(t)) + "\n" for t in written] == expected
