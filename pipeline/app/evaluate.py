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

from cmgpipe.core.data import rng_for
from cmgpipe.geometry.metrics import rms, unoriented_angles_deg
from cmgpipe.geometry.sampling import DENSITY_VARIANTS, sample_mesh_varying_density
from cmgpipe.models.cmgnet.data import TrainingCloud, load_sources, meshes_from_spec
from cmgpipe.models.pca import PCAEstimator

log = logging.getLogger(__name__)

TEST_SEED, VAL_SEED = 100, 200  # added to ``evaluate``'s seed: the noise draws of test and validation clouds


def query_indices(cloud: TrainingCloud, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, len(cloud.points)])
    return np.sort(rng.choice(len(cloud.points), size=min(n, len(cloud.points)), replace=False))


def cloud_angles(
    est, clouds: Sequence[TrainingCloud], queries: int, seed: int = 0
) -> List[Tuple[np.ndarray, np.ndarray]]:
    """[(annotated-normal angles (Q,), CND angles (Q,)) per cloud, in ``clouds`` order], degrees."""
    out = []
    for c in clouds:
        q = query_indices(c, queries, seed)
        n = est.estimate(c.points, q)
        out.append((unoriented_angles_deg(n, c.annotated[q]), unoriented_angles_deg(n, c.cnd[q])))
    return out


def angles_per_cloud(
    est, clouds: Sequence[TrainingCloud], queries: int, seed: int = 0
) -> Dict[float, List[Tuple[np.ndarray, np.ndarray]]]:
    """{noise: ``cloud_angles`` of that noise level's clouds, in ``clouds`` order}, degrees."""
    levels = sorted({c.noise for c in clouds})
    return {s: cloud_angles(est, [c for c in clouds if c.noise == s], queries, seed) for s in levels}


def summary(angles: List[Tuple[np.ndarray, np.ndarray]]) -> Dict[str, float]:
    """``cloud_angles`` of one group → RMS angle per cloud, then the mean over clouds ("rmse", "cnd")."""
    return {
        "rmse": float(np.mean([rms(a) for a, _ in angles])),
        "cnd": float(np.mean([rms(c) for _, c in angles])),
    }


def summarise(per: Dict[float, List[Tuple[np.ndarray, np.ndarray]]]) -> Dict[float, Dict[str, float]]:
    """Per group (noise level or column): ``summary`` of its clouds."""
    return {s: summary(v) for s, v in per.items()}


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


def density_clouds(specs: List[str], points: int, kinds: Sequence[str], seed: int) -> List[TrainingCloud]:
    """Noise-free clouds of every mesh in ``specs`` at each PCPNet-style density variant (``kinds``:
    ``geometry.sampling.DENSITY_VARIANTS``), exact normals as both targets; ``variant`` set."""
    out = []
    for spec in specs:
        for mesh, name in meshes_from_spec(spec):
            for kind in kinds:
                rng = rng_for(seed, f"density:{kind}:{name}")
                pts, nrm, _ = sample_mesh_varying_density(mesh, points, kind, rng)
                out.append(TrainingCloud(f"{name}@{kind}", pts, nrm, nrm, 0.0, variant=kind))
    return out


def column_groups(clouds: Sequence[TrainingCloud], noise_levels, density) -> Dict[str, List[TrainingCloud]]:
    """The table's columns in order: ``f"{σ:g}"`` per noise level, then each density variant's name."""
    groups = {f"{s:g}": [c for c in clouds if not c.variant and c.noise == s] for s in noise_levels}
    groups.update({k: [c for c in clouds if c.variant == k] for k in density})
    return groups


def evaluate(
    test_specs: List[str],
    val_specs: List[str],
    estimators: Dict[str, object],
    points: int = 100_000,
    queries: int = 2000,
    noise_levels=(0.0, 0.00125, 0.006, 0.012),
    pca_ks=(16, 32, 64, 128, 256),
    seed: int = 0,
    density: Sequence[str] = (),
) -> dict:
    """Run the table. ``estimators``: name → estimator object (PCA with validated k is added).
    Columns: each noise level, then each ``density`` variant (noise-free, PCPNet's "Stripes" and
    "Gradient"); PCA's k is chosen per column on the validation clouds of that column."""

    def load(specs, s):
        clouds = load_sources(specs, points, noise_levels, seed=seed + s) if len(noise_levels) else []
        return clouds + (density_clouds(specs, points, density, seed + s) if density else [])

    test = column_groups(load(test_specs, TEST_SEED), noise_levels, density)
    val = column_groups(load(val_specs, VAL_SEED), noise_levels, density) if val_specs else test
    best_k = {}
    for col, clouds in val.items():
        scores = {k: summary(cloud_angles(PCAEstimator(k=k), clouds, queries // 2, seed)) for k in pca_ks}
        best_k[col] = min(pca_ks, key=lambda k: scores[k]["cnd"])
    table, pca_angles, vs_pca = {"pca (val. k)": {}}, {}, {}
    for col, clouds in test.items():
        pca_angles[col] = cloud_angles(PCAEstimator(k=best_k[col]), clouds, queries, seed)
        table["pca (val. k)"][col] = {**summary(pca_angles[col]), "k": best_k[col]}
    for name, est in estimators.items():
        log.info("evaluating %s", name)
        per = {col: cloud_angles(est, clouds, queries, seed) for col, clouds in test.items()}
        table[name] = summarise(per)
        vs_pca[name] = {
            col: {
                m: list(paired_difference([x[j] for x in per[col]], [x[j] for x in pca_angles[col]]))
                for j, m in enumerate(("rmse", "cnd"))
            }
            for col in test
        }
    every = [c for clouds in test.values() for c in clouds]
    return {
        "table": table,
        "pca_best_k": best_k,
        "vs_pca": vs_pca,
        "test_clouds": sorted({c.name.split("@")[0] for c in every}),
        "val_clouds": sorted({c.name.split("@")[0] for clouds in val.values() for c in clouds}),
        "points": points,
        "queries_per_cloud": queries,
        "density_variants": list(density),
    }


def markdown_table(result: dict) -> str:
    """Rows: estimators; columns: noise levels and density variants × (RMSE, CND), plus the mean."""
    table = result["table"]
    noises = list(next(iter(table.values())).keys())
    head = "| estimator | " + " | ".join(f"{column_label(n)} RMSE | {column_label(n)} CND" for n in noises)
    head += " | mean RMSE | mean CND |"
    lines = [head, "|" + "---|" * (2 * len(noises) + 3)]
    for e, row in table.items():
        vals = []
        for n in noises:
            vals += [f"{row[n]['rmse']:.2f}", f"{row[n]['cnd']:.2f}"]
        mr = np.mean([row[n]["rmse"] for n in noises])
        mc = np.mean([row[n]["cnd"] for n in noises])
        lines.append(f"| {e} | " + " | ".join(vals) + f" | {mr:.2f} | {mc:.2f} |")
    ks = ", ".join(f"{column_label(s)}: k={k}" for s, k in result["pca_best_k"].items())
    out = "\n".join(lines) + f"\n\nPCA k chosen on the validation shapes per column: {ks}."
    if result.get("vs_pca"):
        out += "\n\n" + difference_table(result["vs_pca"], noises)
    return out


def difference_table(vs_pca: dict, noises: List[str]) -> str:
    """Estimator minus PCA (val. k), degrees, ± bootstrap standard error (negative: better than PCA)."""
    head = "| estimator − PCA (val. k) | "
    head += " | ".join(f"{column_label(n)} RMSE | {column_label(n)} CND" for n in noises) + " |"
    lines = [head, "|" + "---|" * (2 * len(noises) + 1)]
    for e, row in vs_pca.items():
        cells = [f"{row[n][m][0]:+.2f} ± {row[n][m][1]:.2f}" for n in noises for m in ("rmse", "cnd")]
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(± is the bootstrap standard error over query points, paired.)"


def column_label(col: str) -> str:
    """A noise column ``"0.006"`` → ``"σ=0.006"``; a density variant keeps its name."""
    return col if col in DENSITY_VARIANTS else f"σ={col}"
