import base64
import csv
import json
import re
from html.parser import HTMLParser

import pytest

import cmgpipe.app.compare as cmp
from cmgpipe.app.plots import make_plots, write_html
from cmgpipe.core.metric_table import METRICS
from cmgpipe.core.specs import split_specs as split_estimators
from tests.conftest import run_cli


def grid(shapes, noises, estimators, **kw):
    return cmp.Grid(tuple(shapes), tuple(noises), tuple(estimators), **kw).cells()


def small_grid(estimators=("pca:k=12", "jet")):
    return grid(["sphere", "box"], [0.0, 0.01], estimators, points=3000, depth=5)


def test_split_estimators():
    assert split_estimators("pca:k=16,radius=0.1,jet,cmgnet:preset=fast") == [
        "pca:k=16,radius=0.1",
        "jet",
        "cmgnet:preset=fast",
    ]


def test_same_noisy_sample_for_every_estimator(tmp_path):
    rows = cmp.run_grid(small_grid(), tmp_path, progress=False)
    import numpy as np

    a = np.load(tmp_path / "cells" / f"{rows[2]['key']}.npz")["points"]  # sphere σ=0.01 pca
    b = np.load(tmp_path / "cells" / f"{rows[3]['key']}.npz")["points"]  # sphere σ=0.01 jet
    assert rows[2]["estimator"] != rows[3]["estimator"] and (a == b).all()


def test_resume_skips_finished_cells(tmp_path, monkeypatch):
    cells = small_grid()
    calls = []
    real = cmp.run_cell

    def interrupted(cell, out):
        if len(calls) == 3:
            raise KeyboardInterrupt  # the run is killed after three cells
        calls.append(cell.key)
        return real(cell, out)

    monkeypatch.setattr(cmp, "run_cell", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cmp.run_grid(cells, tmp_path, progress=False)
    assert len(calls) == 3
    calls.clear()
    monkeypatch.setattr(cmp, "run_cell", lambda c, o: (calls.append(c.key), real(c, o))[1])
    rows = cmp.run_grid(cells, tmp_path, progress=False)
    assert len(calls) == len(cells) - 3 and all(r["status"] == "ok" for r in rows)
    calls.clear()
    cmp.run_grid(cells, tmp_path, progress=False)
    assert calls == []


def test_failing_cell_is_recorded_and_run_goes_on(tmp_path):
    cells = grid(["sphere"], [0.0], ["pca:k=12", "cmgnet:weights=missing.pt"], points=2000, depth=5)
    rows = cmp.run_grid(cells, tmp_path, progress=False)
    assert rows[0]["status"] == "ok"
    assert rows[1]["status"] == "error" and "missing.pt" in rows[1]["error"]


def test_tables_schema_and_report_references_every_image(tmp_path):
    rows = cmp.run_grid(small_grid(), tmp_path, progress=False)
    cmp.write_tables(rows, tmp_path)
    with open(tmp_path / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 8 and set(cmp.CSV_COLUMNS) == set(table[0])
    data = json.loads((tmp_path / "results.json").read_text())
    assert {"versions", "seed", "seconds", "pgp_curve", "normal_cnd_deg", "smd"} <= set(data[0])
    summary = (tmp_path / "summary.md").read_text()
    assert "| pca:k=12 |" in summary and "σ=0.01" in summary
    plots = make_plots(rows, tmp_path)
    html = write_html(rows, plots, tmp_path).read_text()
    images = [n for group in plots.values() for n, _ in group]
    assert len(images) >= 5 and all((tmp_path / n).exists() for n in images)
    assert len(re.findall(r'<img [^>]*src="data:image/png;base64,', html)) == len(images)
    assert 'src="http' not in html and 'src="images/' not in html  # self-contained


class ReportParser(HTMLParser):
    """Images (src, alt, the link around them), tables (rows of cell texts), headings, definitions."""

    def __init__(self):
        super().__init__()
        self.images, self.tables, self.headings, self.defs, self.links = [], [], [], [], []
        self._text, self._where = [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append((a.get("src", ""), a.get("alt", ""), self.links[-1] if self.links else None))
        elif tag == "a":
            self.links.append(a.get("href"))
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th", "h3", "p"):
            self._where, self._text = (tag, a.get("class")), []

    def handle_endtag(self, tag):
        if tag == "a" and self.links:
            self.links.pop()
        if self._where and tag == self._where[0]:
            text = "".join(self._text).strip()
            if tag in ("td", "th"):
                self.tables[-1][-1].append(text)
            elif tag == "h3":
                self.headings.append(text)
            elif self._where[1] == "def":
                self.defs.append(text)
            self._where = None

    def handle_data(self, data):
        if self._where:
            self._text.append(data)


def test_report_html_has_every_image_table_definition_and_the_run(tmp_path):
    cells = grid(["torus", "sphere"], [0.0, 0.01], ["pca:k=12", "jet"], points=2500, depth=5)
    rows = cmp.run_grid(cells, tmp_path, progress=False)
    info = cmp.run_info(cmp.Grid(("torus", "sphere"), (0.0, 0.01), ("pca:k=12", "jet"), points=2500, depth=5))
    html = write_html(rows, make_plots(rows, tmp_path), tmp_path, info).read_text()
    doc = ReportParser()
    doc.feed(html)
    for src, alt, link in doc.images:
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
        assert alt and not re.fullmatch(r"[0-9a-f]{16}", alt)  # captions in words, not hashes
        assert link and (tmp_path / link).exists()  # full size one click away
    assert sum("per shape" in alt for _, alt, _ in doc.images) == len(cmp.SHAPE_METRICS)
    shown = [t[0][0] for t in doc.tables]  # each table's corner cell names its metric
    for metric in shown:
        assert metric in METRICS
    assert {"smd", "hausdorff", "fscore_t002", "normal_cnd_deg"} <= set(shown)
    assert len(doc.defs) == len(doc.tables) and all(d.endswith("is better).") for d in doc.defs)
    for table in doc.tables:  # one best value per column, in bold
        assert len({len(r) for r in table}) == 1
    assert html.count("<b>") >= len(doc.tables)
    assert "points per cloud: 2500" in html and "numpy" in html and "Poisson depth: 5" in html
    assert html.count('class="plotly-graph-div"') == 2  # a 3D view per shape
    assert "<script src=" not in html  # plotly.js inlined: one self-contained file


def test_cli_compare_exit_codes(tmp_path):
    r = run_cli(
        [
            "compare",
            "--shapes",
            "torus",
            "--noise",
            "0.006",
            "--estimators",
            "pca:k=16,jet",
            "--points",
            "3000",
            "--depth",
            "5",
            "-o",
            str(tmp_path / "c"),
        ]
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "c" / "report.html").exists()
    r = run_cli(
        [
            "compare",
            "--shapes",
            "torus",
            "--noise",
            "0",
            "--estimators",
            "cmgnet:weights=nope.pt",
            "--points",
            "2000",
            "--no-downstream",
            "-o",
            str(tmp_path / "d"),
        ]
    )
    assert r.exit_code == 1 and "1 of 1 cells failed" in r.stderr
    r = run_cli(["compare", "--shapes", "nosuchshape", "-o", str(tmp_path / "e")])
    assert r.exit_code == 2 and "unknown shape" in r.stderr


def test_a_local_dask_cluster_gives_the_same_rows(tmp_path):
    from cmgpipe.core.executors import DaskExecutor

    cells = grid(["torus"], [0.006], ["pca:k=12", "jet"], points=2000, downstream=False)
    serial = cmp.run_grid(cells, tmp_path / "a", progress=False)
    with DaskExecutor(workers=2) as ex:
        parallel = cmp.run_grid(cells, tmp_path / "b", executor=ex, progress=False)
    for a, b in zip(serial, parallel):
        assert a["key"] == b["key"] and a["normal_cnd_deg"] == b["normal_cnd_deg"]


def test_every_cell_runs_the_grid_s_outlier_filter():
    from cmgpipe.core.errors import ConfigError

    def step_names(**kw):
        grid = cmp.Grid.from_options(shapes="sphere", noise="0", estimators="pca:k=16", outliers="0.05", **kw)
        return [name for name, _ in grid.cells()[0].pipeline().steps]

    assert step_names()[:3] == ["load", "corrupt", "outliers"]
    assert "outliers" not in step_names(outlier_filter="none")
    assert step_names(outlier_filter="statistical:std_ratio=3")[2] == "outliers"
    with pytest.raises(ConfigError):
        cmp.Grid.from_options(shapes="sphere", noise="0", estimators="pca", outlier_filter="robust:rounds=0")
