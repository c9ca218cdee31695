"""Which members of a batch run in which jitted call (host side, numpy only): groups per
route code (:mod:`jaxsusp.routes`), padded to bucket sizes so that a genetic algorithm's
varying group sizes reuse compiled programs, cut into chunks, and small groups packed one
per device.  :func:`jaxsusp.simulate.simulate_batch` runs the calls.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .routes import ADAPTIVE, FLAGGED, ROS2

#: The smallest padded group.  Measured on the 7 train scenarios (paper24-like sets, 3
#: substeps, best of 3, 2 host devices): groups of 1, 2, 4 and 8 sets took 0.15–0.20 s alike
#: (the kernels' launches cost, not the members), 16 took 0.26 s, 32 0.47 s; a search traced a
#: program for each of 2, 4 and 8 before (about 1.1 s each, every process).
MIN_BUCKET = 8
#: Largest batch one call integrates; larger groups run as several calls.  Measured on road
#: (25), 4096 gain sets, 2 host devices: with the (N, 6) state and batched dots, chunks of
#: 1024 ran 1.7× faster than one call of 4096 (the working set of a step then stayed in
#: cache); with the elementwise stage loop (a tuple state, :func:`jaxsusp.solvers.rk4_step`)
#: chunks of 2048 ran 1.25–1.3× faster than chunks of 1024 (2 s horizon, interleaved, load
#: ~4: 1.24 and 1.22 s against 1.58 s), and one call of 4096 a little faster again: 5 s,
#: best of 3, three interleaved pairs on 2 cores of an AVX-512 AMD EPYC (2026-12-24),
#: 4848, 4888 and 4904 against 4564, 4819 and 4697 design-sims/s, the same metrics bit for
#: bit (``bench_sim.py``, two pairs: 4752 and 4745 against 4657 and 4827; four pairs on an
#: AVX2 machine the session before: a median 3 % apart, both within their noise).
CHUNK = 4096
#: Groups at least this large compile with a static (unrolled) substep count: 10–30 % faster
#: per step, worth a compilation; smaller groups share one program with a traced count.
STATIC_GROUP = 256
#: Small groups (a traced substep count) of at most this many members are packed into calls
#: of one group per device, each device at its own count (:func:`calls`).  Why: such a call
#: costs its loop's kernel launches more than its members.  Measured on 2 cores of an AVX-512
#: AMD EPYC (2026-12-24), the demo's search with the caches filled: a steady generation (24
#: designs on the 7 train scenarios, one group) simulated in 0.10 s, the first (six groups of
#: 2–8) in 0.73 s with one call a group and 0.41–0.46 s packed (three calls); the whole
#: search, three interleaved pairs, 6.7, 6.4 and 6.5 s against 6.8, 6.6 and 6.8 s, the same
#: 360 records but for their solve times.
PACK_PER_DEVICE = 16


def bucket(n: int, n_devices: int) -> int:
    """Padded group size: powers of two from MIN_BUCKET up to 256, then multiples of 256;
    ≥ ``n_devices``."""
    size = max(MIN_BUCKET, 1 << (n - 1).bit_length()) if n <= 256 else -(-n // 256) * 256
    return -(-size // n_devices) * n_devices


class Call(NamedTuple):
    """One jitted call: the padded member indices ``(size,)``, each device's route code (the
    devices' shares are equal and contiguous, in device order), and where each group's
    members sit in it: ``((members, offset), …)``."""

    padded: np.ndarray
    routes: tuple
    parts: tuple


def _padded(members: np.ndarray, size: int) -> np.ndarray:
    """``members`` followed by copies of its first, to ``size`` (the copies' results are dropped)."""
    return np.concatenate([members, np.full(size - members.size, members[0])])


def whole(members: np.ndarray, route: int, n_devices: int) -> Call:
    """One group over every device, padded to its bucket with copies of its first member."""
    return Call(_padded(members, bucket(members.size, n_devices)), (route,) * n_devices, ((members, 0),))


def calls(route: np.ndarray, n_devices: int) -> list[Call]:
    """The calls of a batch whose members take ``route`` (:func:`jaxsusp.routes.route_of`
    codes; FLAGGED ones none): a group per code, cut into chunks of :data:`CHUNK`; the small
    groups of one method (RK4 or ROS2, whose count is traced) of at most
    :data:`PACK_PER_DEVICE` members, ``n_devices`` to a call, one a device (largest with
    largest; a device left without a group repeats the first group's first member, whose
    result is dropped).  (One call for the small RK4 groups together, each member at its own
    count under a vmapped loop bound, measured slower than a call per count: 9.6–10.0 s
    against 1.0–1.5 s for a search generation of 24 designs on the train set.)"""
    groups = [(members[i:i + CHUNK], int(r)) for r in np.unique(route[route != FLAGGED])
              for members in [np.flatnonzero(route == r)] for i in range(0, members.size, CHUNK)]
    out, small = [], {}
    for members, r in groups:
        if n_devices > 1 and r != ADAPTIVE and members.size <= PACK_PER_DEVICE:
            small.setdefault(r == ROS2, []).append((members, r))
        else:
            out.append(whole(members, r, n_devices))
    for packable in small.values():
        packable.sort(key=lambda g: -g[0].size)
        for k in range(0, len(packable), n_devices):
            these = packable[k:k + n_devices]
            if len(these) == 1:
                out.append(whole(*these[0], n_devices))
                continue
            per = bucket(n_devices * these[0][0].size, n_devices) // n_devices
            slots = these + [(these[0][0][:1], these[0][1])] * (n_devices - len(these))
            out.append(Call(np.concatenate([_padded(m, per) for m, _ in slots]), tuple(r for _, r in slots),
                            tuple((m, d * per) for d, (m, _) in enumerate(these))))
    return out
