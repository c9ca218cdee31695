"""jaxsusp: quarter car with an electrohydraulic actuator, T-S fuzzy H∞ design, batch search.

float64 is the reference precision, so it is switched on at import.
"""

import jax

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
