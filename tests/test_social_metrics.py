"""Each social-navigation metric on a hand-made trajectory with a known value, its rule pinned."""
import math

import numpy as np
import pytest

from n2n.sim.social_metrics import BY_NAME, METRICS, EpisodeTrace, definitions, evaluate

DT = 0.1
ROBOT, PERSON = 0.3, 0.25


def trace(xy, yaw=None, people=None, route=((0.0, 0.0), (10.0, 0.0)), reached=True, wall=False, yields=0,
          radius=0.0, progress=None):
    xy = np.asarray(xy, float)
    yaw = np.zeros(len(xy)) if yaw is None else np.asarray(yaw, float)
    people = np.zeros((len(xy), 0, 2)) if people is None else np.asarray(people, float)
    route = np.asarray(route, float)
    return EpisodeTrace(dt=DT, poses=np.column_stack([xy, yaw]), people=people,
                        people_radius=np.full(people.shape[1], PERSON), robot_radius=ROBOT, goal=route[-1],
                        route=route, route_progress=float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
                        if progress is None else progress, reached_goal=reached, wall_contact=wall,
                        forced_yields=yields, contact_radius=radius)


def standing_near(gap, seconds=2.0):
    """The robot stands still for `seconds`; a person stands so that the discs are `gap` apart."""
    steps = int(round(seconds / DT))
    robot = np.zeros((steps + 1, 2))
    person = np.tile([[gap + ROBOT + PERSON, 0.0]], (steps + 1, 1))[:, None, :]
    return trace(robot, people=person, reached=False)


def test_a_robot_0_4_m_from_a_standing_person_for_2_s_spends_2_s_in_intimate_space():
    m = evaluate(standing_near(0.4))
    assert m["intimate_time"] == pytest.approx(2.0)
    assert m["personal_time"] == pytest.approx(2.0)      # personal space includes intimate
    assert m["min_distance"] == pytest.approx(0.4)       # surface to surface, not centre (0.95)
    assert m["contact"] == 0.0 and m["collision"] == 0.0


@pytest.mark.parametrize("gap, intimate, personal", [(0.44, 2.0, 2.0), (0.46, 0.0, 2.0), (1.19, 0.0, 2.0),
                                                     (1.21, 0.0, 0.0)])
def test_the_zone_thresholds_are_0_45_and_1_2_m(gap, intimate, personal):
    m = evaluate(standing_near(gap))
    assert (m["intimate_time"], m["personal_time"]) == (pytest.approx(intimate), pytest.approx(personal))


def test_the_start_is_not_a_step_and_an_absent_person_is_not_near():
    people = np.full((21, 1, 2), np.nan)
    people[0, 0] = [0.5, 0.0]           # only at the start: no step counts it
    people[5:8, 0] = [0.6, 0.0]         # three steps at a gap of 0.05 m
    m = evaluate(trace(np.zeros((21, 2)), people=people, reached=False))
    assert m["intimate_time"] == pytest.approx(0.3)
    assert m["min_distance"] == pytest.approx(0.5 - ROBOT - PERSON)
    assert math.isnan(evaluate(trace(np.zeros((21, 2)), reached=False))["min_distance"])  # nobody ever


def test_contact_collision_and_forced_yields():
    touching = standing_near(-0.01)   # the discs overlap by 1 cm
    assert evaluate(touching)["contact"] == 1.0 and evaluate(touching)["collision"] == 1.0
    assert evaluate(standing_near(0.01))["contact"] == 0.0
    near = standing_near(0.2)
    wider = EpisodeTrace(**{**near.__dict__, "contact_radius": 0.2})   # --radius 0.2: a gap of 0.2 m counts
    assert evaluate(wider)["contact"] == 1.0
    yielded = evaluate(trace(np.zeros((5, 2)), reached=False, yields=2))
    assert yielded["forced_yields"] == 2.0 and yielded["collision"] == 1.0 and yielded["contact"] == 0.0


def straight(length=10.0, steps=100):
    return np.column_stack([np.linspace(0.0, length, steps + 1), np.zeros(steps + 1)])


def test_success_timeout_time_to_goal_and_path_length():
    done = evaluate(trace(straight()))
    assert done["success"] == 1.0 and done["timeout"] == 0.0
    assert done["time_to_goal"] == pytest.approx(100 * DT) and done["path_length"] == pytest.approx(10.0)
    late = evaluate(trace(straight(), reached=False))
    assert late["success"] == 0.0 and late["timeout"] == 1.0 and math.isnan(late["time_to_goal"])
    crashed = evaluate(trace(straight(), reached=True, wall=True))
    assert crashed["success"] == 0.0 and crashed["timeout"] == 0.0


def test_spl_is_one_on_the_straight_route_and_route_over_path_on_a_detour():
    assert evaluate(trace(straight()))["spl"] == pytest.approx(1.0)
    assert evaluate(trace(straight(9.6)))["spl"] == pytest.approx(1.0)   # stopped inside the tolerance
    h = math.sqrt(6.25 ** 2 - 5.0 ** 2)            # (0,0) -> (5,h) -> (10,0): 12.5 m
    up = np.column_stack([np.linspace(0, 5, 51), np.linspace(0, h, 51)])
    down = np.column_stack([np.linspace(5, 10, 51), np.linspace(h, 0, 51)])[1:]
    detour = trace(np.vstack([up, down]))
    assert evaluate(detour)["path_length"] == pytest.approx(12.5)
    assert evaluate(detour)["spl"] == pytest.approx(10.0 / 12.5)
    assert evaluate(trace(np.vstack([up, down]), reached=False))["spl"] == 0.0


def test_jerk_is_zero_at_constant_acceleration_and_j_at_constant_jerk():
    t = np.arange(0, 31) * DT
    accel = np.column_stack([0.5 * 0.8 * t ** 2, 0.2 * t])
    assert evaluate(trace(accel))["jerk"] == pytest.approx(0.0, abs=1e-6)
    jerky = np.column_stack([1.5 * t ** 3 / 6, np.zeros_like(t)])       # jerk 1.5 m/s^3
    assert evaluate(trace(jerky))["jerk"] == pytest.approx(1.5)
    assert math.isnan(evaluate(trace(accel[:3]))["jerk"])


def test_path_irregularity_counts_only_the_turning_the_route_does_not_need():
    xy = straight()
    assert evaluate(trace(xy))["path_irregularity"] == pytest.approx(0.0)
    wobble = np.zeros(len(xy))
    wobble[1:-1:2] = 0.1                  # 0.1 rad out and back at every other step: 100 x 0.1 rad
    assert evaluate(trace(xy, yaw=wobble))["path_irregularity"] == pytest.approx(100 * 0.1 / 10.0)
    facing_up = np.full(len(xy), 0.0)
    facing_up[0] = math.pi / 2            # starts facing +y, turns onto the route at once: needed
    assert evaluate(trace(xy, yaw=facing_up))["path_irregularity"] == pytest.approx(0.0)
    # a route with a left corner at (5, 0): the quarter turn there is needed, once passed
    leg1 = np.column_stack([np.linspace(0, 5, 51), np.zeros(51)])
    leg2 = np.column_stack([np.full(50, 5.0), np.linspace(0.1, 5, 50)])
    yaw = np.r_[np.zeros(51), np.full(50, math.pi / 2)]
    corner = ((0.0, 0.0), (5.0, 0.0), (5.0, 5.0))
    assert evaluate(trace(np.vstack([leg1, leg2]), yaw=yaw, route=corner))["path_irregularity"] == \
        pytest.approx(0.0, abs=1e-9)
    before = trace(np.vstack([leg1, leg2]), yaw=yaw, route=corner, progress=4.0)   # not past the corner
    assert evaluate(before)["path_irregularity"] == pytest.approx((math.pi / 2) / 10.0)


def test_every_metric_states_its_unit_direction_and_source():
    defs = definitions()
    assert list(defs) == [m.name for m in METRICS]
    required = {"success", "collision", "timeout", "time_to_goal", "path_length", "spl", "min_distance",
                "intimate_time", "personal_time", "forced_yields", "path_irregularity", "jerk"}
    assert required <= set(BY_NAME)
    for name, d in defs.items():
        assert d["unit"] and d["direction"] in ("higher", "lower") and d["source"] and d["definition"], name
    assert "surface" in BY_NAME["min_distance"].compute.__doc__
