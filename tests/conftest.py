import os
import sys

import jaxsusp

# The suite's compiled programs are cached in the checkout, not in the user's cache (and
# reused by the next run of the suite there; subprocesses inherit the variable).
os.environ.setdefault("JAXSUSP_COMPILATION_CACHE",
                      os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "xla"))
# Traced programs are not kept across processes here: tests change module constants at run
# time (monkeypatch), which the program cache's key cannot see (jaxsusp/programs.py).
os.environ.setdefault("JAXSUSP_PROGRAM_CACHE", "off")
# Before any array exists: float64, and one XLA host device per core (as the CLI does).
jaxsusp.configure()
import pytest

from jaxsusp.reference import reference_simulate

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="session")
def plant():
    return jaxsusp.plant_params()


@pytest.fixture(scope="session")
def road():
    return jaxsusp.paper_road()


_REFERENCE_CACHE: dict = {}


@pytest.fixture(scope="session")
def reference():
    """Cached scipy reference runs: reference(key, p, controller, K, road, duration)."""

    def get(key, p, controller, K, road, duration=5.0, **kw):
        if key not in _REFERENCE_CACHE:
            _REFERENCE_CACHE[key] = reference_simulate(p, controller, K, road, duration, **kw)
        return _REFERENCE_CACHE[key]

    return get
