"""A design-space grid as an xarray Dataset (``grid.nc``), to slice and plot in a notebook.

Dimensions ``eps`` (n_eps) and ``rho_p`` (n_rho, with the coordinate ``log10_rho`` beside it),
plus ``scenario`` for the per-scenario W_k RMS where the set has several, ``vertex`` (2) and
``state`` (6) for the gains.  Cells without a ranked design hold NaN in every metric; the
``status`` code says why (its ``flag_meanings`` attribute names each code).  Written as
netCDF3 by xarray's "scipy" engine (no netCDF4/HDF5 library needed), atomically.

    ds = xarray.open_dataset("results/grid/grid.nc")
    ds.wk_rms_accel.where(ds.status == 0).plot(x="eps", y="rho_p", yscale="log")
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .evaluate import MEAN_METRICS, OK
from .grid import STATUS_CODES

#: Per-cell numbers besides the scenario means.
CELL_METRICS = ("gamma", "worst_saturation", "worst_cert_violation", "guaranteed_road_energy", "solve_time")
STATUS_NAMES = ("ok", "constrained", "invalid", "unverified", "infeasible", "failed")
UNITS = {"wk_rms_accel": "m/s2", "rms_accel": "m/s2", "peak_accel": "m/s2", "rms_zs": "m", "max_voltage": "V",
         "max_force": "N", "max_deflection": "m", "guaranteed_road_energy": "m2/s", "solve_time": "s"}


def _cells(records, key, shape, metrics_only=True) -> np.ndarray:
    def value(r):
        v = r.get(key)
        if v is None or (metrics_only and r["status"] not in (OK, "constrained")):
            return np.nan
        return float(v)

    return np.array([value(r) for r in records], float).reshape(shape)


def grid_dataset(records: list[dict], eps, log_rho, attrs: dict | None = None):
    """The grid's records (in :func:`search.grid.grid_points` order, ε slowest) as a Dataset."""
    import xarray as xr

    eps, log_rho = np.asarray(eps, float), np.asarray(log_rho, float)
    shape = (eps.size, log_rho.size)
    if len(records) != eps.size * log_rho.size:
        raise ValueError(f"{len(records)} records for a {shape[0]} x {shape[1]} grid")
    dims = ("eps", "rho_p")
    data = {"status": (dims, np.array([STATUS_CODES.get(r["status"], 5) for r in records], np.int32).reshape(shape),
                       {"flag_values": np.arange(6, dtype=np.int32), "flag_meanings": " ".join(STATUS_NAMES)})}
    for key in MEAN_METRICS:
        data[key] = (dims, _cells(records, key, shape), {"units": UNITS.get(key, "1"), "long_name": f"mean {key} over the scenarios"})
    for key in CELL_METRICS:
        data[key] = (dims, _cells(records, key, shape, metrics_only=False), {"units": UNITS.get(key, "1")})
    K = np.full(shape + (2, 6), np.nan)
    for i, r in enumerate(records):
        if r.get("K") is not None:
            K.reshape(-1, 2, 6)[i] = np.asarray(r["K"], float)
    data["K"] = (dims + ("vertex", "state"), K, {"units": "V per SI state unit", "long_name": "PDC gains K1, K2"})
    scen = list(dict.fromkeys(k[3:] for r in records for k in r if k.startswith("wk@")))  # set order
    coords = {"eps": ("eps", eps), "rho_p": ("rho_p", 10.0 ** log_rho), "log10_rho": ("rho_p", log_rho),
              "vertex": ("vertex", np.array([1, 2], np.int32)), "state": ("state", np.arange(1, 7, dtype=np.int32))}
    if len(scen) > 1:
        wk = np.stack([_cells(records, f"wk@{s}", shape) for s in scen], axis=-1)
        data["wk_rms_accel_by_scenario"] = (dims + ("scenario",), wk, {"units": "m/s2"})
        coords["scenario"] = ("scenario", np.array(scen, dtype=object))
    clean = {k: (str(v) if not isinstance(v, (int, float, np.integer, np.floating)) else v) for k, v in (attrs or {}).items()}
    return xr.Dataset(data, coords=coords, attrs=clean)


def write_grid_dataset(records, eps, log_rho, path: str | Path, attrs: dict | None = None) -> Path:
    """:func:`grid_dataset` written to ``path`` (netCDF3, atomically)."""
    from jaxsusp.io import write_atomic

    return write_atomic(path, grid_dataset(records, eps, log_rho, attrs).to_netcdf(engine="scipy"))
