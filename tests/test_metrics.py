"""Metrics on hand cases: straight line, mirrors, a 90 degree turn, zero motion, collisions."""
import math

import numpy as np
import pytest
import torch

from n2n import registry
from n2n.analysis.metrics import (MetricResult, aggregate, ade, aoe, build_metrics, collision, fde,
                                  waypoint_angles)
from n2n.errors import UserError

K = np.arange(1, 6, dtype=float)                   # 5 waypoints, 1 m apart
STRAIGHT = np.stack([K, np.zeros(5)], -1)[None]     # (1, 5, 2) straight ahead
LEFT = np.stack([np.zeros(5), K], -1)[None]         # straight to the left


def test_straight_line():
    assert ade(STRAIGHT, STRAIGHT)[0] == 0 and fde(STRAIGHT, STRAIGHT)[0] == 0 and aoe(STRAIGHT, STRAIGHT)[0] == 0
    longer = 2 * STRAIGHT  # right direction, twice as far: no orientation error
    assert ade(longer, STRAIGHT)[0] == pytest.approx(3.0)
    assert fde(longer, STRAIGHT)[0] == pytest.approx(5.0)
    assert aoe(longer, STRAIGHT)[0] == pytest.approx(0.0, abs=1e-7)


def test_mirror_through_the_origin_is_pi():
    assert aoe(-STRAIGHT, STRAIGHT)[0] == pytest.approx(math.pi)
    assert ade(-STRAIGHT, STRAIGHT)[0] == pytest.approx(6.0)  # mean of 2k
    assert fde(-STRAIGHT, STRAIGHT)[0] == pytest.approx(10.0)


def test_mirror_across_the_heading():
    diag = np.stack([K, K], -1)[None]             # 45 degrees to the left
    mirrored = diag * np.array([1.0, -1.0])        # 45 degrees to the right: 90 degrees apart
    assert aoe(mirrored, diag)[0] == pytest.approx(math.pi / 2)
    shallow = np.stack([K, 0.5 * K], -1)[None]
    expected = 2 * math.atan(0.5)
    assert aoe(shallow * np.array([1.0, -1.0]), shallow)[0] == pytest.approx(expected)


def test_ninety_degree_turn():
    assert aoe(LEFT, STRAIGHT)[0] == pytest.approx(math.pi / 2)
    assert ade(LEFT, STRAIGHT)[0] == pytest.approx(math.sqrt(2) * 3.0)
    # a turn half-way: waypoints 1-2 ahead, then to the left (an L-shaped path)
    turn = np.array([[[1, 0], [2, 0], [2, 1], [2, 2], [2, 3]]], float)
    angles = waypoint_angles(turn, STRAIGHT)[0]
    np.testing.assert_allclose(angles, [0, 0, math.atan2(1, 2), math.atan2(2, 2), math.atan2(3, 2)], atol=1e-7)
    assert aoe(turn, STRAIGHT)[0] == pytest.approx(angles.mean())
    assert aoe(turn, STRAIGHT, reduce="max")[0] == pytest.approx(math.atan2(3, 2))


def test_zero_motion_gives_no_nan():
    zero = np.zeros((1, 5, 2))
    for pred, gt, expected in ((zero, zero, 0.0), (STRAIGHT, zero, math.pi / 2), (zero, STRAIGHT, math.pi / 2)):
        for fn, want in ((ade, None), (fde, None), (lambda p, g: aoe(p, g, min_gt_norm=0), expected)):
            value = fn(pred, gt)[0]
            assert np.isfinite(value)
            if want is not None:
                assert value == pytest.approx(want)
    assert ade(zero, zero)[0] == 0.0


def test_min_gt_norm_excludes_short_ground_truth():
    gt = np.concatenate([STRAIGHT, 0.01 * STRAIGHT])  # second sample barely moves
    pred = np.concatenate([LEFT, LEFT])
    values = aoe(pred, gt, min_gt_norm=1.0)
    assert values[0] == pytest.approx(math.pi / 2) and np.isnan(values[1])
    assert not np.isnan(aoe(pred, gt, min_gt_norm=0)).any()  # 0: nothing excluded
    row = aggregate({"aoe": MetricResult(values, {})}, np.array(["crowd", "crowd"]))
    assert row["all"]["aoe"] == pytest.approx(math.pi / 2) and row["all"]["aoe_n"] == 1 and row["all"]["n"] == 2


def test_default_aoe_matches_citywalker_by_hand():
    """Three samples, final true waypoint at 0.5 m, exactly 1 m, and 2 m: CityWalker keeps only
    ``> 1`` m, so only the third counts; its angles by hand are 0, 45 and 90 degrees."""
    short = np.array([[[0.1, 0.0], [0.2, 0.0], [0.5, 0.0]]])
    edge = np.array([[[0.5, 0.0], [0.8, 0.0], [1.0, 0.0]]])
    far = np.array([[[1.0, 0.0], [1.5, 0.0], [2.0, 0.0]]])
    gt = np.concatenate([short, edge, far])
    pred = np.concatenate([short, edge, np.array([[[1.0, 0.0], [1.0, 1.0], [0.0, 2.0]]])])
    values = aoe(pred, gt)
    assert np.isnan(values[0]) and np.isnan(values[1])
    assert values[2] == pytest.approx((0 + math.pi / 4 + math.pi / 2) / 3)
    assert aoe(pred, gt, reduce="max")[2] == pytest.approx(math.pi / 2)
    row = aggregate({"aoe": MetricResult(values, {})}, np.array(["crowd"] * 3))["all"]
    assert row["aoe"] == pytest.approx(math.pi / 4) and row["aoe_n"] == 1 and row["n"] == 3
    kept = aoe(pred, gt, min_gt_norm=0)
    np.testing.assert_allclose(kept, [0.0, 0.0, math.pi / 4], atol=1e-7)
    # a near-stationary truth with min_gt_norm 0 scores pi/2 (the artefact the default removes)
    assert aoe(STRAIGHT, 0.001 * STRAIGHT, min_gt_norm=0)[0] == pytest.approx(0.0, abs=1e-6)
    assert aoe(LEFT, 0.001 * STRAIGHT, min_gt_norm=0)[0] == pytest.approx(math.pi / 2)
@pytest.mark.parametrize("as_tensor", [False, True])
def test_min_gt_norm_is_measured_on_the_final_true_waypoint(as_tensor):
    """CityWalker drops a sample by its last ground-truth waypoint, whatever the ones before do."""
    out_and_back = np.stack([np.array([3.0, 2.0, 1.0, 0.5, 0.1]), np.zeros(5)], -1)[None]  # ends near the robot
    late_start = np.stack([np.array([0.1, 0.5, 1.0, 2.0, 3.0]), np.zeros(5)], -1)[None]    # starts near it
    gt = np.concatenate([out_and_back, late_start])
    pred = np.concatenate([LEFT, LEFT])
    if as_tensor:
        gt, pred = torch.tensor(gt), torch.tensor(pred)
    values = np.asarray(aoe(pred, gt, min_gt_norm=0.3))
    assert np.isnan(values[0]) and values[1] == pytest.approx(math.pi / 2)
    metric = build_metrics(["aoe"], {"aoe": {"min_gt_norm": 0.3}})[0]
    assert metric.params()["min_gt_norm"] == 0.3


def test_torch_inputs_give_torch_results():
    pred = torch.tensor(np.concatenate([LEFT, -STRAIGHT, np.zeros((1, 5, 2))]), dtype=torch.float32)
    gt = torch.tensor(np.concatenate([STRAIGHT, STRAIGHT, np.zeros((1, 5, 2))]), dtype=torch.float32)
    for fn in (ade, fde, aoe):
        out = fn(pred, gt)
        assert isinstance(out, torch.Tensor)
        np.testing.assert_allclose(out.numpy(), fn(pred.numpy(), gt.numpy()), atol=1e-6)
    assert not torch.isnan(aoe(pred, gt, min_gt_norm=0)).any()
    ped = torch.full((3, 5, 1, 2), float("nan"))
    ped[0, 2, 0] = pred[0, 2]
    np.testing.assert_array_equal(collision(pred, ped).numpy(), [1.0, 0.0, 0.0])


def test_collision_needs_the_same_step():
    ped = np.full((1, 5, 2, 2), np.nan)
    ped[0, 3, 0] = STRAIGHT[0, 3] + [0.0, 0.4]        # at waypoint 3 at step 3, 0.4 m to the side
    assert collision(STRAIGHT, ped)[0] == 1.0
    assert collision(STRAIGHT, ped, radius=0.3)[0] == 0.0
    late = np.full((1, 5, 2, 2), np.nan)
    late[0, 4, 1] = STRAIGHT[0, 1]                    # where the robot was two steps earlier
    assert collision(STRAIGHT, late)[0] == 0.0
    assert collision(STRAIGHT, np.full((1, 5, 0, 2), np.nan))[0] == 0.0  # nobody there


def test_aggregation_per_scenario_and_all():
    values = np.array([1.0, 2.0, 3.0, 10.0])
    scen = np.array(["crowd", "crowd", "intersection", "unlabeled"])
    out = aggregate({"ade": MetricResult(values, {})}, scen)
    assert out["all"] == {"ade": 4.0, "n": 4}
    assert out["crowd"] == {"ade": 1.5, "n": 2}
    assert out["unlabeled"]["ade"] == 10.0


def test_plugins_and_cards():
    assert {"ade", "fde", "aoe", "collision"} <= set(registry.names("metric"))
    for name in ("ade", "fde", "aoe", "collision"):
        card = registry.entry("metric", name).card
        assert card.description and card.source.endswith(f"{name}.yaml")
    assert registry.defaults("metric", "aoe") == {"min_gt_norm": 1.0, "reduce": "mean"}
    assert registry.defaults("metric", "collision") == {"radius": 0.5}
    aoe_m, coll = build_metrics(["aoe", "collision"], {"aoe": {"min_gt_norm": 0.38}, "collision": {"radius": 0.4}})
    assert aoe_m.convention() == ("radians, mean over waypoints, min_gt_norm=0.38 "
                                  "(samples with final true waypoint <= 0.38 m excluded (CityWalker))")
    assert build_metrics(["aoe"], {"aoe": {"min_gt_norm": 0}})[0].convention().endswith("(no exclusion)")
    assert coll.radius == 0.4
    with pytest.raises(UserError, match="min_gt_norm"):
        build_metrics(["aoe"], {"aoe": {"min_gt_norm": -1}})
    with pytest.raises(UserError, match="radius"):
        build_metrics(["collision"], {"collision": {"radius": 0}})
    with pytest.raises(UserError, match="unknown metric"):
        build_metrics(["ade", "nope"])
    with pytest.raises(UserError, match="not evaluated"):
        build_metrics(["ade"], {"aoe": {"min_gt_norm": 1.0}})
    with pytest.raises(ValueError, match=r"\(N, n, 2\)"):
        ade(np.zeros((5, 2)), np.zeros((5, 2)))


# ---- cases that mutation testing showed were unguarded (docs/testing.md)

@pytest.mark.parametrize("as_tensor", [False, True])
def test_parallel_vectors_whose_cosine_rounds_past_one_give_no_nan(as_tensor):
    v = np.random.default_rng(0).normal(size=(64, 1, 2))   # many of these round to |cos| > 1
    for sign, expected in ((1.0, 0.0), (-1.0, math.pi)):
        pred, gt = v, sign * 3.0 * v
        if as_tensor:
            pred, gt = torch.tensor(pred), torch.tensor(gt)
        angles = np.asarray(waypoint_angles(pred, gt))
        assert np.isfinite(angles).all()
        np.testing.assert_allclose(angles, expected, atol=1e-6)


@pytest.mark.parametrize("as_tensor", [False, True])
def test_the_angle_of_short_vectors_is_their_angle(as_tensor):
    """A waypoint 0.1 mm out still has a direction: the cosine's floor only guards zero norms."""
    turn = np.array([[[1, 0], [2, 0], [2, 1], [2, 2], [2, 3]]], float)
    expected = [0, 0, math.atan2(1, 2), math.atan2(2, 2), math.atan2(3, 2)]
    for scale in (1.0, 1e-4):
        pred, gt = scale * turn, scale * STRAIGHT
        if as_tensor:
            pred, gt = torch.tensor(pred), torch.tensor(gt)
        np.testing.assert_allclose(np.asarray(waypoint_angles(pred, gt))[0], expected, atol=1e-6)


def test_torch_zero_motion_matches_numpy():
    zero = np.zeros((1, 5, 2))
    for pred, gt, expected in ((zero, zero, 0.0), (STRAIGHT, zero, math.pi / 2), (zero, STRAIGHT, math.pi / 2)):
        out = waypoint_angles(torch.tensor(pred), torch.tensor(gt))
        np.testing.assert_allclose(out.numpy(), expected, atol=1e-7)
        np.testing.assert_allclose(waypoint_angles(pred, gt), expected, atol=1e-7)


def test_aoe_max_on_tensors_and_a_bad_reduce():
    turn = torch.tensor([[[1, 0], [2, 0], [2, 1], [2, 2], [2, 3]]], dtype=torch.float64)
    two = torch.cat([turn, torch.tensor(STRAIGHT)])
    out = aoe(two, torch.tensor(np.concatenate([STRAIGHT, STRAIGHT])), reduce="max")
    assert isinstance(out, torch.Tensor) and out.shape == (2,)
    np.testing.assert_allclose(out.numpy(), [math.atan2(3, 2), 0.0], atol=1e-7)
    with pytest.raises(UserError, match="reduce must be 'mean' or 'max', got 'median'"):
        aoe(turn, turn, reduce="median")


def test_metrics_compute_in_float64_whatever_the_input():
    pred, gt = STRAIGHT.astype(np.float32) * 1.1, STRAIGHT.astype(np.float32)
    for fn in (ade, fde, aoe, waypoint_angles):
        assert np.asarray(fn(pred, gt)).dtype == np.float64
    assert collision(pred, np.full((1, 5, 1, 2), np.nan, np.float32)).dtype == np.float64


def test_collision_is_strictly_inside_the_radius_and_checks_shapes():
    ped = np.full((1, 5, 1, 2), np.nan)
    ped[0, 2, 0] = STRAIGHT[0, 2] + [0.0, 0.5]           # exactly 0.5 m away: not inside
    assert collision(STRAIGHT, ped, radius=0.5)[0] == 0.0
    assert collision(torch.tensor(STRAIGHT), torch.tensor(ped), radius=0.5)[0] == 0.0
    assert collision(STRAIGHT, ped, radius=0.51)[0] == 1.0
    for bad in (np.zeros((1, 4, 1, 2)), np.zeros((1, 5, 1, 3)), np.zeros((1, 5, 2))):
        with pytest.raises(ValueError, match=r"ped_future must be \(N, n, P, 2\) matching pred \(1, 5, 2\); got"):
            collision(STRAIGHT, bad)
    with pytest.raises(ValueError, match="ped_future must be"):
        collision(STRAIGHT[0], np.zeros((5, 1, 1, 2)))


def test_metric_plugins_compute_with_their_parameters():
    from types import SimpleNamespace

    gt = np.concatenate([STRAIGHT, 0.1 * STRAIGHT])       # the second truth ends 0.5 m out
    turn = np.array([[[1, 0], [2, 0], [2, 1], [2, 2], [2, 3]]], float)
    pred = np.concatenate([turn, turn])
    ped = np.full((2, 5, 1, 2), np.nan)
    ped[1, 0, 0] = turn[0, 0]
    data = SimpleNamespace(pred=pred, gt=gt, ped_future=ped, has_peds=np.array([True, False]))
    aoe_max, aoe_mean_all, coll = build_metrics(["aoe"], {"aoe": {"reduce": "max"}}) + \
        build_metrics(["aoe"], {"aoe": {"min_gt_norm": 0}}) + build_metrics(["collision"])
    values = aoe_max.compute(data).values
    assert values[0] == pytest.approx(math.atan2(3, 2)) and np.isnan(values[1])
    assert aoe_max.params() == {"min_gt_norm": 1.0, "reduce": "max"}
    assert not np.isnan(aoe_mean_all.compute(data).values).any()
    res = coll.compute(data)   # the hit is in a sample without pedestrian data: not counted, and said so
    np.testing.assert_array_equal(res.values, [0.0, 0.0])
    np.testing.assert_array_equal(res.counts["no_ped_data"], [False, True])
    row = aggregate({"collision": res}, np.array(["crowd", "crowd"]))["all"]
    assert row["collision_no_ped_data"] == 1
    for bad in ({"aoe": {"min_gt_norm": True}}, {"collision": {"radius": True}}):
        with pytest.raises(UserError, match="must be"):
            build_metrics(list(bad), bad)


def test_a_scenario_with_nothing_counted_reports_none_and_all_comes_last():
    from n2n.analysis.metrics import conventions, scenario_order

    values = np.array([np.nan, 1.0])
    row = aggregate({"aoe": MetricResult(values, {})}, np.array(["crowd", "intersection"]))
    assert row["crowd"]["aoe"] is None and row["crowd"]["aoe_n"] == 0 and row["intersection"]["aoe"] == 1.0
    assert scenario_order(["all", "zeta", "intersection", "alpha", "crowd"]) == \
        ["crowd", "intersection", "alpha", "zeta", "all"]
    assert scenario_order(["zeta"]) == ["zeta"]
    conv = conventions(build_metrics(["ade", "fde"]))
    assert conv == {"ade": "metres, mean over waypoints", "fde": "metres, last waypoint", "units": "metres",
                    "frame": "robot frame at the current pose (x forward, y left)"}


def test_the_collision_plugin_uses_its_radius_and_counts_hits_with_pedestrian_data():
    from types import SimpleNamespace

    ped = np.full((2, 5, 1, 2), np.nan)
    ped[:, 2, 0] = STRAIGHT[0, 2] + [0.0, 0.4]          # 0.4 m from waypoint 2 at step 2, in both samples
    data = SimpleNamespace(pred=np.concatenate([STRAIGHT, STRAIGHT]), gt=np.concatenate([STRAIGHT, STRAIGHT]),
                           ped_future=ped, has_peds=np.array([True, False]))
    wide, narrow = build_metrics(["collision"], {"collision": {"radius": 0.5}})[0], \
        build_metrics(["collision"], {"collision": {"radius": 0.3}})[0]
    np.testing.assert_array_equal(wide.compute(data).values, [1.0, 0.0])   # no pedestrian data: no collision
    np.testing.assert_array_equal(narrow.compute(data).values, [0.0, 0.0])
    assert narrow.params() == {"radius": 0.3} and "within 0.3 m" in narrow.convention()
    with pytest.raises(UserError, match="metric aoe: reduce must be 'mean' or 'max', got 'median'"):
        build_metrics(["aoe"], {"aoe": {"reduce": "median"}})
