"""Closed loop: deterministic episodes, the expert succeeds, the Table 2 layout, `n2n sim`."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from n2n.cli import main
from n2n.sim.world import SCENARIOS
from n2n.deploy import Navigator
from n2n.deploy.closed_loop import (EVAL_SEED_OFFSET, ClosedLoopResults, EpisodeResult, NavigatorDriver,
                                    camera_for, episode_seed, goal_distance, run_closed_loop, run_episode)
from n2n.errors import UserError
from fixtures import fake_run
from test_navigator import _student, tiny_cfg


def _nav():
    cfg = tiny_cfg()
    return Navigator(_student(cfg), cfg)


def test_an_episode_is_deterministic_for_a_seed():
    nav = _nav()
    runs = [run_episode(NavigatorDriver(nav, camera_for(nav)), "frontal_approach", episode_seed(0, 0), max_time=4.0)
            for _ in range(2)]
    a, b = (r.trajectory for r in runs)
    assert a.shape == (41, 3)
    np.testing.assert_array_equal(a, b)
    assert runs[0].to_json() == runs[1].to_json() | {"policy_ms": runs[0].policy_ms}


def test_the_policy_gets_a_goal_as_far_ahead_as_training_did():
    nav = _nav()
    driver = NavigatorDriver(nav, camera_for(nav))
    expected = goal_distance(nav.cfg, nav.data_info)
    n = nav.cfg["data"]["context"]
    assert expected == pytest.approx((n + 1 + 4 * n) / 2 * 0.5)   # beyond: mean of n+1..4n steps, 0.5 m each
    run_episode(driver, "intersection", episode_seed(0, 1), max_time=1.0)
    assert driver.goal is not None and 0.85 * expected < np.linalg.norm(driver.goal) < 1.05 * expected
    assert nav.frames_seen == 2   # 2 Hz: at t = 0 and 0.5 s
    horizon = dict(nav.cfg, data={**nav.cfg["data"], "goal": "horizon"})
    assert goal_distance(horizon, {"metric_waypoint_spacing": 0.4, "stride": 2}) == pytest.approx(n * 0.8)


def test_plans_are_tracked_from_the_pose_they_were_made_at():
    """The waypoints a plan returns are in the robot frame at planning time, not the sub-goal's."""
    nav = _nav()
    driver = NavigatorDriver(nav, camera_for(nav))
    ep = run_episode(driver, "crowd", episode_seed(0, 2), max_time=0.3)  # one plan, a few tracker steps
    assert nav.frames_seen == 1
    start = ep.trajectory[0]
    np.testing.assert_allclose(driver._pose0, start, atol=1e-9)


def test_the_expert_succeeds_through_the_same_loop():
    res = run_closed_loop("expert", None, episodes=1, seed=0)
    assert [e.scenario for e in res.episodes] == list(SCENARIOS)
    assert sum(e.success for e in res.episodes) >= 4, [e.to_json() for e in res.episodes]
    assert not any(e.wall_contact for e in res.episodes)


def test_contact_radius_counts_collisions():
    res = run_closed_loop("expert", "crowd", episodes=1, seed=0, radius=50.0, max_time=0.5)
    assert res.episodes[0].contact and res.episodes[0].collision


def test_evaluation_seeds_are_not_training_seeds():
    from n2n.sim.synth import TRAIN_SEED_MIN, episode_seed as train_seed

    assert episode_seed(0, 0) == EVAL_SEED_OFFSET and episode_seed(2, 5) == EVAL_SEED_OFFSET + 2005
    assert min(train_seed(s, sc, i) for s in range(3) for sc in SCENARIOS for i in range(20)) >= TRAIN_SEED_MIN
    with pytest.raises(UserError, match="--seed"):
        episode_seed(10**6, 0)


def _result(policy, scenario, success, collision, seed=0, train_seed="0"):
    return EpisodeResult(policy, scenario, seed, success, collision, False, int(collision), False, 1.0, 10.0, 45.0,
                         5.0, 1.0, np.zeros((1, 3)), train_seed=train_seed,
                         metrics={"success": float(success), "collision": float(collision)})


def test_table_has_the_paper_layout():
    eps = [_result("n2n", "frontal_approach", True, k == 0, k) for k in range(4)]
    eps += [_result("n2n", "intersection", k < 2, False, k) for k in range(4)]
    eps += [_result("expert", s, True, False, k) for s in ("intersection", "frontal_approach") for k in range(4)]
    res = ClosedLoopResults(eps)
    text = res.format_table()
    head, _, n2n, expert = text.splitlines()
    assert head.index("Intersection") < head.index("Frontal Approach") < head.index("All")
    cells = [c.strip() for c in n2n.strip("|").split("|")]
    assert cells == ["n2n", "0", "0/4", "2/4", "1/4", "4/4", "0.50/4", "3/4"]   # capture 0 m: none
    assert res.table()["expert"]["all"] == {"collision": 0.0, "success": 4.0, "trials": 4}


def test_cli_sim_runs_a_policy_and_the_expert_with_videos(tmp_path, capsys):
    cfg = tiny_cfg()
    run = tmp_path / "tiny-run"
    fake_run(run, cfg, _student(cfg).state_dict())
    args = ["sim", str(run), "--expert", "--scenario", "human_following", "--episodes", "1", "--max-time", "2",
            "--video", str(tmp_path / "vid")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| tiny-run " in out and "| expert " in out and "Human Following ↓Collision" in out
    gifs = sorted(p.name for p in (tmp_path / "vid").iterdir())
    assert gifs == [f"expert_human_following_{EVAL_SEED_OFFSET}.gif", f"tiny-run_human_following_{EVAL_SEED_OFFSET}.gif"]
    import imageio.v3 as iio

    assert iio.imread(tmp_path / "vid" / gifs[1]).shape[0] == 5   # frames at 0, 0.5 .. 1.5 s and the end
    assert main(["sim", "--expert", "--scenario", "crowds"]) == 2
    assert "did you mean 'crowd'" in capsys.readouterr().err
    assert main(["sim"]) == 2
    assert main(["sim", "--oracle", "--expert"]) == 2
    assert "sim --oracle: give a RUN" in capsys.readouterr().err
    # the oracle row drives the run's loop; the summary gives intervals and failure classes
    assert main([*args[:-2], "--oracle", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {"tiny-run", "oracle", "expert"} <= set(printed["pooled"])
    assert set(printed["pooled"]["oracle"]["failures"]) == {"left_route", "collision", "stuck", "timeout"}
    assert all("failure" in e and "route_deviation" in e for e in printed["episodes"])


def test_gif_writer_is_atomic(tmp_path, monkeypatch):
    import imageio.v3 as iio

    from n2n.deploy.gif import write_gif

    frames = [np.full((8, 8, 3), v, np.uint8) for v in (0, 255)]
    path = write_gif(tmp_path / "ep.gif", frames)
    assert iio.imread(path).shape[0] == 2

    def crash(target, *args, **kwargs):  # a kill half-way through the encoder
        Path(target).write_bytes(b"GIF89a")
        raise KeyboardInterrupt

    monkeypatch.setattr(iio, "imwrite", crash)
    with pytest.raises(KeyboardInterrupt):
        write_gif(tmp_path / "ep.gif", frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.gif"]  # the old GIF, whole; no temp file
    assert iio.imread(path).shape[0] == 2


class StopsShort:
    """The expert, until it is ``short`` metres from the goal; then it stands still until time runs out."""

    name = "stops_short"

    def __init__(self, short: float):
        from n2n.deploy.closed_loop import ExpertDriver

        self.expert, self.short, self.closest = ExpertDriver(), short, float("inf")

    def reset(self, ep):
        self.expert.reset(ep)
        self.step_ms = []

    def act(self, ep):
        self.closest = min(self.closest, ep.distance_to_goal())
        return (0.0, 0.0) if ep.distance_to_goal() < self.short else self.expert.act(ep)


def test_a_driver_that_stops_short_of_the_goal_never_counts_as_a_success():
    from n2n.sim.world import GOAL_TOLERANCE
    from n2n.deploy.closed_loop import ExpertDriver

    seed = episode_seed(0, 0)
    assert run_episode(ExpertDriver(), "human_following", seed).success   # the same route, driven to the end
    for short in (2.5 * GOAL_TOLERANCE, 3.0):       # stopped 1 m and 3 m away: both well inside 4 m
        driver = StopsShort(short)
        res = run_episode(driver, "human_following", seed)
        assert GOAL_TOLERANCE < driver.closest < short + 0.3    # it came close, then stood still
        assert not res.success and res.time == pytest.approx(res.time_limit)


def test_the_oracle_drives_the_policies_own_loop_and_reaches_the_experts_success():
    """The oracle overrides only the prediction: sub-goals, rendering, plan rate, frame transforms
    and Pure Pursuit are the Navigator driver's own. With the expert's future as its plan it must
    reach the goal where the expert does: if it did not, the loop would be losing episodes."""
    from n2n.deploy.closed_loop import NavigatorDriver, OracleDriver

    own = {k for k, v in vars(OracleDriver).items() if callable(v)}
    assert own == {"__init__", "plan"}
    assert OracleDriver.act is NavigatorDriver.act and OracleDriver.subgoal_pose is NavigatorDriver.subgoal_pose
    nav = _nav()
    calls = []
    oracle = OracleDriver(nav, camera_for(nav))
    real_plan = oracle.plan
    oracle.plan = lambda *a: calls.append(a) or real_plan(*a)
    res = run_closed_loop(oracle, ["frontal_approach", "intersection"], episodes=1, seed=0, without_capture=False)
    assert all(e.capture is not None and e.without_capture is None for e in res.episodes)
    expert = run_closed_loop("expert", ["frontal_approach", "intersection"], episodes=1, seed=0)
    assert [e.success for e in res.episodes] == [e.success for e in expert.episodes] == [True, True]
    assert res.episodes[0].policy == "oracle" and res.episodes[0].failure is None
    # replanned at the training frame rate through the same call a network gets, until the final approach
    from n2n.sim.scenarios import make_episode

    outside = 0.0
    for e in res.episodes:
        goal = np.asarray(make_episode(e.scenario, e.seed).goal, dtype=float)
        outside += 0.1 * int((np.linalg.norm(e.trajectory[:-1, :2] - goal, axis=1) >= oracle.capture_m).sum())
    assert len(calls) == pytest.approx(outside / 0.5, abs=3)


def test_failed_episodes_are_classified():
    from n2n.deploy.closed_loop import classify_failure, route_deviation

    still = np.zeros((200, 3))
    moving = np.stack([np.linspace(0, 20, 200), np.zeros(200), np.zeros(200)], 1)
    assert classify_failure(True, False, 0.0, True, moving) is None
    assert classify_failure(False, True, 0.0, True, moving) == "left_route"      # hit a wall
    assert classify_failure(False, False, 2.0, True, moving) == "left_route"     # strayed over 1.5 m
    assert classify_failure(False, False, 0.2, True, moving) == "collision"
    assert classify_failure(False, False, 0.2, False, still) == "stuck"
    assert classify_failure(False, False, 0.2, False, moving) == "timeout"
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert route_deviation(np.array([[5.0, 1.0, 0], [10.5, 5.0, 0]]), route) == pytest.approx(1.0)


def test_one_seed_gets_the_wilson_interval_through_proportion_interval(capsys):
    eps = [_result("n2n", "intersection", k < 3, k == 0, k) for k in range(10)]
    res = ClosedLoopResults(eps)
    pooled = res.pooled("n2n")
    low, high = pooled["success_ci95"]   # textbook Wilson: 3/10 -> [0.108, 0.603]
    assert (low, high) == (pytest.approx(0.1078, abs=1e-3), pytest.approx(0.6032, abs=1e-3))
    assert pooled["success"] == 3 and pooled["capture_m"] == [0.0]
    assert "3/10 [0.11, 0.60]" in res.format_summary() and "fail: stuck" in res.format_summary()


def test_the_last_metres_are_a_final_approach_to_the_goal_not_a_question_the_policy_never_trained_on():
    """Inside the nearest goal distance training gave ((n+1) steps of 0.5 m for goals beyond the
    horizon), the tracker drives straight at the goal and the policy is not asked; with
    ``capture_m=0`` the policy plans to the end."""
    from n2n.deploy.closed_loop import LoopParams, nearest_goal_distance
    from n2n.sim.scenarios import make_episode

    nav = _nav()
    n = nav.cfg["data"]["context"]
    assert nearest_goal_distance(nav.cfg, nav.data_info) == pytest.approx((n + 1) * 0.5)
    assert nearest_goal_distance(dict(nav.cfg, data={**nav.cfg["data"], "goal": "random"})) == pytest.approx(0.5)
    driver = NavigatorDriver(nav, camera_for(nav))
    assert driver.capture_m == pytest.approx((n + 1) * 0.5)

    def near_goal(side: float):
        ep = make_episode("frontal_approach", episode_seed(0, 0))
        gx, gy = np.asarray(ep.goal, dtype=float)
        # 1.5 m short of the goal, 0.6 m to one side, heading along +x of the world
        ep.robot.x, ep.robot.y, ep.robot.yaw, ep.robot.v = gx - 1.5, gy + side, 0.0, 0.5
        return ep

    def refuse(*_):
        raise AssertionError("the policy was asked inside the capture radius")

    driver.plan = refuse
    for side in (-0.6, 0.6):
        v, w = driver.act(near_goal(side))
        assert v > 0 and np.sign(w) == -np.sign(side)   # turns towards the goal, whichever side it lies
    asked = []
    free = NavigatorDriver(nav, camera_for(nav), params=LoopParams(capture_m=0.0))
    free.plan = lambda *a: asked.append(a) or np.zeros((n, 2))
    free.act(near_goal(0.6))
    assert len(asked) == 1
    with pytest.raises(UserError, match="--capture"):
        NavigatorDriver(nav, camera_for(nav), params=LoopParams(capture_m=-1.0))


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_sim_rejects_a_capture_radius_that_is_not_a_distance(bad, capsys):
    assert main(["sim", "--expert", "--capture", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--capture" in err[0]
