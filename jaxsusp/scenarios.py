"""Scenario sets: the roads, horizons and loads a design is judged on, as data.

A :class:`Scenario` is a road in the road grammar (:class:`jaxsusp.roads.RoadSpec`), a horizon
[s] and plant overrides (e.g. the sprung mass of a laden or unladen car).  A
:class:`ScenarioSet` is a named tuple of them, read from a JSON or TOML file or taken from the
built-in presets :data:`PRESET_SETS`.  :func:`simulate_scenarios` simulates every scenario of
a set against N gain sets in batched calls (one per distinct horizon), giving metrics of shape
``(S, N)``.

A scenario file::

    {"name": "mine", "scenarios": [
        {"road": "iso-B:3@20", "duration": 5, "plant": {"ms": 370}, "label": "B laden"},
        {"road": "paper"}]}

(TOML: a top-level ``name`` and an array of tables ``[[scenarios]]`` with the same keys.)
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .metrics import DEFAULT_DT, Metrics
from .params import PARAM_NAMES, plant_params, stack_params
from .parsing import parse_number
from .roads import RoadSpec, parse_road_spec, stack_roads

#: Longest horizon a scenario may ask for [s] (a 10-minute drive: memory and time stay bounded).
MAX_DURATION = 600.0


@dataclass(frozen=True)
class Scenario:
    """One road, one horizon [s], one plant (overrides of the defaults by parameter name)."""

    road: RoadSpec
    duration: float = 5.0
    plant: tuple[tuple[str, float], ...] = ()  #: sorted (name, value) overrides
    label: str = ""

    @property
    def name(self) -> str:
        if self.label:
            return self.label
        load = ",".join(f"{k}={v:g}" for k, v in self.plant)
        return self.road.label + (f" [{load}]" if load else "")

    def params(self):
        return plant_params(dict(self.plant))

    def as_dict(self) -> dict:
        return {"road": self.road.label, "duration": self.duration, "plant": dict(self.plant),
                "label": self.name}


@dataclass(frozen=True)
class ScenarioSet:
    name: str
    scenarios: tuple[Scenario, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.scenarios)

    def __iter__(self):
        return iter(self.scenarios)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.scenarios]

    @property
    def seeds(self) -> set[int]:
        """ISO road seeds used (sets meant to be disjoint share none)."""
        return {s.road.seed for s in self.scenarios if s.road.kind == "iso"}

    def as_dict(self) -> dict:
        return {"name": self.name, "scenarios": [s.as_dict() for s in self.scenarios]}

    def by_duration(self):
        """[(horizon [s], indices, stacked plants, stacked roads)]: one batch per horizon,
        the s-th plant paired with the s-th road."""
        out = []
        for d in sorted({s.duration for s in self.scenarios}):
            idx = [i for i, s in enumerate(self.scenarios) if s.duration == d]
            out.append((d, idx, stack_params([self.scenarios[i].params() for i in idx]),
                        stack_roads([self.scenarios[i].road.build() for i in idx])))
        return out

    def __repr__(self) -> str:
        return f"ScenarioSet({self.name!r}, {len(self)} scenarios: {', '.join(self.names)})"


def scenario(road: str, duration: float = 5.0, label: str = "", plant: dict | None = None, **overrides) -> Scenario:
    """A validated :class:`Scenario` from a road spec, a horizon [s] and plant overrides."""
    plant = {**(plant or {}), **overrides}
    spec = parse_road_spec(road)
    d = parse_number(duration, f"duration of scenario {road!r}", positive=True, hi=MAX_DURATION)
    unknown = sorted(set(plant) - set(PARAM_NAMES))
    if unknown:
        raise InputError(f"scenario {road!r}: unknown plant parameter {', '.join(unknown)}")
    over = tuple(sorted((k, float(parse_number(v, f"scenario {road!r} plant {k}"))) for k, v in plant.items()))
    plant_params(dict(over))  # validates the values
    return Scenario(spec, float(d), over, str(label))


#: Laden and unladen sprung masses [kg] around the paper's 290 kg.
LADEN, UNLADEN = 370.0, 240.0

#: Built-in sets.  ``train`` and ``validation`` cover the same envelope — ISO 8608 classes A–C
#: at 8–30 m/s, road (25), a speed hump, and unladen, nominal and laden cars — with disjoint
#: road seeds (train 1–9, validation 11–19), so validation roads are never seen in training.
#: The humps (5–6 cm over 3–4 m at 18–22 km/h) are the speeds such humps are built for: a
#: 5 cm, 2 m hump at 36 km/h saturated every active design tried and lifted skyhook's and
#: paper24's tyres on the unladen car, which is outside any envelope a controller can hold.
PRESET_SETS: dict[str, tuple[tuple, ...]] = {
    "train": (
        ("paper", 5.0, {}),
        ("iso-A:1@30", 5.0, {}),
        ("iso-B:2@20", 5.0, {}),
        ("iso-B:3@30", 5.0, {"ms": LADEN}),
        ("iso-C:4@8", 5.0, {}),
        ("iso-C:5@12", 5.0, {"ms": UNLADEN}),
        ("bump:0.05:3@6", 3.0, {"ms": LADEN}),
    ),
    "validation": (
        ("paper", 5.0, {"ms": LADEN}),
        ("iso-A:11@25", 5.0, {"ms": UNLADEN}),
        ("iso-B:12@15", 5.0, {}),
        ("iso-B:13@25", 5.0, {"ms": LADEN}),
        ("iso-C:14@10", 5.0, {"ms": LADEN}),
        ("iso-C:15@12", 5.0, {}),
        ("iso-A:16@8", 5.0, {}),
        ("bump:0.06:4@5", 3.0, {"ms": UNLADEN}),
    ),
}


def preset(name: str) -> ScenarioSet:
    if name not in PRESET_SETS:
        raise InputError(f"unknown scenario set {name!r}: use {', '.join(PRESET_SETS)} or a JSON/TOML file")
    return ScenarioSet(name, tuple(scenario(r, d, plant=pl) for r, d, pl in PRESET_SETS[name]))


def load_scenarios(spec: str) -> ScenarioSet:
    """A preset by name, or a JSON/TOML scenario file (see the module docstring)."""
    if spec in PRESET_SETS:
        return preset(spec)
    path = Path(spec)
    if path.suffix.lower() not in (".json", ".toml"):
        raise InputError(f"unknown scenario set {spec!r}: use {', '.join(PRESET_SETS)} or a .json/.toml file")
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"scenario file {spec} does not exist") from None
    except OSError as e:
        raise InputError(f"scenario file {spec} cannot be read: {e.strerror}") from None
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                raise InputError("TOML scenario files need Python 3.11 or later; use JSON") from None
            data = tomllib.loads(text.decode())
        else:
            data = json.loads(text)
    except (ValueError, UnicodeDecodeError, RecursionError) as e:
        raise InputError(f"scenario file {spec} is not valid {path.suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("scenarios"), list) or not data["scenarios"]:
        raise InputError(f"scenario file {spec} needs a non-empty list 'scenarios'")
    out = []
    for i, s in enumerate(data["scenarios"]):
        if not isinstance(s, dict) or "road" not in s:
            raise InputError(f"scenario file {spec}: entry {i} needs a 'road'")
        extra = sorted(set(s) - {"road", "duration", "plant", "label"})
        if extra:
            raise InputError(f"scenario file {spec}: entry {i} has unknown keys {', '.join(extra)}")
        plant = s.get("plant", {})
        if not isinstance(plant, dict):
            raise InputError(f"scenario file {spec}: entry {i} 'plant' must be an object")
        out.append(scenario(str(s["road"]), s.get("duration", 5.0), str(s.get("label", "")), plant=plant))
    return ScenarioSet(str(data.get("name", path.stem)), tuple(out))


def simulate_scenarios(sset: ScenarioSet, K, eps=1.0, dt: float = DEFAULT_DT,
                       stiff: str = "implicit") -> Metrics:
    """Metrics of N gain sets ``K`` (N, 2, 6) on every scenario: arrays of shape (S, N).

    All scenarios run in one batched call, road and plant paired along the scenario axis,
    each observed over its own horizon (the call runs to the longest: measured on the train
    set, one call per horizon cost twice the compilations and each call's loop overhead);
    ``eps`` as in :func:`jaxsusp.simulate.simulate_batch`.
    """
    from .simulate import simulate_batch

    plants, roads, durations = _stacked(sset)
    return simulate_batch(plants, np.asarray(K, float), roads, durations, dt, paired=True, stiff=stiff, eps=eps)


def simulate_controller(sset: ScenarioSet, ctrl, dt: float = DEFAULT_DT) -> Metrics:
    """Metrics of one controller ``ctrl`` (passive, skyhook, a gain set: any
    :class:`~jaxsusp.controllers.Controller`) on every scenario: arrays of shape (S,), each
    scenario's as :func:`jaxsusp.simulate.simulate` gives it alone, to rounding
    (:func:`jaxsusp.simulate.simulate_paired`: the scenarios in one batched call)."""
    from .simulate import simulate_paired

    plants, roads, durations = _stacked(sset)
    return simulate_paired(plants, ctrl, roads, durations, dt)


def prepare_scenarios(sset: ScenarioSet, sizes=(1,), dt: float = DEFAULT_DT, methods=("rk4", "ros2")) -> None:
    """Load the programs :func:`simulate_scenarios` runs for up to ``sizes`` gain sets on
    ``methods`` without running them (:func:`jaxsusp.simulate.prepare_batch`)."""
    from .simulate import prepare_batch

    plants, roads, durations = _stacked(sset)
    prepare_batch(plants, roads, durations, dt, tuple(sizes), tuple(methods), paired=True)


@functools.lru_cache(maxsize=8)
def _stacked(sset: ScenarioSet):
    """(plants, roads, horizons [s]) of a set stacked along its scenario axis, built once per
    set: a search simulates the same set every generation, and the same stacked roads let
    the simulator reuse their tables."""
    return (stack_params([s.params() for s in sset]), stack_roads([s.road.build() for s in sset]),
            tuple(s.duration for s in sset))
