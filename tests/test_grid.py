"""``jaxsusp grid``: the files' contract (grid.csv, grid.png, the JSON) and that its best cell
meets the force limit, checked against scipy's reference simulation of that cell's gains.

The grid's solve loop is not tested here, only what it writes: a 2 × 2 grid of real LMI
designs on the short scenario set.  Measured on it: the worst max |F_a| over the two
scenarios of the four cells is 495, 418, 505 and 455 N (road (25) is the worse), so a 470 N
limit leaves two cells ranked and turns two constrained, among them the cell that is best
without the limit.  The records' ``max_force`` is the worst scenario's max |F_a| (peaks are
aggregated by their worst scenario, RMS values by the mean); the limit applies to every scenario.
"""

from __future__ import annotations

import collections
import csv
import json
import os

import numpy as np
import pytest

from jaxsusp.cli import main

SCENARIOS = os.path.join(os.path.dirname(__file__), "data", "short_scenarios.json")
LIMIT = 470.0  #: [N]


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    argv = ["grid", "--n-eps", "2", "--n-rho", "2", "--eps-range", "0.3", "0.7", "--log-rho-range", "-5", "-4",
            "--scenarios", SCENARIOS, "--workers", "1", "--max-saturation", "0.5", "--min-cert-validity", "0.5",
            "--max-force", str(LIMIT), "--out", str(out), "--json"]
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    assert rc == 0
    with open(out / "grid.csv") as fh:
        rows = list(csv.DictReader(fh))
    return json.loads(buf.getvalue().strip().splitlines()[-1]), rows, out


def test_grid_files_follow_the_contract(grid_run):
    res, rows, out = grid_run
    assert {"cells", "counts", "csv", "png", "best", "best_by"} <= set(res)  # docs/search.md
    assert res["csv"] == str(out / "grid.csv") and res["png"] == str(out / "grid.png")
    assert (out / "grid.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # One row per cell, ε slowest, on the requested axes.
    assert res["cells"] == len(rows) == 4
    eps = np.repeat(np.linspace(0.3, 0.7, 2), 2)
    rho = np.tile(10.0 ** np.linspace(-5, -4, 2), 2)
    np.testing.assert_allclose([float(r["eps"]) for r in rows], eps, rtol=1e-12)
    np.testing.assert_allclose([float(r["rho"]) for r in rows], rho, rtol=1e-12)
    assert res["counts"] == dict(collections.Counter(r["status"] for r in rows))
    # The limit is applied cell by cell, on the worst scenario (g_force = worst/limit − 1):
    # a cell over it is never ranked, one under it is.
    over = [float(r["g_force"]) > 0 for r in rows]
    assert any(over) and not all(over)
    for r, o in zip(rows, over):
        assert (r["status"] == "ok") == (not o), r
        assert ("force on" in r["reason"]) == o
    # best: the ranked cell with the lowest first objective.
    ok = [r for r in rows if r["status"] == "ok"]
    assert res["best_by"] == "wk_rms_accel"
    first = min(ok, key=lambda r: float(r["wk_rms_accel"]))
    assert (res["best"]["eps"], res["best"]["rho"]) == pytest.approx((float(first["eps"]), float(first["rho"])))
    K_csv = np.array([[float(first[f"K{i}_{j}"]) for j in range(1, 7)] for i in (1, 2)])
    np.testing.assert_allclose(np.array([res["best"]["K1"], res["best"]["K2"]]), K_csv, rtol=1e-12)


def test_grid_best_cell_is_under_the_force_limit_by_scipy(grid_run):
    """The best cell's gains, integrated by scipy's reference on each scenario of the set, stay
    under the force limit, with the grid's reported worst force."""
    import jaxsusp as js
    from jaxsusp.reference import reference_simulate
    from jaxsusp.scenarios import load_scenarios

    res, rows, _ = grid_run
    best = res["best"]
    assert best is not None
    row = next(r for r in rows if float(r["eps"]) == best["eps"] and float(r["rho"]) == best["rho"])
    K = np.array([best["K1"], best["K2"]])
    forces = []
    for sc in load_scenarios(SCENARIOS).scenarios:
        p = js.plant_params(dict(sc.plant))
        ref, _ = reference_simulate(p, "fuzzy", K, sc.road.build(), sc.duration)
        forces.append(ref["max_force"])
    assert max(forces) <= LIMIT
    assert LIMIT * (1 + float(row["g_force"])) == pytest.approx(max(forces), rel=5e-3)
    assert best["max_force"] == pytest.approx(np.max(forces), rel=5e-3)
