"""The closed loop's paired differences against a reference: paired by training seed and episode,
the fiducial df at every number of seeds, their coverage simulated, the table in results.md."""
import numpy as np
import pytest

from n2n.analysis.closed_loop_study import BY_COLUMN, paired_interval, paired_rate_interval
from n2n.analysis.closed_loop_table import SimResults, paired_markdown
from n2n.analysis.coverage import BinaryShape, paired_binary_coverage
from n2n.analysis.intervals import components, fiducial_df, measured_variance
from n2n.deploy.closed_loop import ClosedLoopResults, episode_seed
from test_closed_loop_study import _record


def _records(variant, outcomes, scenario="crowd"):
    """Episode records from {train seed: [0/1 success per episode]}."""
    return ClosedLoopResults([_record(variant, s, scenario, episode_seed(0, i), bool(o[i]))
                              for s, o in outcomes.items() for i in range(len(o))]).records()


def test_the_difference_pairs_seeds_by_label_and_episodes_by_seed():
    a = _records("a", {"0": [1, 1, 0, 1, 1], "1": [1, 0, 0, 1, 1]})
    # the reference has a third seed and a sixth episode the variant never drove: both are left out
    ref = _records("ref", {"0": [0, 1, 0, 0, 1, 1], "1": [1, 0, 0, 0, 0, 1], "2": [1, 1, 1, 1, 1, 1]})
    iv = paired_interval(a, ref, BY_COLUMN["success"])
    d = np.array([[1, 0, 0, 1, 0], [0, 0, 0, 1, 1]], float)
    assert iv.seeds == 2 and iv.units == 5
    assert iv.estimate == pytest.approx(d.mean())
    assert iv == paired_rate_interval(d)


def test_a_rate_difference_uses_the_fiducial_df_at_five_seeds_too():
    rng = np.random.default_rng(3)
    d = (rng.random((5, 20)) < 0.6).astype(float) - (rng.random((5, 20)) < 0.4).astype(float)
    iv = paired_rate_interval(d)
    comp = components(d)
    args = (comp.k, comp.units, comp.w2, comp.seed_var, comp.unit_var, comp.residual)
    assert iv.df == pytest.approx(float(fiducial_df(*args, measured_variance(*args)[0], calibrated=False)[0]))
    assert comp.variance()[1] != pytest.approx(iv.df)   # not the Satterthwaite df a cell uses from 4 seeds
    assert -1.0 <= iv.low < iv.estimate < iv.high <= 1.0


def test_tables_that_never_differ_give_no_interval_and_a_clear_difference_separates():
    same = np.zeros((3, 10))
    assert paired_rate_interval(same).low is None
    clear = np.ones((3, 40))
    clear[:, :4] = 0
    assert paired_rate_interval(clear).excludes(0.0)


def test_the_paired_rate_interval_covers_in_simulation():
    """A small version of bench_coverage's paired closed-loop figure: 3 seeds on 20 shared
    episodes, a policy at p≈0.69 against one at p≈0.50 whose seeds disagree widely."""
    cov = paired_binary_coverage(BinaryShape(1.0, 0.5, 1.0), BinaryShape(0.0, 1.5, 1.0), 3, 20, 300, seed=5)
    assert cov.studies >= 290 and 0.90 <= cov.rate <= 0.99


def test_results_md_gets_the_paired_table_without_the_expert():
    recs = (_records("n2n", {"0": [1, 1, 1, 1, 0, 1, 1, 1], "1": [1, 1, 0, 1, 1, 1, 1, 1]})
            + _records("gnm", {"0": [0, 0, 0, 0, 0, 0, 0, 1], "1": [0, 0, 0, 0, 0, 1, 0, 0]}))
    expert = _records("expert", {"0": [1] * 8})   # one run: it pairs with seed 0 alone, which gives no interval
    lines = paired_markdown(SimResults(recs + expert), "n2n")
    text = "\n".join(lines)
    assert "### Paired against n2n" in text and "| gnm | -0.75 [" in text and "expert" not in text.split("|", 1)[1]
    row = next(line for line in lines if line.startswith("| gnm |"))
    assert row.split("|")[2].strip().endswith("*")          # success: separated
    assert paired_markdown(SimResults(recs), "absent") == []


# two seeds of a difference that tie on their mean (each -1 of 20), which float arithmetic puts
# ~1e-34 apart; the episodes' term is below the residual's, so only the floor gives a width
TIED = np.array([[1, 1, -1, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 1, 0, 1, 0, -1, 0, -1],
                 [-1, 0, 1, 0, 0, 0, -1, 1, -1, 1, 1, 0, 0, 1, -1, 0, 0, -1, 0, -1]], float)


def test_seeds_tying_within_rounding_get_the_episodes_term():
    comp = components(TIED)
    assert comp.seed_var == 0.0 and comp.w2 * comp.unit_var < comp.w2 * comp.residual / 2
    iv = paired_rate_interval(TIED)
    floor = np.sqrt(comp.w2 * comp.unit_var)
    assert iv.high - iv.low >= 2 * 1.95 * floor          # t at any df is at least the normal quantile
    assert iv.low < 0 < iv.high                           # -0.05 on 2 x 20 tied episodes is no separation
    var, df = measured_variance(comp.k, comp.units, comp.w2, 1e-34, comp.unit_var, comp.residual)
    assert float(var) == pytest.approx(comp.w2 * comp.unit_var) and float(df) == comp.units - 1


def test_a_difference_on_every_episode_gets_the_wilson_square_and_add_interval():
    from n2n.analysis.intervals import wilson

    for sign in (1.0, -1.0):
        iv = paired_rate_interval(sign * np.ones((3, 20)))
        reach = np.hypot(1 - wilson(20, 20)[0], wilson(0, 20)[1])   # over the 20 episodes, not 60
        assert iv.estimate == sign and np.isfinite([iv.low, iv.high]).all()
        assert (iv.low, iv.high) == pytest.approx((1 - reach, 1.0) if sign > 0 else (-1.0, -1 + reach))
        assert 0.70 < abs(iv.low if sign > 0 else iv.high) < 0.80


@pytest.mark.parametrize("k", [2, 3])
def test_a_constant_table_has_no_interval_rather_than_a_point_or_nan(k):
    from n2n.analysis.intervals import crossed_mean_interval

    iv = crossed_mean_interval(np.full((k, 10), 0.3))
    assert iv.low is None and iv.high is None and iv.estimate == pytest.approx(0.3)
    # the units' means agree but the seeds cross them: the residual's term is the floor
    crossed = np.array([[1.0, 0.0] * 5, [0.0, 1.0] * 5])
    iv = crossed_mean_interval(crossed)
    assert iv.low < 0.5 < iv.high
