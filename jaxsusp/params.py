"""Plant parameters (Tables 1 and 2 of Du & Zhang, docs/model.md) as an immutable pytree."""

from __future__ import annotations

from dataclasses import fields
from typing import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .parsing import parse_number

#: Parameters that must be strictly positive (``ct`` may be zero).
_POSITIVE = ("ms", "mu", "cs", "ks", "kt", "alpha", "gam", "Ps", "As", "tau", "Kc", "ulim")
_POSITIVE += ("gravity", "rattle")
_NON_NEGATIVE = ("ct", "beta", "csky")


class PlantParams(eqx.Module):
    """Quarter car with an electrohydraulic actuator, SI units throughout.

    Every field is a pytree leaf, so a stack of parameter sets (leaves of shape ``(P,)``)
    batches with ``jax.vmap``.  Construct from Python numbers with :func:`plant_params`,
    which validates; the bare constructor does not (it must accept tracers).
    """

    ms: float = 290.0  #: sprung mass [kg]
    mu: float = 59.0  #: unsprung mass [kg]
    cs: float = 1000.0  #: suspension damping [N·s/m]
    ks: float = 16812.0  #: suspension stiffness [N/m]
    kt: float = 190000.0  #: tyre stiffness [N/m]
    ct: float = 0.0  #: tyre damping [N·s/m]
    alpha: float = 4.515e13  #: 4β_e/V_t [N/m⁵]
    beta: float = 1.0  #: leakage coefficient α·C_tm [1/s]
    gam: float = 1.545e9  #: α·C_d·ω·sqrt(1/ρ) [N/(m^(5/2)·kg^(1/2))]
    Ps: float = 10342500.0  #: supply pressure [Pa]
    As: float = 3.35e-4  #: ram area [m²]
    tau: float = 0.003  #: spool time constant [s]
    Kc: float = 0.001  #: valve conversion gain [m/V]
    ulim: float = 2.5  #: servo-valve voltage limit [V]
    csky: float = 3000.0  #: skyhook damping of the baseline [N·s/m]
    fmin: float = 2800.0  #: lower T-S bound of f [sqrt(Pa)]
    fmax: float = 3600.0  #: upper T-S bound of f [sqrt(Pa)]
    force_region: float = 800.0  #: |F_a| bound that defines the T-S region [N]
    gravity: float = 9.81  #: gravitational acceleration [m/s²]: the static tyre load
    #: Rattle space: the suspension travel |z_s − z_u| available before the bump stops [m].
    #: 80 mm is a typical passenger-car jounce/rebound travel; passive on road (25) uses 50 mm.
    rattle: float = 0.08

    def __repr__(self) -> str:  # one line a control engineer can read
        body = ", ".join(f"{f.name}={_fmt(getattr(self, f.name))}" for f in fields(self))
        return f"PlantParams({body})"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self))


def _fmt(v) -> str:
    a = np.asarray(v)
    return f"{float(a):.6g}" if a.ndim == 0 else f"array{a.shape}"


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PlantParams))


def plant_params(overrides: Mapping[str, float] | None = None, **kw: float) -> PlantParams:
    """Defaults of Tables 1–2 with ``overrides`` applied, validated.

    Raises :class:`InputError` for an unknown name, a non-finite value, a non-positive mass,
    stiffness, area, pressure or time constant, or ``fmin >= fmax``.
    """
    values = dict(overrides or {}, **kw)
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        raise InputError(
            f"unknown plant parameter {', '.join(unknown)}; known: {', '.join(PARAM_NAMES)}"
        )
    clean: dict[str, float] = {}
    for name, value in values.items():
        clean[name] = float(parse_number(value, f"plant parameter {name}"))
    p = PlantParams(**clean)
    check_params(p)
    return p


def check_params(p: PlantParams) -> PlantParams:
    """Check a concrete parameter set (scalar or stacked leaves); raise :class:`InputError`."""
    for name in PARAM_NAMES:
        v = np.asarray(getattr(p, name), dtype=float)
        if not np.all(np.isfinite(v)):
            raise InputError(f"plant parameter {name} must be finite, got {v}")
        if name in _POSITIVE and np.any(v <= 0):
            raise InputError(f"plant parameter {name} must be > 0, got {v}")
        if name in _NON_NEGATIVE and np.any(v < 0):
            raise InputError(f"plant parameter {name} must be >= 0, got {v}")
    if np.any(np.asarray(p.fmin) >= np.asarray(p.fmax)) or np.any(np.asarray(p.fmin) <= 0):
        raise InputError(f"need 0 < fmin < fmax, got fmin={p.fmin}, fmax={p.fmax}")
    if np.any(np.asarray(p.force_region) <= 0):
        raise InputError("force_region must be > 0")
    return p


def stack_params(params: list[PlantParams]) -> PlantParams:
    """Stack parameter sets into one pytree with leaves of shape ``(P,)`` for ``jax.vmap``."""
    if not params:
        raise InputError("stack_params needs at least one parameter set")
    return jax.tree_util.tree_map(lambda *v: jnp.asarray(v, dtype=float), *params)


def force_limit(p: PlantParams) -> float:
    """|F_a| at which the square root of (4) reaches zero: P_s·A_s [N]."""
    return p.Ps * p.As


def static_tyre_load(p: PlantParams):
    """(m_s + m_u)·g [N]: a dynamic tyre load k_t·|z_u − z_r| beyond it lifts the wheel."""
    return (p.ms + p.mu) * p.gravity
