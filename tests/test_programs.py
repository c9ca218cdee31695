"""Traced programs kept across processes (jaxsusp.programs): stored once, loaded after, the
same results as the function itself."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import programs


@partial(jax.jit, static_argnames=("power",))
def _poly(x, y, power):
    return {"a": jnp.sum(x**power) + y, "b": x * y}


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv(programs.ENV, str(tmp_path))
    monkeypatch.setattr(programs, "_memo", {})
    monkeypatch.setattr(programs, "_paths", {})
    return tmp_path


def test_a_program_is_stored_once_and_loaded_after(store, monkeypatch):
    x, y = jnp.arange(5.0), jnp.asarray(2.0)
    first = programs.call(_poly, dict(x=x, y=y), dict(power=3), "poly")
    files = list(store.glob("poly-*.jaxexport"))
    assert len(files) == 1
    direct = jax.tree_util.tree_leaves(_poly(x, y, power=3))
    for a, b in zip(first, direct):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    # a new process (an empty memo) loads it: exporting again would fail here
    monkeypatch.setattr(programs, "_memo", {})
    monkeypatch.setattr(jax.export, "export", lambda *a, **k: (_ for _ in ()).throw(AssertionError("traced again")))
    again = programs.call(_poly, dict(x=x, y=y), dict(power=3), "poly")
    for a, b in zip(again, direct):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_other_statics_or_shapes_are_other_programs(store):
    x, y = jnp.arange(5.0), jnp.asarray(2.0)
    programs.call(_poly, dict(x=x, y=y), dict(power=3), "poly")
    out = programs.call(_poly, dict(x=x, y=y), dict(power=2), "poly")
    assert float(out[0]) == pytest.approx(float(jnp.sum(x**2) + 2.0))
    programs.call(_poly, dict(x=jnp.arange(6.0), y=y), dict(power=2), "poly")
    assert len(list(store.glob("poly-*.jaxexport"))) == 3


def test_a_damaged_file_is_exported_again(store, monkeypatch):
    x, y = jnp.arange(3.0), jnp.asarray(1.0)
    programs.call(_poly, dict(x=x, y=y), dict(power=1), "poly")
    (path,) = store.glob("poly-*.jaxexport")
    path.write_bytes(b"not a program")
    monkeypatch.setattr(programs, "_memo", {})
    out = programs.call(_poly, dict(x=x, y=y), dict(power=1), "poly")
    assert float(out[0]) == pytest.approx(4.0)
    assert path.read_bytes() != b"not a program"


def test_off_runs_the_function_itself(monkeypatch, tmp_path):
    monkeypatch.setenv(programs.ENV, "off")
    monkeypatch.setattr(programs, "_memo", {})
    assert programs.cache_dir() is None
    out = programs.call(_poly, dict(x=jnp.arange(3.0), y=jnp.asarray(1.0)), dict(power=1), "poly")
    assert float(out[0]) == pytest.approx(4.0) and not programs._memo


def test_simulation_from_stored_programs_is_the_same(store, plant, road):
    """A batch simulated from stored programs (a second process's way) gives the metrics of
    the simulator run directly, bit for bit."""
    K = np.stack([js.load_gains("paper24"), js.load_gains("paper26"), 1.05 * js.load_gains("paper24")])
    stored = js.simulate_batch(plant, K, road, duration=0.5)
    loaded_from = sorted(store.glob("simulate-*.jaxexport"))
    assert loaded_from
    programs._memo.clear()
    reloaded = js.simulate_batch(plant, K, road, duration=0.5)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(programs.ENV, "off")
        direct = js.simulate_batch(plant, K, road, duration=0.5)
    for name in direct._fields:
        a, b, c = (np.asarray(getattr(m, name)) for m in (direct, stored, reloaded))
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_a_recorded_run_from_a_stored_program_is_the_same(store, plant, road):
    """simulate(record=True) through a stored program (loaded again, as a new process would)
    gives the metrics and the trajectory of the function run directly, bit for bit."""
    ctrl = js.FuzzyPDC(js.load_gains("paper24"), 0.516)
    js.simulate(plant, ctrl, road, 0.5, record=True)
    assert sorted(store.glob("simulate_one-*.jaxexport"))
    programs._memo.clear()
    m, tr = js.simulate(plant, ctrl, road, 0.5, record=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(programs.ENV, "off")
        m0, tr0 = js.simulate(plant, ctrl, road, 0.5, record=True)
    assert type(m) is type(m0) and type(tr) is type(tr0) and type(tr.sample) is type(tr0.sample)
    assert tr.x.shape == (500, 6) and tr.t.shape == (500,)
    for a, b in zip(jax.tree_util.tree_leaves((m, tr)), jax.tree_util.tree_leaves((m0, tr0))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.fixture
def no_compiling(monkeypatch):
    """After this fixture's ``arm()``, any XLA compilation (or compilation-cache read) in this
    process raises: what was prepared must run without one."""
    from jax._src import compiler

    def arm():
        def refuse(*a, **k):
            raise AssertionError("compiled again")
        monkeypatch.setattr(compiler, "compile_or_get_cached", refuse)

    return arm


def test_a_prepared_program_runs_without_compiling(store, no_compiling):
    """prepare() loads and compiles a stored program without running it; the call then
    compiles nothing.  A program not stored yet is left to its call (nothing is written)."""
    x, y, zeros, longer = jnp.arange(4.0) + 0.5, jnp.asarray(3.0), jnp.zeros(4), jnp.zeros(5)
    assert programs.prepare(_poly, dict(x=x, y=y), dict(power=4), "poly") is False
    assert not list(store.glob("poly-*.jaxexport"))
    programs.call(_poly, dict(x=x, y=y), dict(power=4), "poly")  # stored
    programs._memo.clear()  # a new process
    assert programs.prepare(_poly, dict(x=x, y=y), dict(power=4), "poly") is True
    no_compiling()
    out = programs.call(_poly, dict(x=zeros, y=y), dict(power=4), "poly")  # the values were not used
    assert float(out[0]) == pytest.approx(3.0)
    with pytest.raises(AssertionError, match="compiled again"):  # the premise: a new shape compiles
        programs.call(_poly, dict(x=longer, y=y), dict(power=4), "poly")


def test_prepare_does_nothing_with_the_cache_off(monkeypatch):
    monkeypatch.setenv(programs.ENV, "off")
    monkeypatch.setattr(programs, "_memo", {})
    assert programs.prepare(_poly, dict(x=jnp.arange(3.0), y=jnp.asarray(1.0)), dict(power=2), "poly") is False
    assert not programs._memo


def test_prepare_never_raises(store):
    """A stored file that does not load, of a function that does not trace: False, no error."""
    @jax.jit
    def broken(x):
        raise ValueError("cannot trace")

    leaves, tree = jax.tree_util.tree_flatten(dict(x=jnp.zeros(2)))
    programs._path(tree, leaves, {}, "broken").write_bytes(b"not a program")
    assert programs.prepare(broken, dict(x=jnp.zeros(2)), {}, "broken") is False


def test_prepared_simulation_programs_run_without_compiling_and_agree(store, plant, road, no_compiling):
    """The small groups' programs that prepare_batch loads are those simulate_batch runs:
    in a new process (the programs stored by an earlier one), a batch of three sets (two
    substep counts, one padded group size) then compiles nothing, and its metrics are the
    earlier process's."""
    from jaxsusp.simulate import prepare_batch, solver_histogram

    K = np.stack([js.load_gains("paper24"), js.load_gains("paper26"), 1.05 * js.load_gains("paper24")])
    assert len(solver_histogram(plant, K)) == 2
    reference = js.simulate_batch(plant, K, road, duration=0.3)
    programs._memo.clear()  # a new process
    prepare_batch(plant, road, 0.3, sizes=(3,), methods=("rk4",))
    no_compiling()
    again = js.simulate_batch(plant, K, road, duration=0.3)
    for name in reference._fields:
        np.testing.assert_array_equal(np.asarray(getattr(again, name)), np.asarray(getattr(reference, name)))


def test_prepare_batch_names_an_unknown_method(plant, road):
    from jaxsusp.errors import InputError
    from jaxsusp.simulate import prepare_batch

    with pytest.raises(InputError, match="methods must be among rk4, ros2"):
        prepare_batch(plant, road, 0.3, methods=("rk4", "euler"))


def test_the_same_arguments_at_another_precision_are_another_program(store):
    """The path memo keys on the process's precision as the digest does: numpy float64
    arguments with x64 off, then on, run (and store) two programs, each giving its own
    precision's result (found in review: the memo once handed the float32 program back)."""
    x, y = np.linspace(0.0, 1.0, 5), np.float64(1.0 / 3.0)
    with jax.enable_x64(False):
        low = programs.call(_poly, dict(x=x, y=y), dict(power=3), "poly")
    with jax.enable_x64(True):
        high = programs.call(_poly, dict(x=x, y=y), dict(power=3), "poly")
    assert np.asarray(low[0]).dtype == np.float32 and np.asarray(high[0]).dtype == np.float64
    assert float(high[0]) == pytest.approx(float(np.sum(x**3) + y), rel=1e-15)
    assert len(list(store.glob("poly-*.jaxexport"))) == 2
