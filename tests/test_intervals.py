"""Intervals for seeds crossed with one test set: the formula by hand, what must not narrow them,
their coverage in a small simulation (which the interval n2n printed before fails), proportions."""
import math

import numpy as np
import pytest
from scipy import stats

from n2n.analysis.coverage import (BinaryShape, StudyShape, binary_coverage, coverage, crossed_method,
                                   seed_t_method, unit_coverage, window_bootstrap_method)
from n2n.analysis.intervals import (Components, Interval, calibrated_level, crossed_mean_interval,
                                    proportion_interval, seeds_to_resolve, wilson)


def mean_squares_by_hand(z):
    """Balanced two-way ANOVA from sums of squares: the grand mean and MS_s, MS_t, MS_e."""
    k, j = z.shape
    g = z.mean()
    ss_s = j * ((z.mean(axis=1) - g) ** 2).sum()
    ss_t = k * ((z.mean(axis=0) - g) ** 2).sum()
    ss_e = ((z - g) ** 2).sum() - ss_s - ss_t
    return g, ss_s / (k - 1), ss_t / (j - 1), ss_e / ((k - 1) * (j - 1))


def anova_by_hand(z):
    """Var = (MS_s + MS_t - MS_e) / (kJ), at least half the seed term MS_s / (kJ); Satterthwaite's
    df for it with the seed term at its median-unbiased size (k - 1) / chi2.ppf(0.5, k - 1) (the
    trajectory part dropped from the df when MS_t < MS_e), and never fewer df than
    min(k - 1, J - 1)."""
    k, j = z.shape
    g, ms_s, ms_t, ms_e = mean_squares_by_hand(z)
    var = max(ms_s + ms_t - ms_e, ms_s / 2) / (k * j)
    terms = [(ms_s * (k - 1) / stats.chi2.ppf(0.5, k - 1), k - 1)]
    terms += [(ms_t, j - 1), (-ms_e, (k - 1) * (j - 1))] if ms_t > ms_e else []
    df = sum(t for t, _ in terms) ** 2 / sum(t * t / d for t, d in terms)
    return g, var, max(df, min(k - 1, j - 1))


@pytest.mark.parametrize("k,j,seed", [(4, 15, 0), (4, 4, 1), (5, 60, 2)])
def test_the_interval_is_the_crossed_anova_formula(k, j, seed):
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 0.05, (k, 1)) + rng.normal(0, 0.1, (1, j)) + rng.normal(0, 0.03, (k, j))
    g, var, df = anova_by_hand(z)
    iv = crossed_mean_interval(z)
    half = stats.t.ppf(0.975, df) * math.sqrt(var)
    assert iv.estimate == pytest.approx(g) and iv.df == pytest.approx(df)
    assert (iv.low, iv.high) == (pytest.approx(g - half, rel=1e-12), pytest.approx(g + half, rel=1e-12))


def fiducial_half_by_hand(z, level=0.95, draws=400_000, seed=11):
    """The generalized pivot drawn afresh: |Z| sqrt(MS_s (k-1)/chi2_{k-1} + MS_t (J-1)/chi2_{J-1} -
    MS_e (k-1)(J-1)/chi2_{(k-1)(J-1)}) / (kJ), floored at half its seed part; its ``level`` quantile."""
    k, j = z.shape
    _, ms_s, ms_t, ms_e = mean_squares_by_hand(z)
    rng = np.random.default_rng(seed)
    seed_part = ms_s * (k - 1) / rng.chisquare(k - 1, draws)
    v = (seed_part + ms_t * (j - 1) / rng.chisquare(j - 1, draws)
         - ms_e * (k - 1) * (j - 1) / rng.chisquare((k - 1) * (j - 1), draws))
    v = np.maximum(v, seed_part / 2) / (k * j)
    return np.quantile(np.abs(rng.normal(size=draws)) * np.sqrt(v), level)


def terms_by_hand(z):
    """The seed, unit and residual terms of a balanced table: MS_s, MS_t and MS_e over kJ."""
    k, j = z.shape
    return tuple(ms / (k * j) for ms in mean_squares_by_hand(z)[1:])


@pytest.mark.parametrize("k,seed_sd,seed", [(2, 0.05, 0), (2, 0.0, 1), (2, 0.5, 2), (3, 0.05, 3)])
def test_two_and_three_seeds_take_the_calibrated_fiducial_interval(k, seed_sd, seed):
    rng = np.random.default_rng(seed)
    z = rng.normal(0, seed_sd, (k, 1)) + rng.normal(0, 0.1, (1, 15)) + rng.normal(0, 0.03, (k, 15))
    iv = crossed_mean_interval(z)
    level = float(calibrated_level(k, 15, *(np.array([t]) for t in terms_by_hand(z)))[0])
    assert 0.85 < level < 0.96
    g, var, _ = anova_by_hand(z)
    # never below the normal interval: a quantile under 1.96 is taken as infinite df
    expected = max(fiducial_half_by_hand(z, level), stats.norm.ppf(0.975) * math.sqrt(var))
    assert (iv.high - iv.low) / 2 == pytest.approx(expected, rel=0.015)
    assert iv.estimate == pytest.approx(g)
    if seed_sd == 0.5:  # the seed term is all there is: the level is the nominal one, Student-t on one df
        assert level == pytest.approx(0.95, abs=0.003) and iv.df == pytest.approx(1.0, rel=0.03)


def test_the_shipped_calibration_table_is_the_computed_one():
    """Nodes recomputed (their own 2,000 studies) against n2n/analysis/calibration_table.py, and
    units between the table's interpolated in 1 / (units - 1)."""
    from n2n.analysis.calibration_table import LEVELS
    from n2n.analysis.intervals import CALIBRATION_UNITS, _calibration_node, _units_weights

    assert {(k, u) for k in (2, 3) for u in CALIBRATION_UNITS} <= set(LEVELS)
    for k, units, i, j in ((2, 15, 3, 1), (3, 3, 7, 2), (2, 60, 10, 0)):
        assert LEVELS[(k, units)][i][j] == pytest.approx(_calibration_node(k, units, i, j, 0.95), abs=4e-3)
    (lo, w_lo), (hi, w_hi) = _units_weights(50)
    assert (lo, hi) == (45, 60) and w_lo + w_hi == pytest.approx(1.0)
    assert w_hi == pytest.approx((1 / 44 - 1 / 49) / (1 / 44 - 1 / 59))
    assert _units_weights(15) == [(15, 1.0)] and _units_weights(500) == [(120, 1.0)]
    with pytest.raises(ValueError, match="at least 2"):
        _units_weights(1)


def test_the_calibrated_level_is_pinned():
    """The level at the seed term's 85% upper bound, read off the table of simulated studies: a
    bound of 0.8 or 0.9, or a table of other studies, moves these by more than the tolerance."""
    level = calibrated_level(2, 15, np.array([0.05, 0.0, 1.0, 0.05]), np.array([1.0, 1.0, 0.1, 0.05]),
                             np.array([0.05, 0.3, 0.05, 0.05]))
    assert level == pytest.approx([0.8931, 0.8806, 0.9504, 0.9450], abs=3e-3)
    # no seed term and no residual: the units' Student-t is exact, and the level the nominal one
    assert calibrated_level(2, 15, np.array([0.0]), np.array([1.0]), np.array([0.0]))[0] == 0.95
    assert calibrated_level(3, 15, np.array([0.05]), np.array([1.0]), np.array([0.05]))[0] == pytest.approx(
        0.9148, abs=3e-3)


def test_two_seeds_are_not_liberal_where_the_seed_term_dominates():
    """The shape where Satterthwaite's df (even corrected) covered 90%: two seeds far apart, 60
    trajectories. The calibrated fiducial interval covers 95%."""
    from n2n.analysis.coverage import simulate_units
    from n2n.analysis.intervals import measured_variance

    shape = StudyShape(seed_sd=0.1, unit_sd=0.1, interaction_sd=0.0, window_sd=0.2, window_rho=0.7, windows=40)
    assert unit_coverage(shape, 2, 60, 1000, seed=3).rate >= 0.93
    z, counts = simulate_units(shape, 2, 60, np.random.default_rng(3), 2000)
    w = counts / counts.sum(axis=1, keepdims=True)
    seed_means, unit_means = np.einsum("bsj,bj->bs", z, w), z.mean(axis=1)
    resid = z - z.mean(axis=2, keepdims=True) - unit_means[:, None, :] + z.mean(axis=(1, 2))[:, None, None]
    var, df = measured_variance(2, 60, (w * w).sum(axis=1), seed_means.var(axis=1, ddof=1),
                                unit_means.var(axis=1, ddof=1), (resid * resid).sum(axis=(1, 2)) / 59)
    satterthwaite = np.mean(np.abs(seed_means.mean(axis=1)) <= stats.t.ppf(0.975, df) * np.sqrt(var))
    assert satterthwaite < 0.915


def test_the_df_never_fall_below_the_least_measured_terms():
    """Trajectory spread barely above the residual: the subtracted term nearly cancels the added
    one, and unfloored Satterthwaite gives df ~ 0.07 (an interval of +-1e18)."""
    z = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 2.0, 3.0, 4.0, 5.0]]) * 1e-6
    z += np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 0.0, -10.0]]) * 1e-7
    iv = crossed_mean_interval(z)
    assert iv.components.variance(fiducial_seeds=0)[1] >= 1.0 and iv.high - iv.low < 1e-4
    rng = np.random.default_rng(7)
    for _ in range(100):
        iv = crossed_mean_interval(rng.normal(size=(2, 5)) * rng.uniform(0, 1, (1, 5)))
        assert iv.components.variance(fiducial_seeds=0)[1] >= 1.0 and iv.high - iv.low < 1e3
        # where the seed term is most of the variance, the two-seed interval is t on one df over it
        seed_term = iv.components.seed_var / 2
        if seed_term > 20 * iv.components.w2 * iv.components.unit_var:
            assert (iv.high - iv.low) / 2 >= stats.t.ppf(0.975, 1) * math.sqrt(seed_term) * 0.97


def test_weights_make_the_estimate_each_seeds_sample_mean():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(3, 5))
    n = np.array([10, 40, 20, 5, 25])
    assert crossed_mean_interval(z, n).estimate == pytest.approx(np.mean(z @ n / n.sum()))


def test_a_zero_seed_spread_is_not_certainty():
    """Two seeds identical to the last digit: the test set's own variance remains, a t-interval
    over the trajectories (the fiducial pivot reduces to it; its quadrature is exact to ~1e-3)."""
    units = np.array([0.2, 0.5, 0.3, 0.9, 0.4])
    iv = crossed_mean_interval(np.stack([units, units]))
    half = stats.t.ppf(0.975, 4) * units.std(ddof=1) / math.sqrt(5)
    assert iv.high - iv.low == pytest.approx(2 * half, rel=3e-3) and iv.high - iv.low > 0.3


def test_windows_duplicated_inside_a_trajectory_do_not_narrow_the_interval():
    """Every window counted twice (as overlapping windows nearly are): the trajectories' means are
    the same, so the interval is too; a bootstrap of windows would have narrowed by sqrt(2)."""
    from n2n.analysis.compare import unit_values

    rng = np.random.default_rng(4)
    traj = np.repeat([f"t{i}" for i in range(6)], 8)
    loaded = {}
    for dup in (1, 2):
        for seed in ("0", "1", "2"):
            v = rng.normal(0.5, 0.1, len(traj)) if dup == 1 else loaded[("a1", seed)]["all"][0]["ade"]
            values, names = (v, traj) if dup == 1 else (np.repeat(v, 2), np.repeat(traj, 2))
            loaded[(f"a{dup}", seed)] = {"all": ({"ade": values}, names, np.arange(len(names)))}
    units = unit_values(loaded)
    ivs = []
    for name in ("a1", "a2"):
        z = np.stack([units[(name, s, "all", "ade")].means for s in ("0", "1", "2")])
        n = units[(name, "0", "all", "ade")].counts
        ivs.append(crossed_mean_interval(z, n))
    assert ivs[1].low == pytest.approx(ivs[0].low) and ivs[1].high == pytest.approx(ivs[0].high)
    assert list(units[("a2", "0", "all", "ade")].counts) == [16] * 6


def test_pairing_by_trajectory_cancels_the_shared_difficulty():
    """b is a plus 0.05 on every trajectory (plus a little noise); the trajectories differ by far
    more. The cells overlap, and the paired difference is separated."""
    rng = np.random.default_rng(5)
    difficulty = rng.normal(0, 0.3, 15)
    a = 0.5 + difficulty + rng.normal(0, 0.01, (3, 15))
    b = a + 0.05 + rng.normal(0, 0.005, (3, 15))
    ca, cb, d = crossed_mean_interval(a), crossed_mean_interval(b), crossed_mean_interval(b - a)
    assert ca.high > cb.low  # overlapping cells
    assert d.excludes(0.0) and d.low > 0.03


DEMO_LIKE = StudyShape(seed_sd=0.015, unit_sd=0.09, interaction_sd=0.02, window_sd=0.1, window_rho=0.9, windows=40)


def calibrated(cov) -> bool:
    """Within the band a correct 95% interval lands in, over this few studies (binomial sd ~1.1%)."""
    return 0.915 <= cov.rate <= 0.985


def test_small_coverage_simulation_passes_the_crossed_interval_and_fails_the_old_ones():
    rates = {(k, j): unit_coverage(DEMO_LIKE, k, j, 400, seed=k) for k, j in ((2, 15), (3, 15), (5, 60))}
    for kj, cov in rates.items():
        assert calibrated(cov), kj
    # two seeds, the same studies: the fiducial interval at its nominal level (what n2n printed
    # before) is conservative where the seed term is small, as here; the calibrated one is not
    nominal = unit_coverage(DEMO_LIKE, 2, 15, 400, seed=2, calibrated=False).rate
    assert nominal >= 0.975 and nominal - rates[(2, 15)].rate >= 0.015
    # the same studies with their windows: n2n's interval, then what it printed before
    assert calibrated(coverage(DEMO_LIKE, 3, 15, 120, crossed_method, seed=1))
    old = coverage(DEMO_LIKE, 3, 15, 120, window_bootstrap_method, seed=1)
    assert not calibrated(old) and old.rate < 0.8
    seeds_only = coverage(DEMO_LIKE, 5, 15, 120, seed_t_method, seed=2)
    assert not calibrated(seeds_only) and seeds_only.rate < 0.85


def test_one_seed_is_wilsons_interval_and_several_widen_by_the_design_effect():
    low, high = wilson(3, 10)   # textbook: 3/10 -> [0.108, 0.603]
    assert (round(low, 3), round(high, 3)) == (0.108, 0.603) and wilson(0, 0) is None
    one = proportion_interval(np.array([[1, 1, 1, 0, 0, 0, 0, 0, 0, 0]], float))
    assert (one.low, one.high) == (low, high) and one.method == "Wilson score interval"
    # two seeds that disagree completely on the same ten episodes: far wider than 10/20 pooled
    split = proportion_interval(np.array([[1] * 10, [0] * 10], float))
    pooled = wilson(10, 20)
    assert split.estimate == 0.5 and split.low < pooled[0] - 0.2 and split.high > pooled[1] + 0.2
    # every episode a success: still not certainty
    full = proportion_interval(np.ones((2, 10)))
    assert full.high == 1.0 and full.low < 0.9


def test_proportion_coverage_small():
    shape = BinaryShape(1.0, 0.5, 1.0)
    assert 0.90 <= binary_coverage(shape, 5, 50, 300).rate <= 0.99
    assert 0.90 <= binary_coverage(shape, 1, 50, 300).rate <= 0.99


def test_seeds_to_resolve_by_hand():
    """Seed-only components (sa2 = 0.01 measured on 2 seeds, df 1): a difference of 0.5 needs the
    least k with 0.5 / sqrt(0.01 / k) >= t(.975, 1) + t(.8, 1) = 14.082: k >= 7.93, so 8."""
    comp = Components(k=2, units=15, w2=1 / 15, seed_var=0.01, unit_var=0.0, residual=0.0)
    iv = Interval(0.5, -1.0, 2.0, 2, 15, "", 1.0, comp)
    assert seeds_to_resolve(iv) == 8
    assert seeds_to_resolve(Interval(0.0, -1.0, 1.0, 2, 15, "", 1.0, comp)) is None
    # the test set's variance alone exceeds what the difference can beat: no number of seeds
    shared = Components(k=2, units=15, w2=1 / 15, seed_var=0.0001, unit_var=0.5, residual=0.0)
    assert math.isinf(seeds_to_resolve(Interval(0.05, -1.0, 1.0, 2, 15, "", 14.0, shared)))


def test_bounds_cut_an_interval_to_the_quantitys_range_only():
    z = np.array([[0.01, 0.02, 0.9], [0.03, 0.0, 0.8]])
    free, cut = crossed_mean_interval(z), crossed_mean_interval(z, bounds=(0.0, 1.0))
    assert free.low < 0 and cut.low == 0.0 and cut.high == min(free.high, 1.0) and cut.estimate == free.estimate


def test_share_coverage_draws_the_grid_bench_coverage_prints():
    """The grid's studies: a seed-dominated share covers about 95% with the calibrated interval;
    shares that cannot be (the residual above the unit term's mean) are refused."""
    from n2n.analysis.coverage import share_coverage

    assert 0.91 <= share_coverage(2, 15, 0.9, 0.05, 400, seed=1).rate <= 0.99
    with pytest.raises(ValueError, match="residual_share"):
        share_coverage(2, 15, 0.9, 0.2, 10)


def test_t_quantile_is_scipys_t_ppf_to_the_bit():
    from scipy import stats

    from n2n.analysis.intervals import t_quantile

    df = np.concatenate([np.exp(np.linspace(np.log(0.05), np.log(1e7), 400)), [1, 2, 3, np.inf, 0, -1, np.nan]])
    for p in (0.5, 0.8, 0.975, 0.995):
        assert np.array_equal(t_quantile(p, df), stats.t.ppf(p, df), equal_nan=True)
