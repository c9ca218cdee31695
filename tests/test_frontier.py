"""The 'what binds' table of a search, on records whose answer is known by construction."""

from search.frontier import frontier, frontier_json, frontier_markdown

NAMES = ["saturation", "tyre contact"]


def rec(wk, g_sat, g_tyre, status="ok", at_sat="iso-C", at_tyre="iso-C light", **kw):
    return {"wk_rms_accel": wk, "status": status, "g_saturation": g_sat, "g_tyre_contact": g_tyre,
            "at_saturation": at_sat, "at_tyre_contact": at_tyre, "eps": 0.5, "rho": 1e-3, "delta": 0.1,
            "gamma": 12.0, **kw}


def test_each_subset_gets_its_own_best_and_the_binding_constraints_are_counted():
    records = [
        rec(0.30, +0.05, +0.10, status="invalid", finite=True),  # fails both
        rec(0.35, -0.01, +0.02, status="invalid", finite=True),  # fails tyre contact only
        rec(0.40, +0.02, -0.10, status="constrained"),  # fails saturation only
        rec(0.45, -0.01, -0.01),  # meets both
        rec(0.20, +9.0, +9.0, status="invalid"),  # |F_a| >= Ps*As: no finite metrics, ignored
        rec(0.50, -0.01, -0.20),
    ]
    f = frontier(records, NAMES)
    best = {r["constraints"]: r["best"] for r in f["rows"]}
    assert best == {"none": 0.30, "saturation": 0.35, "tyre contact": 0.40, "all": 0.45}
    counts = {r["constraints"]: r["designs"] for r in f["rows"]}
    assert counts == {"none": 5, "saturation": 3, "tyre contact": 3, "all": 2}
    assert f["better_than_feasible"] == 3
    assert dict(f["binding"]) == {"tyre contact on iso-C light": 2, "saturation on iso-C": 2}
    md = frontier_markdown(f, reference=0.5)
    assert "| all | 2 | 0.45 | -10.0 % |" in md and "3 certified designs rode better" in md
    js = frontier_json(f)
    assert js["rows"][-1]["design"] == {"eps": 0.5, "rho": 1e-3, "delta": 0.1, "gamma": 12.0}


def test_no_design_meeting_everything_is_said_so():
    f = frontier([rec(0.3, +0.1, -0.1, status="constrained")], NAMES)
    assert f["rows"][-1]["best"] is None and f["rows"][-1]["designs"] == 0
    assert "| all | 0 | - |" in frontier_markdown(f)
