"""The experiment scripts run from a clean checkout and write every file they promise."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_paper_script_writes_every_figure_and_table(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "paper.py"), "--duration", "0.5", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    names = [f"fig{n:02d}_{s}.png" for n, s in [(3, "acceleration"), (4, "displacement"), (5, "force"), (6, "voltage"),
                                                (7, "nonlinearity"), (8, "membership"), (9, "paper26"), (10, "paper27")]]
    names += ["metrics.csv", "metrics.md", "claims.md", "claims.json"]
    for name in names:
        f = tmp_path / name
        assert f.exists() and f.stat().st_size > 100, name
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert len(claims) == 8 and all(isinstance(c["holds"], bool) for c in claims)
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("controller,rms_accel") and {"passive", "skyhook", "paper24", "design"} <= {r.split(",")[0] for r in rows[1:]}


def test_bench_sim_quick_json_line(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "bench_sim.py"), "--json", "--sizes", "1", "8",
                        "--duration", "1", "--n-ref", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    line = json.loads(r.stdout.strip().splitlines()[-1])
    assert line["designs_per_second"] > 0 and line["speedup"] > 0
    assert all(row["max_rel_error_vs_scipy"] < 5e-3 for row in line["rows"])
    assert json.loads(out.read_text())["rows"][-1]["n"] == 8
