"""The operating envelope: hard constraints on a controller's runs over a scenario set.

One test serves every client that ranks, tunes or validates (the search, its validation, the
tuner): :func:`envelope_margins` turns metrics of shape (S, N) into margins g (C, S, N), g ≤ 0
where a constraint is met, one row per name in :meth:`Envelope.names`.  The limits are the
operating envelope's, not the certificate's: saturation and the share outside the
certificate's premises are measured per run, and so are tyre contact and suspension travel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import static_tyre_load


@dataclass(frozen=True)
class Envelope:
    """Hard constraints, each required on EVERY scenario of the set (None: not imposed)."""

    max_saturation: float | None = 0.01  #: share of time with |u| > u_lim
    min_cert_validity: float | None = 0.99  #: share of time with |F_a| ≤ 800 N and |u| ≤ u_lim/ε
    tyre_contact: bool = True  #: peak k_t·|x2| ≤ static load (a lift-off is also invalid physics)
    travel: bool = True  #: max |z_s − z_u| ≤ the plant's rattle space
    max_force: float | None = None  #: max |F_a| [N]

    def names(self) -> list[str]:
        return [n for n, on in (("saturation", self.max_saturation is not None),
                                ("certificate validity", self.min_cert_validity is not None),
                                ("tyre contact", self.tyre_contact), ("travel", self.travel),
                                ("force", self.max_force is not None)) if on]


def envelope_margins(m, sset, env: Envelope) -> np.ndarray:
    """g ≤ 0 where met: one row per constraint of ``env.names()``, of shape (C, S, N) for
    metrics ``m`` of shape (S, N) on scenario set ``sset`` (the one envelope test)."""
    plants = [sc.params() for sc in sset]
    static = np.array([float(static_tyre_load(p)) for p in plants])[:, None]
    rattle = np.array([float(p.rattle) for p in plants])[:, None]
    rows = []
    if env.max_saturation is not None:
        rows.append(np.asarray(m.saturation_fraction) - env.max_saturation)
    if env.min_cert_validity is not None:
        rows.append(np.asarray(m.cert_violation) - (1.0 - env.min_cert_validity))
    if env.tyre_contact:
        rows.append(np.asarray(m.peak_tyre_load) / static - 1.0)
    if env.travel:
        rows.append(np.asarray(m.max_deflection) / rattle - 1.0)
    if env.max_force is not None:
        rows.append((np.asarray(m.max_force) - env.max_force) / env.max_force)
    return np.array(rows, dtype=float).reshape(len(rows), *np.shape(m.valid))
