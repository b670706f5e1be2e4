"""The one table of metrics: name, definition, unit, which direction is better, display format.

Reports, the CLI's tables, ``compare``'s CSV and summaries, and the plots all read it; a metric
that is not here is not shown anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

FSCORE_THRESHOLDS = (0.002, 0.005)  # besides ``fscore`` at its own tau (0.01 by default)


def fscore_key(tau: float) -> str:
    """The metric name of the F-score at a fixed threshold: 0.002 → ``fscore_t002``."""
    return f"fscore_t{f'{tau:.3f}'.split('.')[1]}"


@dataclass(frozen=True)
class Metric:
    """One metric: ``better`` is "lower" or "higher"; ``fmt`` formats a value for display."""

    name: str
    label: str
    definition: str
    unit: str
    better: str
    fmt: str
    family: str  # "surface", "normals", "orientation", "cloud" or "time"
    headline: bool = False  # printed by ``reconstruct``/``score`` and tabulated by ``compare``

    def format(self, value: Optional[float]) -> str:
        if value is None or value != value:
            return "n/a"
        return self.fmt.format(value)


METRICS: Dict[str, Metric] = {
    m.name: m
    for m in (
        Metric(
            "cd",
            "Chamfer distance",
            "mean squared nearest distance recon→GT plus GT→recon (paper Eq. 1), "
            "distances divided by the GT bbox diagonal",
            "diag²",
            "lower",
            "{:.4g}",
            "surface",
            True,
        ),
        Metric(
            "smd",
            "surface mean distance",
            "0.5 * (mean distance recon→GT surface + mean distance GT→recon surface) / GT diagonal",
            "diag",
            "lower",
            "{:.5g}",
            "surface",
            True,
        ),
        Metric(
            "hausdorff",
            "Hausdorff distance",
            "max of both one-sided maximum distances / GT diagonal",
            "diag",
            "lower",
            "{:.4g}",
            "surface",
            True,
        ),
        Metric(
            "fscore",
            "F-score",
            "harmonic mean of precision (recon samples within tau of GT) and recall (GT "
            "samples within tau of recon), tau = fscore_tau of the GT diagonal",
            "",
            "higher",
            "{:.4f}",
            "surface",
            True,
        ),
        Metric(
            "precision",
            "precision",
            "fraction of recon samples within tau of the GT surface",
            "",
            "higher",
            "{:.4f}",
            "surface",
        ),
        Metric(
            "recall",
            "recall",
            "fraction of GT samples within tau of the reconstruction",
            "",
            "higher",
            "{:.4f}",
            "surface",
        ),
        Metric("fscore_tau", "F-score tau", "the F-score threshold tau", "diag", "", "{:g}", "surface"),
        *(
            Metric(
                fscore_key(t),
                f"F-score at τ={t:g}",
                f"F-score with tau = {t:g} of the GT diagonal (a tighter threshold separates "
                "reconstructions that all score 1.000 at 0.01)",
                "",
                "higher",
                "{:.4f}",
                "surface",
            )
            for t in FSCORE_THRESHOLDS
        ),
        Metric(
            "normal_rmse_deg",
            "normal RMSE",
            "RMS unoriented angle to the annotated normals of the query points",
            "deg",
            "lower",
            "{:.2f}",
            "normals",
            True,
        ),
        Metric(
            "normal_cnd_deg",
            "normal CND",
            "RMS unoriented angle to the normal of the closest clean-surface point (Chamfer normal distance)",
            "deg",
            "lower",
            "{:.2f}",
            "normals",
            True,
        ),
        *(
            Metric(
                f"pgp{a}",
                f"PGP({a}°)",
                f"fraction of query points with unoriented CND angle error below {a} degrees",
                "",
                "higher",
                "{:.3f}",
                "normals",
            )
            for a in (5, 10, 15, 20, 25, 30)
        ),
        Metric(
            "pgp_auc",
            "PGP AUC",
            "area under the PGP curve over 0..30 degrees, normalised to [0, 1]",
            "",
            "higher",
            "{:.3f}",
            "normals",
            True,
        ),
        Metric(
            "orientation_error_rate",
            "orientation errors",
            "fraction of oriented normals pointing against the ground-truth normal",
            "",
            "lower",
            "{:.4g}",
            "orientation",
            True,
        ),
        Metric(
            "orientation_flip_rate",
            "sign flips",
            "fraction of oriented normals pointing against the ground-truth normal among those whose line "
            "lies within 60° of it (a normal further off, e.g. the adjacent face's at a crease, has no sign "
            "to get wrong)",
            "",
            "lower",
            "{:.4g}",
            "orientation",
            True,
        ),
        Metric(
            "orientation_uncertainty",
            "orientation uncertainty",
            "fraction of points whose sign their 16 nearest neighbours do not confirm (|cos|-weighted "
            "agreement below 0.5); needs no ground truth",
            "",
            "lower",
            "{:.4g}",
            "orientation",
            True,
        ),
        Metric(
            "outliers_removed",
            "outliers removed",
            "points the outlier filter removed before the normals (isolated for their neighbourhood, or off "
            "their neighbours' plane, with the default robust filter)",
            "points",
            "",
            "{:.0f}",
            "cloud",
            True,
        ),
        Metric(
            "outlier_share",
            "outlier share",
            "the removed points' share of the cloud",
            "",
            "",
            "{:.4g}",
            "cloud",
        ),
        Metric(
            "noise_ratio",
            "noise ratio",
            "median λ3 / (λ1 + λ2 − 2λ3) of the 32-nearest neighbourhoods of 2,000 random points of the "
            "cloud before denoising: 0 on a clean plane, 2σ²/r² with noise σ in radius r; the denoise "
            "stage leaves a cloud below its skip_below as it is",
            "",
            "lower",
            "{:.4g}",
            "cloud",
        ),
        Metric(
            "normals_seconds", "normals time", "seconds of the normals stage", "s", "lower", "{:.2f}", "time"
        ),
    )
}


def headline() -> List[Metric]:
    """The headline metrics in table order."""
    return [m for m in METRICS.values() if m.headline]


def by_family(family: str) -> List[str]:
    return [m.name for m in METRICS.values() if m.family == family]


def definitions() -> Dict[str, str]:
    """name → "definition (unit; better)" for reports."""
    out = {}
    for m in METRICS.values():
        extra = "; ".join(x for x in (m.unit and f"unit {m.unit}", m.better and f"{m.better} is better") if x)
        out[m.name] = m.definition + (f" ({extra})" if extra else "")
    return out


def format_table(metrics: dict) -> str:
    """The headline metrics present in ``metrics`` as aligned ``name  value`` lines."""
    rows = [(m.name, m.format(metrics[m.name])) for m in headline() if metrics.get(m.name) is not None]
    if not rows:
        return "(no ground truth: no metrics)"
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
