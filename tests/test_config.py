"""The process settings of :func:`jaxsusp.configure`: the persistent compilation cache."""

import json
import os
import subprocess
import sys
import warnings

import pytest

from jaxsusp.config import _cache_dir, default_cache_dir

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One simulation; prints its result's bits, how many programs were read from the cache and how
# many compiled afresh, and the cache a child process of it has in force.
_PROGRAM = r"""
import json, subprocess, sys
import jaxsusp as js
info = js.configure()
import jax
import jax.monitoring
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name.rsplit("/", 1)[-1]))
import numpy as np
m = js.simulate_batch(js.plant_params(), js.load_gains("paper24")[None], js.paper_road(), 0.2)
child = subprocess.run([sys.executable, "-c", "import jax; print(jax.config.jax_compilation_cache_dir)"],
                       capture_output=True, text=True).stdout.strip()
print(json.dumps({"cache": info["compilation_cache"], "rms": float(np.asarray(m.rms_accel)[0]).hex(),
                  "hits": events.count("cache_hits"), "misses": events.count("cache_misses"), "child": child}))
"""


def _run(cache) -> dict:
    env = {**os.environ, "JAXSUSP_COMPILATION_CACHE": str(cache), "JAXSUSP_HOST_DEVICES": "1"}
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(k, None)
    out = subprocess.run([sys.executable, "-c", _PROGRAM], capture_output=True, text=True, env=env,
                         cwd=_ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_reads_its_programs_from_the_cache_and_gets_the_same_bits(tmp_path):
    cache = tmp_path / "xla"
    first = _run(cache)
    assert first["cache"] == str(cache) and first["misses"] >= 1
    assert any(cache.iterdir()), "nothing was written to the cache"
    assert first["child"] == str(cache), "worker processes would compile afresh"
    second = _run(cache)
    assert second["hits"] >= 1 and second["misses"] == 0
    assert second["rms"] == first["rms"]


def test_off_leaves_the_cache_off_for_the_process_and_its_children(tmp_path):
    off = _run("off")
    assert off["cache"] is None and off["child"] in ("", "None")


def test_a_cache_that_cannot_be_created_warns_and_stays_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _cache_dir(blocker / "xla") is None
    assert any("cannot be created" in str(w.message) for w in caught)


def test_a_users_own_jax_cache_directory_is_kept(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXSUSP_COMPILATION_CACHE", raising=False)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
    assert _cache_dir(None) == str(tmp_path / "mine")
    monkeypatch.setenv("JAXSUSP_COMPILATION_CACHE", "off")
    assert _cache_dir(None) is None


def test_the_default_cache_follows_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == os.path.join(str(tmp_path), "jaxsusp", "xla")
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir().startswith(os.path.expanduser("~"))


_HOIST = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


@pytest.mark.parametrize("given, want", [("", ["--xla_cpu_prefer_vector_width=512",
                                               "--xla_cpu_copy_insertion_use_region_analysis=true", _HOIST]),
                                         ("--xla_cpu_prefer_vector_width=256 "
                                          "--xla_cpu_copy_insertion_use_region_analysis=false "
                                          "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0",
                                          ["--xla_cpu_prefer_vector_width=256",
                                           "--xla_cpu_copy_insertion_use_region_analysis=false",
                                           "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"])])
def test_the_tuning_flags_are_added_unless_the_user_set_them(given, want):
    """configure() asks XLA for 512-bit CPU code, region-analysis copy insertion and small
    loops compiled whole, and keeps the values the user gave."""
    env = {**os.environ, "XLA_FLAGS": given, "JAXSUSP_COMPILATION_CACHE": "off"}
    out = subprocess.run([sys.executable, "-c", "import jaxsusp as js; print(js.configure()['xla_flags'])"],
                         capture_output=True, text=True, env=env, cwd=_ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    flags = out.stdout.split()
    assert [f for f in flags if f.startswith(("--xla_cpu_prefer_vector_width", "--xla_cpu_copy_insertion",
                                              "--xla_backend_extra_options"))] == want
    assert any(f.startswith("--xla_force_host_platform_device_count=") for f in flags)
