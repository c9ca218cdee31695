"""jaxsusp: quarter car with an electrohydraulic actuator, T-S fuzzy H∞ design, batch search.

Importing the package changes no process-wide setting and creates no array.  Call
:func:`configure` once, before simulating: it turns on float64 (the reference precision) and,
on a CPU, asks for one XLA host device per core (batches are sharded across them).
"""

from .config import configure, require_x64
from .controllers import (
    PRESETS, Controller, FuzzyPDC, IdealForce, Passive, Skyhook, ValveController, load_gains,
    make_controller,
)
from .errors import ConfigurationError, InputError, JaxsuspError, SolverError
from .metrics import Metrics
from .params import PlantParams, plant_params
from .roads import Road, bump_road, iso8608_road, make_road, paper_road, parse_road, stack_roads
from .simulate import simulate, simulate_batch, simulate_paired

__version__ = "0.2.0"
__all__ = [
    "configure", "require_x64", "PRESETS", "Controller", "FuzzyPDC", "IdealForce", "Passive",
    "Skyhook", "ValveController", "load_gains", "make_controller", "ConfigurationError",
    "InputError", "JaxsuspError", "SolverError", "Metrics", "PlantParams", "plant_params", "Road",
    "bump_road", "iso8608_road", "make_road", "paper_road", "parse_road", "stack_roads",
    "simulate", "simulate_batch", "simulate_paired",
]
