"""Comparison plots and the self-contained HTML report.

Figures are plain ``matplotlib.figure.Figure`` objects rendered straight to PNG: no pyplot, no
process-wide backend choice."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from cmgpipe.app.compare import (
    PGP_CURVE,
    SHAPE_METRICS,
    TABLE_METRICS,
    _mean,
    header_lines,
    metric_heading,
    paper_table,
    series_label,
    shape_table,
)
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
    """A 2 × 2 figure: normal CND, normal RMSE, SMD and the tightest F-score against noise (means over
    shapes), one line per estimator; titles and axes from the metric table."""
    ok = [r for r in rows if r["status"] == "ok"]
    keys = [k for k in ("normal_cnd_deg", "normal_rmse_deg", "smd", "fscore_t002") if any(k in r for r in ok)]
    keys = keys or ["normals_seconds"]
    cols = min(2, len(keys))
    nrows = (len(keys) + cols - 1) // cols
    fig, axes = _figure(nrows, cols, figsize=(5.2 * cols, 3.8 * nrows))
    noises = sorted({r["noise"] for r in ok})
    label = series_label(ok)
    for i, k in enumerate(keys):
        ax = axes[i // cols][i % cols]
        for est in dict.fromkeys(label(r) for r in ok):
            ys = [_mean([r.get(k) for r in ok if label(r) == est and r["noise"] == n]) for n in noises]
            ax.plot(noises, ys, marker="o", label=est)
        m = METRICS[k]
        ax.set(
            xlabel="noise σ (fraction of diagonal)",
            ylabel=f"{m.label} ({m.unit})" if m.unit else m.label,
            title=f"{m.label}: {m.better} is better",
        )
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useOffset=False)
        ax.grid(alpha=0.3)
    for j in range(len(keys), nrows * cols):
        axes[j // cols][j % cols].set_axis_off()
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out / "metrics_vs_noise.png")


def pareto(rows, out: Path) -> str:
    """Accuracy (CND) against seconds of the normals stage (after a warm-up), one point per estimator
    (mean over cells)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ok = [r for r in rows if r["status"] == "ok" and r.get("normal_cnd_deg") is not None]
    fig, axes = _figure(figsize=(6, 4.2))
    ax = axes[0][0]
    label = series_label(ok)
    for est in dict.fromkeys(label(r) for r in ok):
        rs = [r for r in ok if label(r) == est]
        x, y = _mean([r["normals_seconds"] for r in rs]), _mean([r["normal_cnd_deg"] for r in rs])
        ax.scatter([x], [y], s=40)
        ax.annotate(est, (x, y), fontsize=8, xytext=(5, 4), textcoords="offset points")
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))  # labels at 1-2-5 steps
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.margins(x=0.35, y=0.15)  # room for the labels of the outermost points
    ax.set(
        xlabel="seconds of the normals stage (mean per cloud, after a warm-up)",
        ylabel="normal CND (deg, mean)",
        title="accuracy vs time (lower left is better)",
    )
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _save(fig, out / "pareto.png")


def heatmap(rows, metric: str, out: Path) -> str:
    """Shapes × estimators: ``metric`` (mean over noise levels) as colours with the values written in,
    the best estimator of each shape framed."""
    from matplotlib.patches import Rectangle

    ok = [r for r in rows if r["status"] == "ok" and r.get(metric) is not None]
    label = series_label(ok)
    ests = list(dict.fromkeys(label(r) for r in ok))
    shapes = list(dict.fromkeys(r["shape_name"] for r in ok))
    vals = np.array(
        [
            [_mean([r[metric] for r in ok if label(r) == e and r["shape_name"] == s]) for e in ests]
            for s in shapes
        ]
    )
    m = METRICS[metric]
    fig, axes = _figure(figsize=(1.4 + 1.3 * len(ests), 0.9 + 0.45 * len(shapes)))
    ax = axes[0][0]
    im = ax.imshow(vals, cmap="viridis_r" if m.better == "lower" else "viridis", aspect="auto")
    norm = im.norm
    for i in range(len(shapes)):
        for j in range(len(ests)):
            shade = norm(vals[i, j]) if np.isfinite(vals[i, j]) else 0.0
            light = shade < 0.45 if m.better == "lower" else shade > 0.55  # pale cells take dark text
            ax.text(
                j, i, m.format(vals[i, j]), ha="center", va="center", fontsize=7, color="k" if light else "w"
            )
        row = vals[i]
        if np.isfinite(row).any() and len(ests) > 1:
            j = int(np.nanargmin(row) if m.better == "lower" else np.nanargmax(row))
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2))
    ax.set_xticks(range(len(ests)), ests, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(shapes)), shapes, fontsize=8)
    ax.set_title(f"{m.label} per shape ({m.better} is better; best framed)", fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8, label=m.unit or None)
    fig.tight_layout()
    return _save(fig, out / f"heatmap_{metric}.png")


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
        fig.suptitle(cell_caption(r), fontsize=9)
        name = _save(fig, out / "images" / (r["key"] + ".png"))
        names.append((f"images/{name}", cell_caption(r)))
    return names


def cell_caption(r: dict) -> str:
    """What a cell ran, in words."""
    orient = f", orientation {r['orient']}" if r.get("orient") else ""
    return f"{r['shape_name']}, noise σ={r['noise']:g}, {r['estimator']}{orient}"


def interactive_views(rows, out: Path, points: int = 4000) -> str:
    """Per shape, at its highest noise level: the cloud coloured by normal angle error and the
    reconstruction's vertices coloured by distance to GT, as rotatable 3D plots (plotly; subsampled; one
    legend entry per estimator, the first shown). An HTML fragment with plotly.js inlined once."""
    try:
        import plotly.graph_objects as go
        from plotly.subplots import make_subplots
    except ImportError:  # pragma: no cover - plotly is a dependency
        return ""
    ok = [r for r in rows if r["status"] == "ok" and (out / "cells" / f"{r['key']}.npz").exists()]
    label = series_label(ok)
    parts = []
    for shape in dict.fromkeys(r["shape_name"] for r in ok):
        mine = [r for r in ok if r["shape_name"] == shape]
        top = max(r["noise"] for r in mine)
        fig = make_subplots(
            1,
            2,
            specs=[[{"type": "scene"}, {"type": "scene"}]],
            subplot_titles=("cloud: normal angle error (deg)", "reconstruction: distance to GT (/diag)"),
        )
        for i, r in enumerate(r for r in mine if r["noise"] == top):
            d = np.load(out / "cells" / f"{r['key']}.npz")
            rng = np.random.default_rng(0)
            shown = True if i == 0 else "legendonly"
            if "angle_err" in d:
                sel = rng.choice(len(d["points"]), size=min(points, len(d["points"])), replace=False)
                p, err = d["points"][sel], np.nan_to_num(d["angle_err"][sel], nan=90.0)
                fig.add_trace(_scatter3d(go, p, err, 30, label(r), shown, i == 0, 0.45), 1, 1)
            if "mesh_dist" in d:
                v, dist = d["mesh_vertices"], d["mesh_dist"]
                sel = rng.choice(len(v), size=min(points, len(v)), replace=False)
                fig.add_trace(_scatter3d(go, v[sel], dist[sel], 0.01, label(r), shown, i == 0, 1.02), 1, 2)
        fig.update_layout(
            title=f"{shape}, noise σ={top:g}", height=430, margin=dict(l=0, r=0, t=60, b=0), legend_x=0
        )
        parts.append(fig.to_html(full_html=False, include_plotlyjs=not parts))
    return "".join(parts)


def _scatter3d(go, p, values, vmax, name, visible, colorbar, bar_x):
    p, values = np.asarray(p, np.float32), np.asarray(values, np.float32)  # float32: half the bytes
    return go.Scatter3d(
        x=p[:, 0],
        y=p[:, 1],
        z=p[:, 2],
        mode="markers",
        name=name,
        legendgroup=name,
        visible=visible,
        marker=dict(
            size=1.6,
            color=values,
            cmin=0,
            cmax=vmax,
            colorscale="Inferno",
            colorbar=dict(x=bar_x, len=0.7, thickness=10) if colorbar else None,
            showscale=bool(colorbar),
        ),
    )


def make_plots(rows, out_dir) -> Dict[str, List[str]]:
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    if not any(r["status"] == "ok" for r in rows):
        return {"pgp": [], "noise": [], "pareto": [], "heatmaps": [], "errors": []}
    shapes = {r["shape_name"] for r in rows}
    heat = [m for m in SHAPE_METRICS if len(shapes) > 1 and any(m in r for r in rows if r["status"] == "ok")]
    return {
        "pgp": [(n, f"PGP curve at noise {n[len('pgp_noise_') : -4]}") for n in pgp_curves(rows, out)],
        "noise": [(metrics_vs_noise(rows, out), "metrics against noise (means over shapes)")],
        "pareto": [(pareto(rows, out), "accuracy against time")],
        "heatmaps": [(heatmap(rows, m, out), f"{METRICS[m].label} per shape and estimator") for m in heat],
        "errors": error_images(rows, out),
    }


def _md_table_to_html(md: str) -> str:
    lines = [ln for ln in md.splitlines() if ln.startswith("|") and not ln.startswith("|---")]
    cells = [[_md_inline(c.strip()) for c in ln.strip("|").split("|")] for ln in lines]
    head = "".join(f"<th>{c}</th>" for c in cells[0])
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in cells[1:])
    return f"<table><tr>{head}</tr>{body}</table>"


STYLE = """body{font-family:sans-serif;max-width:1200px;margin:2em auto}
table{border-collapse:collapse;margin:1em 0}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}figure{display:inline-block;margin:6px}
img{max-width:560px}figure.wide img{max-width:100%}p.def{color:#444;font-size:90%}
ul.run{font-size:90%;color:#333}"""


def _md_inline(text: str) -> str:
    """Escape, then markdown bold (``**x**``) as <b>."""
    parts = html.escape(text).split("**")
    return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(parts))


def write_html(rows, plots: Dict[str, list], out_dir, info: Optional[dict] = None) -> Path:
    """One self-contained report.html: what was run, every table (definitions, units, best in bold), every
    image embedded as base64 and linked to its full-size file, captioned in words."""
    out = Path(out_dir)
    ok = [r for r in rows if r["status"] == "ok"]
    bad = [r for r in rows if r["status"] != "ok"]

    def img(item):
        name, caption = item
        data = base64.b64encode((out / name).read_bytes()).decode()
        return (
            f'<figure><a href="{html.escape(name)}"><img alt="{html.escape(caption)}" '
            f'src="data:image/png;base64,{data}"></a>'
            f"<figcaption>{html.escape(caption)} (click for full size)</figcaption></figure>"
        )

    sections = []
    for metric in TABLE_METRICS:
        if any(metric in r for r in ok):
            m = METRICS[metric]
            sections.append(
                f'<h3 id="{metric}">{html.escape(m.label)} ({metric})</h3>'
                f"<p class=def>{html.escape(metric_heading(metric))}</p>"
                + _md_table_to_html(paper_table(rows, metric))
            )
    shapes = {r["shape_name"] for r in rows}
    per_shape = ""
    if len(shapes) > 1:
        per_shape = "<h2>By shape</h2>" + "".join(
            f"<h3>{html.escape(METRICS[m].label)} ({m}) by shape</h3>"
            f"<p class=def>{html.escape(metric_heading(m))}</p>" + _md_table_to_html(shape_table(rows, m))
            for m in SHAPE_METRICS
            if any(m in r for r in ok)
        )
    head = "".join(f"<li>{html.escape(line[2:])}</li>" for line in header_lines(info))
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
<h2>What was run</h2><ul class=run>{head}</ul>
<p>{len(ok)} cells ok, {len(bad)} failed. Orientation: {html.escape(orient)} (oracle: sign from ground truth).
Angles are unoriented, in degrees; lengths are fractions of the GT bounding-box diagonal. Tables by noise
level are means over shapes; the best value of each column is in <b>bold</b>. Seconds leave out a warm-up
run of each estimator.</p>
<h2>Tables</h2>{"".join(sections)}
{per_shape}{"".join(img(n) for n in plots.get("heatmaps", []))}
<h2>PGP curves</h2>{"".join(img(n) for n in plots["pgp"])}
<h2>Metrics against noise</h2>{"".join(img(n) for n in plots["noise"])}
<h2>Accuracy against time</h2>{"".join(img(n) for n in plots["pareto"])}
<h2>Per-point errors</h2>{"".join(img(n) for n in plots["errors"])}
<h2>Interactive 3D views</h2><p>Drag to rotate; click an estimator in the legend to show it.</p>
{interactive_views(rows, out)}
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
