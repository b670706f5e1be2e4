"""Paper-style normal evaluation: estimators × noise levels, RMSE and CND (PCPNet protocol).

Each test shape is sampled to ``points`` points (exact normals), corrupted at each noise level
(σ × bbox diagonal), and scored at ``queries`` seeded query points: per shape the RMS unoriented
angle, then the plain mean over shapes (spec §9.2). PCA's k is chosen per noise level on the
validation shapes, from ``pca_ks``.
"""
from __future__ import annotations

import logging
from typing import Dict, List, Sequence

import numpy as np

from models.cmgnet.data import TrainingCloud, load_sources
from stages.score import rms, unoriented_angles_deg

log = logging.getLogger(__name__)


def query_indices(cloud: TrainingCloud, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, len(cloud.points)])
    return np.sort(rng.choice(len(cloud.points), size=min(n, len(cloud.points)), replace=False))


def score_estimator(est, clouds: Sequence[TrainingCloud], queries: int, seed: int = 0) -> Dict[float, Dict[str, float]]:
    """{noise: {"rmse": mean over shapes, "cnd": mean over shapes}} for one estimator."""
    per: Dict[float, Dict[str, List[float]]] = {}
    for c in clouds:
        q = query_indices(c, queries, seed)
        n = est.estimate(c.points, q)
        d = per.setdefault(c.noise, {"rmse": [], "cnd": []})
        d["rmse"].append(rms(unoriented_angles_deg(n, c.annotated[q])))
        d["cnd"].append(rms(unoriented_angles_deg(n, c.cnd[q])))
    return {k: {m: float(np.mean(v)) for m, v in d.items()} for k, d in sorted(per.items())}


def evaluate(test_specs: List[str], val_specs: List[str], estimators: Dict[str, object], points: int = 100_000,
             queries: int = 2000, noise_levels=(0.0, 0.00125, 0.006, 0.012), pca_ks=(16, 32, 64, 128, 256),
             seed: int = 0) -> dict:
    """Run the table. ``estimators``: name → estimator object (PCA with validated k is added)."""
    from models.pca import PCAEstimator

    test = load_sources(test_specs, points, noise_levels, seed=seed + 100)
    val = load_sources(val_specs, points, noise_levels, seed=seed + 200) if val_specs else test
    val_scores = {k: score_estimator(PCAEstimator(k=k), val, queries // 2, seed) for k in pca_ks}
    best_k = {s: min(pca_ks, key=lambda k: val_scores[k][s]["cnd"]) for s in noise_levels}
    table = {"pca (val. k)": {}}
    for s in noise_levels:
        clouds = [c for c in test if c.noise == s]
        table["pca (val. k)"][s] = {**score_estimator(PCAEstimator(k=best_k[s]), clouds, queries, seed)[s],
                                    "k": best_k[s]}
    for name, est in estimators.items():
        log.info("evaluating %s", name)
        table[name] = score_estimator(est, test, queries, seed)
    return {"table": {e: {f"{s:g}": v for s, v in row.items()} for e, row in table.items()},
            "pca_best_k": {f"{s:g}": k for s, k in best_k.items()},
            "test_clouds": sorted({c.name.split("@")[0] for c in test}),
            "val_clouds": sorted({c.name.split("@")[0] for c in val}),
            "points": points, "queries_per_cloud": queries}


def markdown_table(result: dict) -> str:
    """Rows: estimators; columns: noise levels × (RMSE, CND), plus the mean."""
    table = result["table"]
    noises = list(next(iter(table.values())).keys())
    head = "| estimator | " + " | ".join(f"σ={n} RMSE | σ={n} CND" for n in noises) + " | mean RMSE | mean CND |"
    lines = [head, "|" + "---|" * (2 * len(noises) + 3)]
    for e, row in table.items():
        vals = []
        for n in noises:
            vals += [f"{row[n]['rmse']:.2f}", f"{row[n]['cnd']:.2f}"]
        mr = np.mean([row[n]["rmse"] for n in noises])
        mc = np.mean([row[n]["cnd"] for n in noises])
        lines.append(f"| {e} | " + " | ".join(vals) + f" | {mr:.2f} | {mc:.2f} |")
    ks = ", ".join(f"σ={s}: k={k}" for s, k in result["pca_best_k"].items())
    return "\n".join(lines) + f"\n\nPCA k chosen on the validation shapes per noise level: {ks}."
