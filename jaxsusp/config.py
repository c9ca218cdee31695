"""Process-wide JAX settings, made explicit: one function, called once, before any array exists.

``import jaxsusp`` changes nothing in the process.  Scripts, the console script and the test
suite call :func:`configure` first; an API user does the same::

    import jaxsusp as js
    js.configure()          # float64, and one XLA host device per CPU core

Why these settings:

* float64 is the reference precision of every result (the closed loop spans eigenvalues from
  −1 to −1e7 s⁻¹ and the LMI certificates are checked to 1e-9), so the simulator refuses to
  run in float32 unless asked (:func:`require_x64`).
* On a CPU, one XLA device that uses every core ran this small-matrix loop about 4× slower
  than one host device per core with the batch sharded over them; the device count can only
  be chosen before JAX starts its backend.
* Also before the backend starts, XLA is asked for 512-bit vector code on the CPU, for copy
  insertion by region analysis and to compile small loops whole (:data:`_TUNING`; a value the
  user put in ``XLA_FLAGS`` stays): faster simulation (measurements there).

And one cache: compiled XLA programs are kept on disk (JAX's persistent compilation cache,
by default in ``$XDG_CACHE_HOME/jaxsusp/xla``, ``JAXSUSP_COMPILATION_CACHE`` elsewhere or
``off``), for this process and, through the environment, for the search's worker processes.
It is not bounded (a bound needs the ``filelock`` package, and without it JAX turns the cache
off silently); deleting the directory is always safe.
Measured (before the barrier method's two phases became one loop): the first batched JAX LMI
design of a fresh process took 39.1 and 41.8 s without it
(compiling the barrier method), 6.9 s with it filled; the answers are the same programs'.
"""

from __future__ import annotations

import os
import sys
import warnings

from .errors import ConfigurationError

#: The XLA flag that sets the CPU host device count.
HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"
#: XLA's tuning flags.  ``--xla_cpu_prefer_vector_width``: code for 512-bit vectors where the
#: CPU has them (a preference: narrower CPUs keep theirs).  Measured on an AVX-512 machine,
#: 5 s road, paper24 ± 5 %, two pairs each: 4096 gain sets 3999 and 3856 against 3860 and
#: 3730 design-sims/s, 256 sets 1894 and 2156 against 1780 and 1872; the metrics bit for bit
#: the same (300 sets on iso-C:4@8); the batched LMI design within the noise (47.6 and 46.4
#: against 42.9 and 50.2 a second).
#: ``--xla_cpu_copy_insertion_use_region_analysis``: XLA then proves more of a loop's copies
#: of its carried values needless (the RK4 stage loop: 3 copies a pass instead of 9).
#: Measured, 4096 sets as above, best of 3, two pairs: 3201 and 3279 against 3057 and 3061
#: design-sims/s in float64, 6222 and 6228 against 5774 and 5912 in float32, the metrics bit
#: for bit the same; a search generation (24 sets on ``train``) 0.275 and 0.277 against 0.269
#: and 0.267 s, and 64 batched LMI designs 107.0 and 111.7 against 110.2 and 107.0 a second:
#: within the noise.  Not set, measured on 2 cores of an AVX2 machine (2048 sets, 5 s, caches
#: off): ``--xla_cpu_use_fusion_emitters=false`` 1098 against 1584–1606 design-sims/s;
#: ``--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME`` 1586 (the same);
#: ``--xla_cpu_parallel_codegen_split_count=1`` loaded a stored executable in 0.66–0.73 s
#: against 0.66–0.95 s (see :func:`jaxsusp.programs.prepare` for what a load costs).
#: ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1e9``: XLA:CPU runs
#: a program as a sequence of kernels, dispatched one by one at every pass of a loop, unless a
#: loop moves fewer bytes a pass than this threshold (the default hoisted none of ours): such a
#: loop is compiled whole, as one kernel.  The simulator's loops are of that kind (a few
#: hundred small elementwise kernels a sample, on 14 to 2048 members a device), and for the
#: search's batches the dispatch was most of the time.  The sample loop is hoisted only since
#: the gathered repeat lost its scatter (``rollout._first_true``: a scatter keeps XLA from
#: compiling a loop whole).  Measured on 2 cores of an AVX2 AMD EPYC, 2026-12-25, against the
#: previous version (fc7aed7), interleaved: ``bench_sim.py`` (road (25), RK4 at 3 substeps)
#: 2816, 1715 and 1705 against 1410, 1394 and 1345 design-sims/s at 256 sets, 2018, 1727 and
#: 1843 against 1879, 1747 and 1560 at 4096; a search generation's 24 sets on the 7 train
#: scenarios 0.081–0.142 s against 0.164–0.29 s (the best of 5 or 15 calls, in 10 and 9
#: processes); the demo's search 13.9–16.0 s against 16.1–20.8 s (5 runs and 6); ``jaxsusp
#: grid`` 40 × 40 34.1, 41.5 and 42.2 s against 42.5, 43.4, 46.4 and 53.8 s; the batched LMI
#: designs within the noise (three pairs).  The metrics agree to rounding (3.4e-14 on the
#: search's designs, 4.2e-11 on the grid's) but for members whose runs are chaotic (saturated
#: and lifting the tyre, on the stiff path), which moved by up to 2.3 %; on five of those the
#: two versions were as far apart as each was from a Radau reference (up to 5 %).
_TUNING = {"--xla_cpu_prefer_vector_width": "512",
           "--xla_cpu_copy_insertion_use_region_analysis": "true",
           "--xla_backend_extra_options": "xla_cpu_small_while_loop_byte_threshold=1000000000"}
#: Values of ``JAXSUSP_COMPILATION_CACHE`` (or of ``compilation_cache``) that turn the cache off.
_OFF = ("", "0", "off", "none", "false", "no")
#: Programs that compile faster than this [s] are not written.  JAX's default is 1 s; 0 keeps
#: the small ones too, because they add up: the first train-set simulation of a process made
#: 42 programs, 2 of them over 0.5 s, and took 4.3 s with those 2 cached, 2.5 s with all 42
#: (320 kB; what remains is tracing).
_CACHE_MIN_COMPILE_S = 0.0


def _backend_started() -> bool:
    """True once JAX has created its backends (after which the device count is fixed)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # noqa: BLE001 - private API moved: assume started, be conservative
        return True


def configure(x64: bool = True, host_devices: int | None = None,
              compilation_cache: str | os.PathLike | None = None) -> dict:
    """Set float64, the CPU host device count and the compilation cache for this process;
    returns what is in force.

    ``host_devices``: XLA host devices on a CPU (default: ``JAXSUSP_HOST_DEVICES`` or the
    number of usable cores).  It only takes effect before JAX's backend starts (before the
    first array is created); afterwards a differing request warns and changes nothing.
    ``compilation_cache``: a directory for compiled programs, or ``"off"`` (default:
    ``JAXSUSP_COMPILATION_CACHE``, else a ``JAX_COMPILATION_CACHE_DIR`` already set, else
    :func:`default_cache_dir`).  A directory that cannot be created leaves the cache off, with
    a warning: it only saves time.  JAX opens the cache at its first compilation, so a later
    call that names another directory (or ``off``) changes nothing in this process.
    Idempotent.  On a GPU the device count is the GPUs' and this flag is inert.
    """
    if host_devices is None:
        env = os.environ.get("JAXSUSP_HOST_DEVICES")
        try:
            n = int(env) if env else len(os.sched_getaffinity(0))
        except ValueError:
            raise ConfigurationError(f"JAXSUSP_HOST_DEVICES must be an integer, got {env!r}") from None
    else:
        n = host_devices
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigurationError(f"host devices must be an integer >= 1, got {n!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if not _backend_started():
        if HOST_DEVICE_FLAG not in flags:
            flags = f"{flags} {HOST_DEVICE_FLAG}={n}".strip()
        for flag, value in _TUNING.items():
            if flag not in flags:  # a user's own choice stays
                flags = f"{flags} {flag}={value}"
        os.environ["XLA_FLAGS"] = flags
    elif host_devices is not None:
        import jax

        if jax.local_device_count() != host_devices and jax.default_backend() == "cpu":
            warnings.warn(f"JAX already started with {jax.local_device_count()} devices; "
                          f"configure(host_devices={host_devices}) comes too late", stacklevel=2)
    import jax

    jax.config.update("jax_enable_x64", bool(x64))
    cache = _cache_dir(compilation_cache)
    # The environment carries the setting into worker processes, which import JAX afresh.
    if cache is not None:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(_CACHE_MIN_COMPILE_S)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_S)
    else:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    jax.config.update("jax_compilation_cache_dir", cache)
    return {"x64": bool(jax.config.jax_enable_x64), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "compilation_cache": cache}


def default_cache_dir() -> str:
    """``$XDG_CACHE_HOME/jaxsusp/xla`` (``~/.cache/jaxsusp/xla`` without XDG_CACHE_HOME)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxsusp", "xla")


def _cache_dir(request) -> str | None:
    """The cache directory in force (created), or None when off or not creatable."""
    if request is None:
        request = os.environ.get("JAXSUSP_COMPILATION_CACHE")
    if request is None:  # a user's own JAX_COMPILATION_CACHE_DIR is kept
        request = os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_cache_dir()
    if str(request).strip().lower() in _OFF:
        return None
    path = os.path.abspath(os.path.expanduser(str(request)))
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        warnings.warn(f"compilation cache {path} cannot be created ({e.strerror}): compiling afresh", stacklevel=3)
        return None
    return path


def require_x64() -> None:
    """Raise :class:`ConfigurationError` unless float64 is on (see :func:`configure`)."""
    import jax

    if not jax.config.jax_enable_x64:
        raise ConfigurationError(
            "float64 is off: call jaxsusp.configure() once before simulating or tuning")
