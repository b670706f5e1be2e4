import numpy as np

from cmgpipe.app.evaluate import evaluate, markdown_table, paired_difference
from cmgpipe.models.pca import PCAEstimator


def test_paired_difference_of_an_estimator_with_itself_is_exactly_zero():
    a = [np.random.default_rng(0).uniform(0, 30, 500) for _ in range(3)]
    assert paired_difference(a, a) == (0.0, 0.0)


def test_paired_difference_value_and_standard_error_shrink_with_queries():
    rng = np.random.default_rng(1)

    def pair(q):
        x = np.abs(rng.normal(0, 10, q))
        return [x], [0.5 * x]  # b is a at half the angle: diff = rms(a) / 2

    (a1, b1), (a4, b4) = pair(1000), pair(4000)
    d1, se1 = paired_difference(a1, b1)
    d4, se4 = paired_difference(a4, b4)
    assert abs(d1 - 0.5 * np.sqrt(np.mean(a1[0] ** 2))) < 1e-9
    assert se1 > 0 and 0.4 < se4 / se1 < 0.6  # 1/sqrt(4) up to bootstrap noise


def test_evaluate_reports_paired_differences_to_pca():
    est = {"same as pca": PCAEstimator(k=16), "pca k=6": PCAEstimator(k=6)}
    res = evaluate(
        ["builtin:sphere"],
        ["builtin:sphere"],
        est,
        points=3000,
        queries=300,
        noise_levels=(0.0, 0.01),
        pca_ks=(16,),
    )
    same, small = res["vs_pca"]["same as pca"], res["vs_pca"]["pca k=6"]
    assert same["0.01"]["rmse"] == [0.0, 0.0] and same["0"]["cnd"] == [0.0, 0.0]
    diff, se = small["0.01"]["cnd"]
    assert diff > 3 * se > 0  # fewer neighbours are clearly worse at this noise
    assert (
        abs(diff - (res["table"]["pca k=6"]["0.01"]["cnd"] - res["table"]["pca (val. k)"]["0.01"]["cnd"]))
        < 1e-9
    )
    md = markdown_table(res)
    assert "estimator − PCA (val. k)" in md and "± " in md
