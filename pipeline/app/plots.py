"""Comparison plots and the self-contained HTML report.

Figures are plain ``matplotlib.figure.Figure`` objects rendered straight to PNG: no pyplot, no
process-wide backend choice."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Dict, List

import numpy as np

from cmgpipe.app.compare import PGP_CURVE, TABLE_METRICS, paper_table, series_label
from cmgpipe.core.io import atomic_path, write_text
from cmgpipe.core.metric_table import METRICS


def _figure(rows: int = 1, cols: int = 1, figsize=(5, 3.6)):
    """(figure, (rows, cols) array of axes)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(rows, cols, squeeze=False)


def _save(fig, path: Path) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    return path.name


def pgp_curves(rows, out: Path) -> List[str]:
    """One PNG per noise level: PGP(α) for α = 0…30°, mean over shapes, one line per estimator."""
    names = []
    ok = [r for r in rows if r["status"] == "ok" and r.get("pgp_curve")]
    for noise in sorted({r["noise"] for r in ok}):
        fig, axes = _figure()
        ax = axes[0][0]
        label = series_label(ok)
        for est in dict.fromkeys(label(r) for r in ok):
            curves = [r["pgp_curve"] for r in ok if r["noise"] == noise and label(r) == est]
            if curves:
                ax.plot(PGP_CURVE, np.mean(curves, axis=0), label=est)
        ax.set(
            xlabel="angle threshold (deg)",
            ylabel="PGP (fraction below)",
            title=f"PGP, noise {noise:g}",
            ylim=(0, 1),
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        names.append(_save(fig, out / f"pgp_noise_{noise:g}.png"))
    return names


def metrics_vs_noise(rows, out: Path) -> str:
    ok = [r for r in rows if r["status"] == "ok"]
    keys = [k for k in ("normal_cnd_deg", "normal_rmse_deg", "smd", "fscore") if any(k in r for r in ok)]
    keys = keys or ["normals_seconds"]
    fig, axes = _figure(1, len(keys), figsize=(4 * len(keys), 3.4))
    noises = sorted({r["noise"] for r in ok})
    for ax, k in zip(axes[0], keys):
        label = series_label(ok)
        for est in dict.fromkeys(label(r) for r in ok):
            ys = [
                np.nanmean([r.get(k, np.nan) for r in ok if label(r) == est and r["noise"] == n] or [np.nan])
                for n in noises
            ]
            ax.plot(noises, ys, marker="o", label=est)
        ax.set(
            xlabel="noise (fraction of diagonal)",
            title=METRICS[k].label,
            ylabel=f"{k} ({METRICS[k].unit})" if METRICS[k].unit else k,
        )
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    return _save(fig, out / "metrics_vs_noise.png")


def pareto(rows, out: Path) -> str:
    """Accuracy (CND) against seconds of the normals stage, one point per estimator (mean)."""
    ok = [r for r in rows if r["status"] == "ok" and r.get("normal_cnd_deg") is not None]
    fig, axes = _figure()
    ax = axes[0][0]
    label = series_label(ok)
    for est in dict.fromkeys(label(r) for r in ok):
        rs = [r for r in ok if label(r) == est]
        x, y = np.mean([r["normals_seconds"] for r in rs]), np.mean([r["normal_cnd_deg"] for r in rs])
        ax.scatter([x], [y], s=40)
        ax.annotate(est, (x, y), fontsize=8, xytext=(4, 4), textcoords="offset points")
    ax.set(
        xscale="log",
        xlabel="normals seconds (mean per cloud)",
        ylabel="CND (deg, mean)",
        title="accuracy vs time (lower left is better)",
    )
    ax.grid(alpha=0.3, which="both")
    return _save(fig, out / "pareto.png")


def _view(pts, azim=35.0, elev=25.0):
    """(N, 3) → screen (N, 2) and depth (N,) of an orthographic oblique view (azimuth about z, then
    elevation)."""
    a, e = np.radians(azim), np.radians(elev)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    q = (pts - pts.mean(0)) @ (rx @ rz).T
    return q[:, [0, 2]], q[:, 1]


def _scatter_view(ax, pts, vals, vmax, title):
    xy, depth = _view(pts)
    order = np.argsort(-depth)  # paint far to near
    sc = ax.scatter(xy[order, 0], xy[order, 1], c=vals[order], s=1.5, cmap="inferno", vmin=0, vmax=vmax)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=8)
    return sc


def error_images(rows, out: Path, max_cells: int = 12) -> List[str]:
    """Per cell: the cloud coloured by angle error and the reconstruction's vertices coloured by
    distance to ground truth (orthographic oblique view, matplotlib, headless)."""
    names = []
    ok = [r for r in rows if r["status"] == "ok"]
    # prefer the noisiest level: where estimators differ most
    ok.sort(key=lambda r: (-r["noise"], r["shape_name"], r["estimator"]))
    for r in ok[:max_cells]:
        f = out / "cells" / f"{r['key']}.npz"
        if not f.exists():
            continue
        d = np.load(f)
        has_mesh = "mesh_dist" in d
        fig, axes = _figure(1, 2 if has_mesh else 1, figsize=(7 if has_mesh else 3.6, 3.4))
        if "angle_err" in d:
            err = np.nan_to_num(d["angle_err"], nan=90.0)
            sc = _scatter_view(axes[0][0], d["points"], err, 30, f"angle error (deg) {r['estimator']}")
            fig.colorbar(sc, ax=axes[0][0], shrink=0.7)
        if has_mesh:
            v, dist = d["mesh_vertices"], d["mesh_dist"]
            sel = np.random.default_rng(0).choice(len(v), size=min(30_000, len(v)), replace=False)
            sc = _scatter_view(axes[0][1], v[sel], dist[sel], 0.01, "recon. distance to GT (/diag)")
            fig.colorbar(sc, ax=axes[0][1], shrink=0.7)
        fig.suptitle(f"{r['shape_name']}  noise {r['noise']:g}  {r['estimator']}", fontsize=9)
        names.append(_save(fig, out / "images" / f"{r['key']}.png"))
    return [f"images/{n}" for n in names]


def make_plots(rows, out_dir) -> Dict[str, List[str]]:
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    if not any(r["status"] == "ok" for r in rows):
        return {"pgp": [], "noise": [], "pareto": [], "errors": []}
    return {
        "pgp": pgp_curves(rows, out),
        "noise": [metrics_vs_noise(rows, out)],
        "pareto": [pareto(rows, out)],
        "errors": error_images(rows, out),
    }


def _md_table_to_html(md: str) -> str:
    lines = [ln for ln in md.splitlines() if ln.startswith("|") and not ln.startswith("|---")]
    cells = [[html.escape(c.strip()) for c in ln.strip("|").split("|")] for ln in lines]
    head = "".join(f"<th>{c}</th>" for c in cells[0])
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in cells[1:])
    return f"<table><tr>{head}</tr>{body}</table>"


STYLE = """body{font-family:sans-serif;max-width:1200px;margin:2em auto}
table{border-collapse:collapse;margin:1em 0}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}figure{display:inline-block;margin:6px}
img{max-width:560px}"""


def write_html(rows, plots: Dict[str, List[str]], out_dir) -> Path:
    """One self-contained report.html: tables and every image embedded as base64."""
    out = Path(out_dir)
    ok = [r for r in rows if r["status"] == "ok"]
    bad = [r for r in rows if r["status"] != "ok"]

    def img(name):
        data = base64.b64encode((out / name).read_bytes()).decode()
        return (
            f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(name)}</figcaption></figure>"
        )

    sections = []
    for metric in TABLE_METRICS:
        if any(metric in r for r in ok):
            m = METRICS[metric]
            unit = f"; unit {m.unit}" if m.unit else ""
            sections.append(
                f"<h3>{html.escape(m.label)} ({metric})</h3><p>{html.escape(m.definition)} "
                f"({html.escape(m.better)} is better{html.escape(unit)}).</p>"
                + _md_table_to_html(paper_table(rows, metric))
            )
    orient = ", ".join(sorted({r["orient"] for r in rows}))
    failed = ""
    if bad:
        items = "".join(
            f"<li>{html.escape(r['shape_name'])} {r['noise']:g} {html.escape(r['estimator'])}: "
            f"{html.escape(r['error'])}</li>"
            for r in bad
        )
        failed = f"<h2>Failed cells</h2><ul>{items}</ul>"
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>cmgpipe compare</title>
<style>{STYLE}</style></head><body>
<h1>Normal estimators: accuracy and downstream quality</h1>
<p>{len(ok)} cells ok, {len(bad)} failed. Orientation: {html.escape(orient)} (oracle: sign from ground truth).
Angles are unoriented, in degrees; lengths are fractions of the GT bounding-box diagonal.
Values are means over shapes.</p>
<h2>Tables</h2>{"".join(sections)}
<h2>PGP curves</h2>{"".join(img(n) for n in plots["pgp"])}
<h2>Metrics against noise</h2>{"".join(img(n) for n in plots["noise"])}
<h2>Accuracy against time</h2>{"".join(img(n) for n in plots["pareto"])}
<h2>Per-point errors</h2>{"".join(img(n) for n in plots["errors"])}
{failed}
</body></html>"""
    write_text(out / "report.html", doc)
    return out / "report.html"


def write_batch_html(rows, summary_md: str, out_dir) -> Path:
    """report.html of a batch: the summary table, each scan's outputs linked, failures listed."""
    out = Path(out_dir)
    links = "".join(
        f'<li>{html.escape(r["name"])}: <a href="scans/{html.escape(r["name"])}/mesh.ply">mesh.ply</a>, '
        f'<a href="scans/{html.escape(r["name"])}/points.ply">points.ply</a>, '
        f'<a href="scans/{html.escape(r["name"])}/report.json">report.json</a></li>'
        for r in rows
        if r["status"] == "ok"
    )
    body = _md_table_to_html("\n".join(ln for ln in summary_md.splitlines() if ln.startswith("|")))
    failed = [r for r in rows if r["status"] != "ok"]
    fail_html = (
        "<h2>Failed scans</h2><ul>"
        + "".join(f"<li>{html.escape(r['name'])}: {html.escape(r['error'])}</li>" for r in failed)
        + "</ul>"
        if failed
        else ""
    )
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>cmgpipe batch</title>
<style>{STYLE}</style></head><body>
<h1>Batch: {len(rows) - len(failed)} of {len(rows)} scans ok</h1>
<p>Lengths are fractions of each scan's GT bounding-box diagonal; angles in degrees; seconds and peak
resident memory (MB) per scan, on its worker.</p>
{body}<h2>Outputs</h2><ul>{links}</ul>{fail_html}
</body></html>"""
    write_text(out / "report.html", doc)
    return out / "report.html"
