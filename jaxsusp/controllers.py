"""Controllers: data (an ``eqx.Module``) plus a pure function of the state.

Two kinds of actuation share one simulator, as two abstract classes:

* :class:`IdealForce` baselines (:class:`Passive`, :class:`Skyhook`) apply a force directly
  between the masses; the actuator states x5, x6 stay at zero.
* :class:`ValveController` (:class:`FuzzyPDC`) commands the servo-valve voltage through the
  saturation (7); the force is the hydraulic state x5.

``FuzzyPDC.K`` batches: a stack of gains of shape ``(N, 2, 6)`` goes through ``jax.vmap``.
"""

from __future__ import annotations

import abc
import json
import math
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import InputError
from .model import membership, nonlinearity
from .params import PlantParams
from .terms import scalar_dot


class Controller(eqx.Module):
    """Base of every controller the simulator accepts."""


class IdealForce(Controller):
    """A force applied between the masses with no actuator dynamics."""

    @abc.abstractmethod
    def force(self, p: PlantParams, x: Float[Array, "6"]) -> Float[Array, ""]:
        """Force on the sprung mass [N] at state ``x``."""


class ValveController(Controller):
    """A servo-valve voltage command; the hydraulic actuator (x5, x6) makes the force."""

    @abc.abstractmethod
    def voltage(self, p: PlantParams, x: Float[Array, "6"]) -> Float[Array, ""]:
        """Commanded voltage [V] before the saturation (7)."""

    @property
    def eps(self):
        """Sector parameter ε the certificate assumed: |u| ≤ u_lim/ε is where it applies."""
        return 1.0


class Passive(IdealForce):
    """No actuator: F_a ≡ 0."""

    def force(self, p: PlantParams, x: Float[Array, "6"]) -> Float[Array, ""]:
        return 0.0 * x[2]


class Skyhook(IdealForce):
    """Passive plus an ideal skyhook force F_a = −c_sky·ż_s (c_sky from the plant, ``csky``)."""

    def force(self, p: PlantParams, x: Float[Array, "6"]) -> Float[Array, ""]:
        return -p.csky * x[2]


class FuzzyPDC(ValveController):
    """PDC fuzzy state feedback (9): u = (h1·K1 + h2·K2)·x [V], before saturation.

    ``K`` has shape ``(2, 6)``: rows K1 (vertex f_min) and K2 (vertex f_max), in the state
    order x = [z_s−z_u, z_u−z_r, ż_s, ż_u, F_a, x_v].  ``sector`` is the ε the gains were
    designed for (the certificate holds while |u| ≤ u_lim/ε); 1 when unknown, which counts
    every saturated sample as outside the certificate.
    """

    K: Float[Array, "2 6"]
    sector: Float[Array, ""] | float = 1.0

    @property
    def eps(self):
        return self.sector

    def voltage(self, p: PlantParams, x: Float[Array, "6"]) -> Float[Array, ""]:
        """u = (h1·K1 + h2·K2)·x [V]; ``x`` an array ``(6,)`` or a tuple of its components.

        The row product is a sum of scalar products, not ``@`` (:mod:`jaxsusp.terms`)."""
        h1 = membership(p, nonlinearity(p, x[4], x[5]))
        h2 = 1.0 - h1
        return scalar_dot([h1 * self.K[0][j] + h2 * self.K[1][j] for j in range(6)], x)

    def __repr__(self) -> str:
        K = np.asarray(self.K)
        if K.ndim != 2:
            return f"FuzzyPDC(K: array{K.shape})"
        rows = format_gains(K)
        return f"FuzzyPDC(K1={rows[0]}, K2={rows[1]}, eps={float(np.asarray(self.sector)):g})"


def format_gains(K) -> list[str]:
    """The two gain rows of ``K`` (2, 6) as ``[a, b, …]`` strings: the one gains formatter."""
    return ["[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in np.asarray(K, float).reshape(2, 6)]


#: Published gains of Du & Zhang, (24), (26) and (27), with the (ε, ρ_p) they were designed at.
PRESETS: dict[str, dict] = {
    "paper24": {
        "eps": 0.516,
        "rho": 3.98e-5,
        "K1": [702.2128, 318.4156, 91.0434, -84.6707, -0.0426, -2.1854e4],
        "K2": [746.8704, 335.1144, 86.4629, -79.7999, -0.0453, -2.3622e4],
    },
    "paper26": {
        "eps": 0.9,
        "rho": 1e-5,
        "K1": [2249.0975, 2461.8372, -618.7120, -51.7475, -0.7287, -7.1856e4],
        "K2": [2285.6666, 2513.4587, -651.1889, -31.1786, -0.7414, -8.0378e4],
    },
    "paper27": {
        "eps": 0.1,
        "rho": 1e-5,
        "K1": [6379.0068, 5337.0005, 671.4731, -437.4303, -0.3854, -1.5696e5],
        "K2": [6594.7211, 5510.5861, 667.1314, -425.3791, -0.3985, -1.6503e5],
    },
}


def gains_array(K1, K2) -> np.ndarray:
    """Validate two gain rows and return them as a ``(2, 6)`` float64 array."""
    out = []
    for name, row in (("K1", K1), ("K2", K2)):
        if not isinstance(row, (list, tuple, np.ndarray)) or len(row) != 6:
            raise InputError(f"gains {name} must be a list of 6 numbers, got {row!r}")
        vals = []
        for v in row:
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise InputError(f"gains {name} must hold numbers only, got {v!r}")
            try:
                f = float(v)
            except OverflowError:  # an integer beyond float range (JSON allows any)
                f = math.inf
            if not math.isfinite(f):
                raise InputError(f"gains {name} must be finite, got {v!r}")
            vals.append(f)
        out.append(vals)
    return np.array(out, dtype=float)


def load_gains(spec: str) -> np.ndarray:
    """Gains ``(2, 6)`` from a preset name (``paper24|paper26|paper27``) or a JSON gains file.

    A gains file is ``{"K1": [6 numbers], "K2": [6 numbers]}``; other keys are provenance,
    except that a file which says of itself ``"certified": false`` or ``"verified": false``
    (what ``tune`` or ``design`` write when their final check failed) is refused: its gains
    would otherwise load like certified ones.  Raises :class:`InputError` for an unknown
    name, a missing, malformed or self-declared uncertified file.
    """
    if spec in PRESETS:
        return gains_array(PRESETS[spec]["K1"], PRESETS[spec]["K2"])
    data = _read_gains_file(spec)
    return gains_array(data["K1"], data["K2"])


def _read_gains_file(spec: str) -> dict:
    """The JSON object of a gains file, read once; :class:`InputError` if it cannot be."""
    path = Path(spec)
    if not path.suffix == ".json" and not path.exists():
        raise InputError(
            f"unknown gains {spec!r}: use {', '.join(PRESETS)} or a JSON gains file"
        )
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"gains file {spec} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"gains file {spec} cannot be read: {e}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"gains file {spec} is not valid JSON: {e.msg} at line {e.lineno}") from None
    except RecursionError:
        raise InputError(f"gains file {spec} is nested too deeply to be a gains file") from None
    if not isinstance(data, dict) or "K1" not in data or "K2" not in data:
        raise InputError(f"gains file {spec} must be a JSON object with keys K1 and K2")
    for key in ("certified", "verified"):
        if data.get(key) is False:
            raise InputError(f"gains file {spec} says {key}: false; remove that key to use "
                             "these gains anyway")
    return data


def _sector(eps, spec: str) -> float:
    if eps is None:
        return 1.0
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 < eps < 1.0:
        raise InputError(f"gains file {spec}: eps must be a number in (0, 1), got {eps!r}")
    return float(eps)


def load_gains_and_sector(spec: str) -> tuple[np.ndarray, float]:
    """(gains (2, 6), the ε they were designed at — 1.0 when the file has no ``eps``) from a
    preset or a gains file, the file read once (see :func:`load_gains`)."""
    if spec in PRESETS:
        return gains_array(PRESETS[spec]["K1"], PRESETS[spec]["K2"]), float(PRESETS[spec]["eps"])
    data = _read_gains_file(spec)
    return gains_array(data["K1"], data["K2"]), _sector(data.get("eps"), spec)


def gains_json(K: np.ndarray, **extra) -> dict:
    """A gains-file dict ``{"K1": [...], "K2": [...], **extra}`` from a ``(2, 6)`` array."""
    K = np.asarray(K, dtype=float)
    return {"K1": K[0].tolist(), "K2": K[1].tolist(), **extra}


def gains_sector(spec: str) -> float:
    """The ε a preset or gains file was designed at (its ``eps`` key), 1.0 when it has none."""
    return load_gains_and_sector(spec)[1]


def make_controller(kind: str, gains: str | np.ndarray | None = None):
    """Controller by CLI name: ``passive``, ``skyhook`` or ``fuzzy`` (default gains paper24)."""
    if kind == "passive":
        return Passive()
    if kind == "skyhook":
        return Skyhook()
    if kind == "fuzzy":
        if isinstance(gains, np.ndarray):
            return FuzzyPDC(jnp.asarray(gains))
        K, sector = load_gains_and_sector(gains or "paper24")  # one read of the file
        return FuzzyPDC(jnp.asarray(K), sector)
    raise InputError(f"unknown controller {kind!r}: use passive, skyhook or fuzzy")
