"""jaxsusp: quarter car with an electrohydraulic actuator, T-S fuzzy H∞ design, batch search.

float64 is the reference precision, so it is switched on at import.  On a CPU-only machine one
XLA host device per core is requested (before JAX is first imported), and batches are sharded
across them: one device using all cores runs this small-matrix loop several times slower than
one device per core.  Set ``JAXSUSP_HOST_DEVICES`` to override the count.
"""

import os
import sys

if "jax" not in sys.modules:
    _n = os.environ.get("JAXSUSP_HOST_DEVICES") or str(len(os.sched_getaffinity(0)))
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}"
        ).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from .controllers import PRESETS, FuzzyPDC, Passive, Skyhook, load_gains, make_controller  # noqa: E402
from .errors import InputError, JaxsuspError, SolverError  # noqa: E402
from .metrics import Metrics  # noqa: E402
from .params import PlantParams, plant_params  # noqa: E402
from .roads import Road, bump_road, iso8608_road, make_road, paper_road, stack_roads  # noqa: E402
from .simulate import simulate, simulate_batch  # noqa: E402

__version__ = "0.1.0"
__all__ = [
    "PRESETS", "FuzzyPDC", "Passive", "Skyhook", "load_gains", "make_controller", "InputError",
    "JaxsuspError", "SolverError", "Metrics", "PlantParams", "plant_params", "Road", "bump_road",
    "iso8608_road", "make_road", "paper_road", "stack_roads", "simulate", "simulate_batch",
]
