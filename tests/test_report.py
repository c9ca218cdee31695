"""``jaxsusp report``: the page of a small real search parsed back (html.parser), every section,
figure and table there, the tables agreeing with the run's own files."""

from __future__ import annotations

import base64
import csv
import json
import os
from html.parser import HTMLParser

import pytest

from jaxsusp.cli import main
from search.grid import STATUS_CODES
from search.report import SECTIONS, TOP

SCENARIOS = os.path.join(os.path.dirname(__file__), "data", "short_scenarios.json")
FIGURES = ("pareto-figure", "heatmap-figure", "time-histories-figure", "transmissibility-figure")
TABLES = ("run-table", "ranked-table", "validation-table", "time-history-table", "modes-table",
          "certificate-table", "measured-scope-table")


class Page(HTMLParser):
    """Ids of sections, figures and tables; the images; rows (lists of cell texts) per table."""

    def __init__(self):
        super().__init__()
        self.ids: dict[str, str] = {}
        self.images: list[str] = []
        self.links: list[str] = []
        self.rows: dict[str, list[list[str]]] = {}
        self._table = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids[a["id"]] = tag
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag in ("link", "script") or (tag == "a" and "href" in a):
            self.links.append(tag)
        if tag == "table":
            self._table = a.get("id")
            self.rows[self._table] = []
        elif tag == "tr" and self._table:
            self.rows[self._table].append([])
        elif tag in ("td", "th") and self._table:
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.rows[self._table][-1].append(self._cell)
            self._cell = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


@pytest.fixture(scope="module")
def search_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("search")
    rc = main(["search", "--population", "4", "--generations", "1", "--scenarios", SCENARIOS, "--validation",
               SCENARIOS, "--out", str(out), "--workers", "1", "--seed", "0", "--json"])  # ranks 3
    assert rc == 0
    return out


def test_report_of_a_search_has_every_section_figure_and_table(search_run, capsys):
    capsys.readouterr()
    assert main(["report", str(search_run), "--no-sine", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    page_path = search_run / "report.html"
    assert result["report"] == str(page_path) and result["bytes"] == page_path.stat().st_size
    page = Page()
    page.feed(page_path.read_text())
    for sid, _ in SECTIONS:
        assert page.ids.get(sid) == "section", sid
    for fid in FIGURES:
        assert page.ids.get(fid) == "figure", fid
    for tid in TABLES:
        assert page.ids.get(tid) == "table" and len(page.rows[tid]) >= 2, tid
    # Self-contained: every image is an embedded PNG, nothing is fetched.
    assert len(page.images) == len(FIGURES) and not page.links
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    # The ranked table lists the run's ranked designs (designs.csv), best first.
    with (search_run / "designs.csv").open() as f:
        ok = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    ranked = page.rows["ranked-table"][1:]
    assert len(ranked) == min(TOP, len(ok))
    wk = page.rows["ranked-table"][0].index("wk_rms_accel")
    best_wk = min(float(r["wk_rms_accel"]) for r in ok if r["rank"] == "0")
    assert float(ranked[0][wk]) == pytest.approx(best_wk, rel=1e-3)
    # Train against validation: the three baselines and every validated design.
    rows = json.loads((search_run / "validation.json").read_text())["rows"]
    names = [r[0] for r in page.rows["validation-table"][1:]]
    assert names[:3] == ["passive", "skyhook", "paper24"] and len(names) == 3 + len(rows)
    # The certificate, certified again, against best.json's (written by the search's own solve).
    best = json.loads((search_run / "best.json").read_text())
    cert = {r[0]: r[1] for r in page.rows["certificate-table"][1:]}
    assert cert["certified (eigenvalues of the assembled LMIs checked)"] == "yes"
    gamma = next(v for k, v in cert.items() if k.startswith("γ: smallest"))
    recorded = next(v for k, v in cert.items() if k.startswith("γ recorded in best.json"))
    # certify minimises γ for the fixed gains: at most the design's own bound (1 + δ)·γ*.
    assert float(recorded) == pytest.approx(best["gamma"], rel=1e-3)
    assert 1.0 < float(gamma) <= best["gamma"] * (1 + 1e-3)
    energy = next(v for k, v in cert.items() if k.startswith("guaranteed road energy"))
    assert float(energy) == pytest.approx(best["rho"] / float(gamma) ** 2, rel=1e-3)
    labels = [r[0] for r in page.rows["time-history-table"][1:]]
    assert labels == ["passive", "skyhook", "paper24", "search"]


def test_report_bad_input_is_status_2(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2  # an empty folder holds no run
    assert main(["report", str(tmp_path / "missing")]) == 2
    (tmp_path / "grid.csv").write_text("eps,rho,status\n")
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "page.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("jaxsusp: error:") for e in err)


def test_grid_writes_a_labelled_dataset_and_its_report(tmp_path, capsys):
    """grid.nc read back with xarray against grid.csv read with the csv module, cell by cell;
    the report of the grid run has every section."""
    import numpy as np
    import xarray as xr

    out = tmp_path / "grid"
    assert main(["grid", "--n-eps", "2", "--n-rho", "1", "--log-rho-range", "-5", "-5", "--scenarios", SCENARIOS,
                 "--out", str(out), "--workers", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["netcdf"] == str(out / "grid.nc")
    with (out / "grid.csv").open() as f:
        rows = list(csv.DictReader(f))
    with xr.open_dataset(out / "grid.nc", engine="scipy") as ds:
        assert ds.sizes["eps"] == 2 and ds.sizes["rho_p"] == 1 and ds.sizes["scenario"] == 2
        for i, r in enumerate(rows):  # ε varies slowest in grid.csv
            cell = ds.isel(eps=i, rho_p=0)
            assert float(cell.eps) == pytest.approx(float(r["eps"]))
            assert float(cell.rho_p) == pytest.approx(float(r["rho"]))
            assert float(cell.gamma) == pytest.approx(float(r["gamma"]), nan_ok=True)
            if r["status"] in ("ok", "constrained"):
                assert float(cell.wk_rms_accel) == pytest.approx(float(r["wk_rms_accel"]))
                np.testing.assert_allclose(cell.K.values[0], [float(r[f"K1_{j}"]) for j in range(1, 7)])
            assert int(cell.status) == STATUS_CODES[r["status"]]
    assert main(["report", str(out), "--no-sine", "--json"]) == 0
    page = Page()
    page.feed((out / "report.html").read_text())
    for sid, _ in SECTIONS:
        assert page.ids.get(sid) == "section", sid
    assert page.ids.get("heatmap-figure") == "figure"
