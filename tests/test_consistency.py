"""NEES / NIS and error statistics on synthetic data whose answer is known."""
import numpy as np
import pytest
from scipy.stats import chi2

from vdse.consistency import chi2_quantile, cov_from_rows, error_stats, nees, nis


def random_spd(rng, n_samples, n):
    a = rng.normal(size=(n_samples, n, n))
    return a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(n)


def gaussian_errors(rng, covs):
    chol = np.linalg.cholesky(covs)
    return np.einsum("...ij,...j->...i", chol, rng.normal(size=covs.shape[:-1]))


def test_chi2_quantile_is_scipys():
    # the bounds' quantile without scipy.stats: the same function of the incomplete gamma inverse, to rounding
    p = np.array([1e-9, 0.025, 0.5, 0.975, 1.0 - 1e-9])
    for dof in (1, 2, 3, 7.5, 30, 4000, 1.2e6):
        np.testing.assert_allclose(chi2_quantile(p, dof), chi2.ppf(p, dof), rtol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_consistent_filter_is_inside_and_wrong_covariances_are_outside(seed):
    rng = np.random.default_rng(seed)
    runs, n_s, n = 20, 400, 3
    p = random_spd(rng, runs * n_s, n).reshape(runs, n_s, n, n)
    e = gaussian_errors(rng, p)                       # errors drawn from the filter's own covariance
    ok = nees(e, p)
    lo, hi = ok["bounds"]
    assert (lo, hi) == pytest.approx((chi2.ppf(0.025, runs * n) / runs, chi2.ppf(0.975, runs * n) / runs))
    assert 0.91 <= ok["inside"] <= 0.99              # ~95 % of the samples (binomial spread on 400)
    assert ok["verdict"] == "consistent" and ok["mean_bounds"][0] <= ok["mean"] <= ok["mean_bounds"][1]
    assert ok["mean"] == pytest.approx(n, rel=0.05)
    over = nees(e, p / 4.0)                           # overconfident: reports a quarter of the true covariance
    assert over["verdict"] == "overconfident" and over["inside"] < 0.01 and over["mean"] == pytest.approx(4 * n, rel=0.05)
    under = nees(e, p * 4.0)
    assert under["verdict"] == "underconfident" and under["inside"] < 0.01


def test_nees_one_run_and_known_value():
    e = np.array([[1.0, 0.0], [0.0, 2.0]])
    p = np.array([np.diag([1.0, 1.0]), np.diag([1.0, 4.0])])
    r = nees(e, p)
    assert list(r["per_sample"]) == [1.0, 1.0] and r["runs"] == 1 and r["states"] == 2
    assert r["bounds"] == pytest.approx((chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)))


@pytest.mark.parametrize("seed", [3, 4])
def test_nis_of_white_consistent_innovations(seed):
    rng = np.random.default_rng(seed)
    n_s, m = 2000, 3
    s = random_spd(rng, n_s, m)
    v = gaussian_errors(rng, s)
    ok = nis(v, s)
    assert ok["verdict"] == "consistent" and 0.93 <= ok["inside"] <= 0.97
    assert ok["bounds"] == pytest.approx((chi2.ppf(0.025, m), chi2.ppf(0.975, m)))
    assert ok["mean_bounds"] == pytest.approx((chi2.ppf(0.025, n_s * m) / n_s, chi2.ppf(0.975, n_s * m) / n_s))
    assert nis(v, s / 2)["verdict"] == "overconfident"
    assert nis(v, s * 2)["verdict"] == "underconfident"


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="do not match"):
        nees(np.zeros((2, 5, 3)), np.zeros((2, 5, 2, 2)))
    with pytest.raises(ValueError, match="singular"):
        nis(np.ones((2, 2)), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="not positive definite"):
        nis(np.array([[1.0, 0.0]]), np.array([np.diag([-1.0, 1.0])]))
    with pytest.raises(ValueError, match="non-finite"):
        nees(np.array([[np.nan]]), np.array([[[1.0]]]))
    with pytest.raises(ValueError, match=r"\(N, 9\)"):
        cov_from_rows(np.zeros((3, 8)))


def test_cov_from_rows_is_row_major():
    c = cov_from_rows([[1, 2, 3, 4, 5, 6, 7, 8, 9]])
    assert c.shape == (1, 3, 3) and c[0, 0, 1] == 2 and c[0, 1, 0] == 4


def test_error_stats_known_answer():
    st = error_stats([1.0, -2.0, 3.0, -4.0, np.nan], [0.0, 0.0, 0.0, 0.0, 1.0])
    assert st["counted"] == 4 and st["ignored"] == 1
    assert st["mean"] == 2.5 and st["median"] == 2.5 and st["max"] == 4.0 and st["bias"] == -0.5
    assert st["rmse"] == pytest.approx(np.sqrt(7.5))
    assert st["p95"] == pytest.approx(np.percentile([1, 2, 3, 4], 95))
    assert error_stats([np.nan], [1.0])["rmse"] is None
    with pytest.raises(ValueError):
        error_stats([1.0, 2.0], [1.0])


def test_anees_of_runs_equals_nees_over_the_same_runs():
    from vdse.consistency import anees_of_runs, nees
    rng = np.random.default_rng(11)
    p = np.broadcast_to(np.diag([0.04, 0.01, 1e-4]), (5, 200, 3, 3))
    e = rng.multivariate_normal(np.zeros(3), p[0, 0], size=(5, 200))
    whole = nees(e, p)
    parts = [nees(e[r], p[r])["per_sample"] for r in range(5)]
    split = anees_of_runs(parts, 3)
    assert split["mean"] == pytest.approx(whole["mean"], rel=1e-12)
    assert split["bounds"] == pytest.approx(whole["bounds"]) and split["inside"] == whole["inside"]


def test_nis_of_values_with_changing_rows():
    """White innovations with 3, 4 or 5 rows: the NIS per dof is about 1 and consistent; 4x too small an S is
    overconfident."""
    from vdse.consistency import nis_of_values
    rng = np.random.default_rng(5)
    dof = rng.integers(3, 6, size=4000)
    vals = np.array([rng.chisquare(d) for d in dof])
    good = nis_of_values(vals, dof)
    assert abs(good["mean_per_dof"] - 1.0) < 0.05 and good["verdict"] == "consistent"
    assert 0.9 < good["inside"] < 0.99
    assert nis_of_values(4.0 * vals, dof)["verdict"] == "overconfident"
    empty = nis_of_values(np.array([np.nan]), np.array([3.0]))
    assert empty["samples"] == 0 and empty["verdict"] is None
