"""Road inputs as pure JAX functions of time.

Every road is one :class:`Road` pytree: a sum of sinusoids plus an optional half-cosine bump,

    z_r(t) = Σ_k a_k [sin(2π f_k t + φ_k) − sin φ_k] + bump(t)            [m]
    w(t)   = ż_r(t), its exact derivative                                [m/s]

so that different roads with the same number of components stack into one pytree and batch
with ``jax.vmap`` (:func:`stack_roads` pads with zero-amplitude components).  Roads start at
z_r(0) = 0, matching x(0) = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .errors import InputError


class Road(eqx.Module):
    """Sum of sinusoids (amplitude [m], frequency [Hz], phase [rad]) plus a bump."""

    amp: Float[Array, " M"]
    freq: Float[Array, " M"]
    phase: Float[Array, " M"]
    bump_height: float = 0.0  #: [m]
    bump_duration: float = 1.0  #: time to cross the bump, length / speed [s]
    bump_start: float = 0.0  #: [s]

    def __repr__(self) -> str:
        return (
            f"Road({np.asarray(self.amp).shape[-1]} sinusoids, "
            f"bump {float(np.max(self.bump_height)):.3g} m)"
        )


def road_input(road: Road, t) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(z_r, w) at time ``t`` [s]: road displacement [m] and its exact derivative [m/s]."""
    arg = 2.0 * jnp.pi * road.freq * t + road.phase
    zr = jnp.sum(road.amp * (jnp.sin(arg) - jnp.sin(road.phase)))
    w = jnp.sum(road.amp * 2.0 * jnp.pi * road.freq * jnp.cos(arg))
    s = (t - road.bump_start) / road.bump_duration
    on = (s >= 0.0) & (s <= 1.0)
    half = 0.5 * road.bump_height
    zr = zr + jnp.where(on, half * (1.0 - jnp.cos(2.0 * jnp.pi * s)), 0.0)
    return zr, w + bump_velocity(road, t)


def bump_velocity(road: Road, t):
    """The bump's part of w(t) [m/s]."""
    s = (t - road.bump_start) / road.bump_duration
    on = (s >= 0.0) & (s <= 1.0)
    return jnp.where(on, 0.5 * road.bump_height * 2.0 * jnp.pi / road.bump_duration
                     * jnp.sin(2.0 * jnp.pi * s), 0.0)


class Phasors(eqx.Module):
    """cos and sin of every sinusoid's phase 2π f_k t + φ_k at one time t, shape (M,) each.

    A fixed-step integrator evaluates w at t, t + h/2, t + h, …: instead of M sines and
    cosines per evaluation it rotates the phasors by the angle π f_k h (4 products each), and
    re-evaluates them exactly once per sample interval so that rounding cannot accumulate
    (measured: 200-component ISO roads then cost about a third as much).
    """

    cos: jnp.ndarray
    sin: jnp.ndarray

    @staticmethod
    def at(road: Road, t) -> "Phasors":
        arg = 2.0 * jnp.pi * road.freq * t + road.phase
        return Phasors(jnp.cos(arg), jnp.sin(arg))

    def rotate(self, rot: "Phasors") -> "Phasors":
        """The phasors advanced by the angles of ``rot``."""
        return Phasors(self.cos * rot.cos - self.sin * rot.sin, self.sin * rot.cos + self.cos * rot.sin)


def half_step_rotation(road: Road, h) -> Phasors:
    """The rotation by π f_k h: half a step ``h`` [s] of every sinusoid."""
    return Phasors(jnp.cos(jnp.pi * road.freq * h), jnp.sin(jnp.pi * road.freq * h))


def velocity_from_phasors(road: Road, z: Phasors, t):
    """w(t) [m/s] from the phasors at ``t`` (the same sum as :func:`road_input`)."""
    return jnp.sum(road.amp * 2.0 * jnp.pi * road.freq * z.cos) + bump_velocity(road, t)


def paper_road() -> Road:
    """Road (25): z_r = 0.0254 sin 2πt + 0.005 sin 10.5πt + 0.001 sin 21.5πt [m]."""
    return Road(
        amp=jnp.array([0.0254, 0.005, 0.001]),
        freq=jnp.array([1.0, 5.25, 10.75]),
        phase=jnp.zeros(3),
    )


#: ISO 8608 displacement PSD G_d(n0) at n0 = 0.1 cycles/m, class means [m³].
ISO8608_GD0: dict[str, float] = {c: 16e-6 * 4**i for i, c in enumerate("ABCDEFGH")}


def iso8608_road(
    road_class: str = "C",
    speed: float = 20.0,
    seed: int = 0,
    n_components: int = 200,
    band: tuple[float, float] = (0.011, 2.83),
) -> Road:
    """Random road of ISO 8608 class A–H at ``speed`` [m/s], by harmonic superposition.

    ``band`` [cycles/m] is cut into ``n_components`` bins of equal ratio (log-spaced edges
    e_k); component k sits at the bin's geometric centre n_k = sqrt(e_k·e_{k+1}) with the
    bin's whole power, a_k = sqrt(2·∫ G_d dn) over [e_k, e_{k+1}], G_d(n) = G_d(n0)·(n/n0)⁻²
    (waviness 2, n0 = 0.1).  Why: G_d falls as n⁻², so most of the power is at the lowest
    frequencies, where equal bins of the whole band put one to three components per octave
    and the midpoint rule missed the band power by up to 18 % (sampled PSD against the
    standard's formula, tests/test_iso_spectrum.py); equal-ratio bins put ~25 components in
    every octave and the bin integrals are exact.  Phases uniform on [0, 2π) from
    ``numpy.random.default_rng(seed)``; time frequencies f_k = n_k·speed.  The same (class,
    speed, seed) gives the same road.
    """
    c = str(road_class).upper()
    if c not in ISO8608_GD0:
        raise InputError(f"unknown ISO 8608 class {road_class!r}: use one of A..H")
    if not (np.isfinite(speed) and speed > 0):
        raise InputError(f"vehicle speed must be a positive number [m/s], got {speed}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise InputError(f"road seed must be an integer >= 0, got {seed!r}")
    if int(n_components) < 1:
        raise InputError("n_components must be >= 1")
    lo, hi = (float(v) for v in band)
    if not (np.isfinite(hi) and 0.0 < lo < hi):
        raise InputError(f"ISO road band must satisfy 0 < low < high [cycles/m], got {band}")
    edges = lo * (hi / lo) ** (np.arange(n_components + 1) / n_components)
    n = np.sqrt(edges[:-1] * edges[1:])
    power = ISO8608_GD0[c] * 0.1**2 * (1.0 / edges[:-1] - 1.0 / edges[1:])  # ∫ G_d dn per bin [m²]
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, n_components)
    return Road(
        amp=jnp.asarray(np.sqrt(2.0 * power)),
        freq=jnp.asarray(n * speed),
        phase=jnp.asarray(phase),
    )


def bump_road(height: float = 0.05, length: float = 2.0, speed: float = 10.0, start: float = 0.5) -> Road:
    """A single half-cosine bump of ``height`` [m] and ``length`` [m] met at ``start`` [s]."""
    for name, v in (("height", height), ("length", length), ("speed", speed)):
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"bump {name} must be a positive number, got {v}")
    if not (np.isfinite(start) and start >= 0):
        raise InputError(f"bump start must be >= 0 s, got {start}")
    return Road(
        amp=jnp.zeros(1), freq=jnp.zeros(1), phase=jnp.zeros(1),
        bump_height=float(height), bump_duration=float(length / speed), bump_start=float(start),
    )


@dataclass(frozen=True)
class RoadSpec:
    """A road by name, as data: what every command and scenario file writes.

    The one road grammar (:func:`parse_road_spec`):

    * ``paper`` — road (25);
    * ``iso-X[:SEED][@SPEED]`` — ISO 8608 class X ∈ A…H, seed ≥ 0, vehicle speed [m/s];
    * ``bump[:HEIGHT[:LENGTH]][@SPEED]`` — a half-cosine bump, height and length [m].
    """

    kind: str  #: paper | iso | bump
    road_class: str = ""  #: ISO class A…H
    seed: int = 0
    speed: float = 20.0  #: [m/s]
    height: float = 0.05  #: bump height [m]
    length: float = 2.0  #: bump length [m]

    @property
    def label(self) -> str:
        """Canonical text of this road in the grammar (round-trips through parse_road_spec)."""
        if self.kind == "paper":
            return "paper"
        if self.kind == "iso":
            return f"iso-{self.road_class}:{self.seed}@{self.speed:g}"
        return f"bump:{self.height:g}:{self.length:g}@{self.speed:g}"

    def build(self) -> Road:
        if self.kind == "paper":
            return paper_road()
        if self.kind == "iso":
            return iso8608_road(self.road_class, speed=self.speed, seed=self.seed)
        return bump_road(self.height, self.length, self.speed)


def parse_road_spec(spec: str, seed: int = 0, speed: float | None = None) -> RoadSpec:
    """Parse the road grammar of :class:`RoadSpec`; ``seed``/``speed`` are the defaults that
    a spec without ``:SEED``/``@SPEED`` takes.  :class:`InputError` on anything else."""
    from .parsing import parse_number

    text = str(spec).strip()
    head, at, sp = text.partition("@")
    parts = head.split(":")
    name = parts[0].lower()
    usage = "use paper, iso-A..iso-H[:seed][@speed] or bump[:height[:length]][@speed]"
    if at and not sp:
        raise InputError(f"road {spec!r}: '@' must be followed by a speed in m/s")
    v = parse_number(sp, f"speed of road {spec!r}", positive=True) if at else None
    if name == "paper" and len(parts) == 1 and not at:
        return RoadSpec("paper")
    if name.startswith("iso-") and len(name) == 5 and len(parts) <= 2:
        c = name[-1].upper()
        if c not in ISO8608_GD0:
            raise InputError(f"unknown ISO 8608 class in road {spec!r}: use A..H")
        sd = parse_number(parts[1], f"seed of road {spec!r}", lo=0, integer=True) if len(parts) == 2 else seed
        sd = parse_number(sd, "road seed", lo=0, integer=True)
        speed_ = v if v is not None else (20.0 if speed is None else speed)
        return RoadSpec("iso", c, int(sd), float(parse_number(speed_, "vehicle speed", positive=True)))
    if name == "bump" and len(parts) <= 3:
        h = parse_number(parts[1], f"height of road {spec!r}", positive=True) if len(parts) > 1 else 0.05
        ln = parse_number(parts[2], f"length of road {spec!r}", positive=True) if len(parts) > 2 else 2.0
        speed_ = v if v is not None else (10.0 if speed is None else speed)
        return RoadSpec("bump", height=float(h), length=float(ln),
                        speed=float(parse_number(speed_, "vehicle speed", positive=True)))
    raise InputError(f"unknown road {spec!r}: {usage}")


def parse_road(spec: str, seed: int = 0, speed: float | None = None) -> Road:
    """The :class:`Road` of a spec in the road grammar (see :class:`RoadSpec`)."""
    return parse_road_spec(spec, seed, speed).build()


def make_road(name: str, seed: int = 0, speed: float | None = None) -> Road:
    """Road by CLI name (same grammar as :func:`parse_road`; ``speed`` for a road that names
    none, else each kind's default: ISO 20 m/s, bump 10 m/s)."""
    return parse_road_spec(name, seed, speed).build()


def stack_roads(roads: list[Road]) -> Road:
    """Stack roads into one pytree with leading axis R, padding components with zeros."""
    if not roads:
        raise InputError("stack_roads needs at least one road")
    m = max(int(np.asarray(r.amp).shape[-1]) for r in roads)

    def pad(r: Road) -> Road:
        k = m - int(np.asarray(r.amp).shape[-1])
        z = jnp.zeros(k)
        return eqx.tree_at(
            lambda q: (q.amp, q.freq, q.phase),
            r,
            (jnp.concatenate([r.amp, z]), jnp.concatenate([r.freq, z]), jnp.concatenate([r.phase, z])),
        )

    padded = [pad(r) for r in roads]
    return jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x, dtype=float) for x in v]), *padded)
