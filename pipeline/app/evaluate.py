"""Paper-style normal evaluation: estimators × noise levels, RMSE and CND (PCPNet protocol).

Each test shape is sampled to ``points`` points (exact normals), corrupted at each noise level
(σ × bbox diagonal), and scored at ``queries`` seeded query points: per shape the RMS unoriented
angle, then the plain mean over shapes (spec §9.2). PCA's k is chosen per noise level on the
validation shapes, from ``pca_ks``.
"""

from __future__ import annotations

import logging
from typing import Dict, List, Sequence, Tuple

import numpy as np

from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
from cmgpipe.models.cmgnet.data import TrainingCloud, load_sources
from cmgpipe.models.pca import PCAEstimator

log = logging.getLogger(__name__)

TEST_SEED, VAL_SEED = 100, 200  # added to ``evaluate``'s seed: the noise draws of test and validation clouds


def query_indices(cloud: TrainingCloud, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, len(cloud.points)])
    return np.sort(rng.choice(len(cloud.points), size=min(n, len(cloud.points)), replace=False))


def angles_per_cloud(
    est, clouds: Sequence[TrainingCloud], queries: int, seed: int = 0
) -> Dict[float, List[Tuple[np.ndarray, np.ndarray]]]:
    """{noise: [(annotated-normal angles (Q,), CND angles (Q,)) per cloud, in ``clouds`` order]}, degrees."""
    per: Dict[float, List[Tuple[np.ndarray, np.ndarray]]] = {}
    for c in clouds:
        q = query_indices(c, queries, seed)
        n = est.estimate(c.points, q)
        per.setdefault(c.noise, []).append(
            (unoriented_angles_deg(n, c.annotated[q]), unoriented_angles_deg(n, c.cnd[q]))
        )
    return dict(sorted(per.items()))


def summarise(per: Dict[float, List[Tuple[np.ndarray, np.ndarray]]]) -> Dict[float, Dict[str, float]]:
    """Per noise level: RMS angle per cloud, then the plain mean over clouds ("rmse", "cnd")."""
    return {
        s: {"rmse": float(np.mean([rms(a) for a, _ in v])), "cnd": float(np.mean([rms(c) for _, c in v]))}
        for s, v in per.items()
    }


def score_estimator(
    est, clouds: Sequence[TrainingCloud], queries: int, seed: int = 0
) -> Dict[float, Dict[str, float]]:
    """{noise: {"rmse": mean over shapes, "cnd": mean over shapes}} for one estimator."""
    return summarise(angles_per_cloud(est, clouds, queries, seed))


def paired_difference(
    a: Sequence[np.ndarray], b: Sequence[np.ndarray], resamples: int = 1000, seed: int = 0
) -> Tuple[float, float]:
    """Mean-over-clouds RMS angle of ``a`` minus that of ``b`` (per-cloud angle arrays at the same
    query points) and its bootstrap standard error: query points resampled with replacement within
    each cloud, the same draw for both (paired). Captures query sampling, not the noise draw."""
    rng = np.random.default_rng(seed)
    diff = float(np.mean([rms(x) for x in a]) - np.mean([rms(y) for y in b]))
    boots = np.zeros(resamples)
    for xa, xb in zip(a, b):
        if len(xa) != len(xb):
            raise ValueError("paired_difference: both estimators must be scored at the same query points")
        i = rng.integers(0, len(xa), size=(resamples, len(xa)))
        boots += np.sqrt(np.mean(xa[i] ** 2, axis=1)) - np.sqrt(np.mean(xb[i] ** 2, axis=1))
    return diff, float(np.std(boots / len(a), ddof=1))


def evaluate(
    test_specs: List[str],
    val_specs: List[str],
    estimators: Dict[str, object],
    points: int = 100_000,
    queries: int = 2000,
    noise_levels=(0.0, 0.00125, 0.006, 0.012),
    pca_ks=(16, 32, 64, 128, 256),
    seed: int = 0,
) -> dict:
    """Run the table. ``estimators``: name → estimator object (PCA with validated k is added)."""
    test = load_sources(test_specs, points, noise_levels, seed=seed + TEST_SEED)
    val = load_sources(val_specs, points, noise_levels, seed=seed + VAL_SEED) if val_specs else test
    val_scores = {k: score_estimator(PCAEstimator(k=k), val, queries // 2, seed) for k in pca_ks}
    best_k = {s: min(pca_ks, key=lambda k: val_scores[k][s]["cnd"]) for s in noise_levels}
    table, pca_angles, vs_pca = {"pca (val. k)": {}}, {}, {}
    for s in noise_levels:
        clouds = [c for c in test if c.noise == s]
        pca_angles[s] = angles_per_cloud(PCAEstimator(k=best_k[s]), clouds, queries, seed)[s]
        table["pca (val. k)"][s] = {**summarise({s: pca_angles[s]})[s], "k": best_k[s]}
    for name, est in estimators.items():
        log.info("evaluating %s", name)
        per = angles_per_cloud(est, test, queries, seed)
        table[name] = summarise(per)
        vs_pca[name] = {
            f"{s:g}": {
                m: list(paired_difference([x[j] for x in per[s]], [x[j] for x in pca_angles[s]]))
                for j, m in enumerate(("rmse", "cnd"))
            }
            for s in noise_levels
        }
    return {
        "table": {e: {f"{s:g}": v for s, v in row.items()} for e, row in table.items()},
        "pca_best_k": {f"{s:g}": k for s, k in best_k.items()},
        "vs_pca": vs_pca,
        "test_clouds": sorted({c.name.split("@")[0] for c in test}),
        "val_clouds": sorted({c.name.split("@")[0] for c in val}),
        "points": points,
        "queries_per_cloud": queries,
    }


def markdown_table(result: dict) -> str:
    """Rows: estimators; columns: noise levels × (RMSE, CND), plus the mean."""
    table = result["table"]
    noises = list(next(iter(table.values())).keys())
    head = (
        "| estimator | " + " | ".join(f"σ={n} RMSE | σ={n} CND" for n in noises) + " | mean RMSE | mean CND |"
    )
    lines = [head, "|" + "---|" * (2 * len(noises) + 3)]
    for e, row in table.items():
        vals = []
        for n in noises:
            vals += [f"{row[n]['rmse']:.2f}", f"{row[n]['cnd']:.2f}"]
        mr = np.mean([row[n]["rmse"] for n in noises])
        mc = np.mean([row[n]["cnd"] for n in noises])
        lines.append(f"| {e} | " + " | ".join(vals) + f" | {mr:.2f} | {mc:.2f} |")
    ks = ", ".join(f"σ={s}: k={k}" for s, k in result["pca_best_k"].items())
    out = "\n".join(lines) + f"\n\nPCA k chosen on the validation shapes per noise level: {ks}."
    if result.get("vs_pca"):
        out += "\n\n" + difference_table(result["vs_pca"], noises)
    return out


def difference_table(vs_pca: dict, noises: List[str]) -> str:
    """Estimator minus PCA (val. k), degrees, ± bootstrap standard error (negative: better than PCA)."""
    head = "| estimator − PCA (val. k) | " + " | ".join(f"σ={n} RMSE | σ={n} CND" for n in noises) + " |"
    lines = [head, "|" + "---|" * (2 * len(noises) + 1)]
    for e, row in vs_pca.items():
        cells = [f"{row[n][m][0]:+.2f} ± {row[n][m][1]:.2f}" for n in noises for m in ("rmse", "cnd")]
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(± is the bootstrap standard error over query points, paired.)"
