"""The closed loop as a study: the capture recorded, success without it, seeds x episodes, the table in compare."""
import json

import numpy as np
import pytest

from n2n.analysis.closed_loop_study import BY_COLUMN, build_study, seed_matrix
from n2n.analysis.intervals import proportion_interval
from n2n.cli import main
from n2n.deploy.closed_loop import (ClosedLoopResults, EpisodeResult, LoopParams, NavigatorDriver,
                                    camera_for, episode_seed, run_closed_loop, run_episode)
from n2n.errors import UserError
from n2n.sim.world import SCENARIOS
from fixtures import fake_run
from test_navigator import _student, tiny_cfg


def _nav():
    from n2n.deploy import Navigator

    cfg = tiny_cfg()
    return Navigator(_student(cfg), cfg)


class StopsBeforeTheGoal(NavigatorDriver):
    """A carrot on the route: waypoints 0.5 m apart towards the sub-goal (and a little of the
    network's plan), until 2.5 m from the goal, then standing still. It reaches the capture zone (3 m) under the policy, never the goal alone."""

    def plan(self, ep, frame, goal, goal_image, past):
        if ep.distance_to_goal() < 2.5:
            return np.zeros((self.horizon, 2))
        unit = goal / max(float(np.linalg.norm(goal)), 1e-9)
        carrot = unit[None, :] * 0.5 * np.arange(1, self.horizon + 1)[:, None]
        return carrot + 0.05 * super().plan(ep, frame, goal, goal_image, past)   # the network's state matters


def test_the_capture_is_recorded_and_success_without_it_is_the_policy_alone():
    nav = _nav()
    driver = StopsBeforeTheGoal(nav, camera_for(nav), name="stopper")
    assert driver.capture_m == pytest.approx(3.0)        # (n+1) x 0.5 m: the nearest goal training gave
    res = run_closed_loop(driver, ["frontal_approach"], episodes=1, seed=0, max_time=30.0)
    (e,) = res.episodes
    assert e.success and e.capture is not None and e.reached_capture_zone
    step = e.capture["step"]
    # the capture took over at the first step inside 3 m, where the trajectory was then
    goal = np.asarray(__import__("n2n.sim.scenarios", fromlist=["make_episode"]).make_episode(
        "frontal_approach", e.seed).goal, float)
    dist = np.linalg.norm(e.trajectory[:, :2] - goal, axis=1)
    assert step == int(np.argmax(dist < 3.0))
    assert (e.capture["x"], e.capture["y"]) == (pytest.approx(e.trajectory[step, 0]), pytest.approx(e.trajectory[step, 1]))
    assert 2.8 < e.capture["distance_to_goal"] < 3.0 and e.capture_steps == len(e.trajectory) - 1 - step
    assert e.without_capture["source"] == "shared prefix" and e.without_capture["success"] is False
    assert e.without_capture["time"] == pytest.approx(30.0)   # stood 2.5 m short until the time ran out
    pooled = res.pooled("stopper")
    assert (pooled["success"], pooled["success_without_capture"], pooled["reached_capture_zone"]) == (1, 0, 1)
    assert pooled["capture_m"] == [pytest.approx(3.0)]
    assert res.to_json()["episodes"][0]["capture"]["step"] == step


def test_the_forked_pair_is_exactly_the_two_episodes_driven_apart(tmp_path):
    """run_closed_loop drives the capture-off episode and forks the capture at its first step; each
    branch must be what a whole episode of its own gives, step for step (with --video, the pair is
    not forked: the capture-off episode is driven again, source "rerun")."""
    from n2n.deploy.closed_loop import run_episode_pair, without_capture_driver

    nav = _nav()
    driver = StopsBeforeTheGoal(nav, camera_for(nav), name="stopper")
    free = without_capture_driver(driver)
    seed = episode_seed(0, 0)
    pair = run_episode_pair(driver, free, "frontal_approach", seed, max_time=30.0)
    on = run_episode(driver, "frontal_approach", seed, max_time=30.0)
    off = run_episode(free, "frontal_approach", seed, max_time=30.0)
    np.testing.assert_array_equal(pair.trajectory, on.trajectory)
    assert pair.capture == on.capture and pair.metrics == on.metrics and pair.capture_steps == on.capture_steps
    assert pair.without_capture == {"success": off.success, "failure": off.failure, "time": off.time,
                                    "source": "shared prefix"}
    filmed = run_closed_loop(driver, ["frontal_approach"], episodes=1, seed=0, max_time=30.0,
                             video_dir=tmp_path / "vid").episodes[0]
    assert filmed.without_capture == pair.without_capture | {"source": "rerun"}
    np.testing.assert_array_equal(filmed.trajectory, on.trajectory)


def test_without_a_capture_step_the_capture_off_episode_is_the_same_episode():
    """What lets `without_capture` reuse an episode the capture never touched: the two loops act
    identically, step for step, until the first capture step."""
    nav = _nav()
    on = NavigatorDriver(nav, camera_for(nav))
    off = NavigatorDriver(nav, camera_for(nav), params=LoopParams(capture_m=0.0))
    seed = episode_seed(0, 0)
    a = run_episode(on, "intersection", seed, max_time=3.0)
    b = run_episode(off, "intersection", seed, max_time=3.0)
    assert a.capture is None and a.reached_capture_zone is False and b.reached_capture_zone is None
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    res = run_closed_loop(nav, ["intersection"], episodes=1, seed=0, max_time=3.0)
    assert res.episodes[0].without_capture == {"success": False, "failure": res.episodes[0].failure,
                                               "time": pytest.approx(3.0), "source": "identical"}


def _record(variant, train_seed, scenario, seed, success, collision=False, min_distance=1.0):
    e = EpisodeResult(variant, scenario, seed, success, collision, False, 0, False, min_distance, 10.0, 45.0, 5.0,
                      1.0, np.zeros((1, 3)), variant=variant, train_seed=str(train_seed), capture_m=3.0,
                      capture={"step": 1} if success else None, reached_capture_zone=success,
                      without_capture={"success": False, "source": "rerun"},
                      metrics={"success": float(success), "collision": float(collision), "min_distance": min_distance})
    return e


def test_two_seeds_share_the_episodes_and_get_the_crossed_proportion_interval():
    outcomes = {"0": [1, 1, 0, 1], "1": [0, 1, 0, 0]}
    eps = [_record("n2n", s, "crowd", episode_seed(0, i), bool(o[i]), min_distance=0.1 * i + float(s))
           for s, o in outcomes.items() for i in range(4)]
    records = ClosedLoopResults(eps).records()
    matrix, seeds = seed_matrix(records, BY_COLUMN["success"])
    assert seeds == ["0", "1"] and matrix.tolist() == [outcomes["0"], outcomes["1"]]
    study = build_study(records)
    expected = proportion_interval(np.array([outcomes["0"], outcomes["1"]], float))
    assert study.cell("n2n", "crowd", "success") == expected
    assert study.cell("n2n", "all", "success") == expected     # one scenario: all is the same episodes
    assert study.cell("n2n", "crowd", "success_without_capture").estimate == 0.0
    assert study.cell("n2n", "crowd", "min_distance").estimate == pytest.approx(np.mean([0.1 * i + s for s in (0, 1)
                                                                                         for i in range(4)]))
    assert study.seeds["n2n"] == ["0", "1"] and study.capture_m["n2n"] == [3.0]
    with pytest.raises(UserError, match="same simulator episodes"):
        build_study(records[:-1])                  # seed 1 lacks an episode seed 0 drove
    with pytest.raises(UserError, match="twice"):
        build_study(records + records[:1])


def test_sim_on_a_sweep_folder_drives_every_seed_on_the_same_episodes(tmp_path, capsys):
    cfg = tiny_cfg()
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        run = fake_run(sweep / "runs" / f"tiny-s{seed}", cfg, _student(cfg).state_dict())
        (run / "run.json").write_text(json.dumps({"name": f"tiny-s{seed}", "variant": "tiny", "seed": seed,
                                                  "stages": {"finetune": "finetune"}}))
    args = ["sim", str(sweep), "--scenario", "human_following", "--episodes", "2", "--max-time", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "final approach (capture)" in out and "tiny 3 m" in out
    data = json.loads((sweep / "sim" / "closed_loop.json").read_text())
    eps = data["episodes"]
    assert {(e["train_seed"], e["seed"]) for e in eps} == {(s, episode_seed(0, i)) for s in ("0", "1") for i in range(2)}
    assert data["study"]["tiny"]["seeds"] == ["0", "1"] and data["study"]["tiny"]["capture_m"] == [3.0]
    assert data["conditions"]["first_seed"] == episode_seed(0, 0) and "min_distance" in data["metrics"]
    assert all("capture" in e and "without_capture" in e and "intimate_time" in e["metrics"] for e in eps)
    from n2n.analysis.closed_loop_table import read_sim_results

    assert all(len(r["digest"]) == 16 for r in data["conditions"]["runs"])
    assert read_sim_results([sweep]).warnings == []
    record = (sweep / "runs" / "tiny-s1" / "run.json").read_text()
    fake_run(sweep / "runs" / "tiny-s1", cfg, _student(cfg).state_dict())   # trained again: other weights
    (sweep / "runs" / "tiny-s1" / "run.json").write_text(record)
    (warning,) = read_sim_results([sweep]).warnings
    assert "tiny-s1 was trained again after its closed loop" in warning
    # two run folders of one variant, given one by one: one row over both seeds, written where --out says
    runs = [str(sweep / "runs" / f"tiny-s{s}") for s in (0, 1)]
    assert main(["sim", *runs, *args[2:], "--out", str(tmp_path / "two.json")]) == 0
    assert json.loads((tmp_path / "two.json").read_text())["study"]["tiny"]["seeds"] == ["0", "1"]
    assert main(["sim", str(tmp_path / "nothing-here")]) == 2
    assert main(["sim", "--expert", "--parallel", "0"]) == 2


def _sweep_with_results(folder):
    from test_compare import write_results

    return write_results(folder)


def test_compare_adds_the_closed_loop_table_only_when_the_sweep_has_sim_results(tmp_path):
    from n2n.analysis.compare import compare
    from n2n.deploy.sim_sweep import write_results

    sweep = _sweep_with_results(tmp_path / "sweep")
    res = compare([sweep], tmp_path / "plain", report=False)
    assert "Closed loop" not in res.files["results.md"].read_text() and res.sim is None
    eps = [_record(v, s, scen, episode_seed(0, i), (i + s) % 2 == 0) for v in ("n2n", "no_text") for s in (0, 1)
           for scen in SCENARIOS for i in range(3)]
    write_results(ClosedLoopResults(eps), sweep / "sim" / "closed_loop.json",
                  {"episodes_per_scenario": 3, "first_seed": 10000, "last_seed": 10002, "radius": 0.0})
    res = compare([sweep], tmp_path / "with", report=True, attention_samples=0, topdown_samples=0)
    md = res.files["results.md"].read_text()
    assert "## Closed loop" in md and "n2n: 3 m" in md and "Intersection ↑Success w/o capture" in md
    assert "↑success_without_capture (rate)" in md and "↓intimate_time (s)" in md and "surface to surface" in md
    html = res.files["report.html"].read_text()
    assert "Closed loop (Table 2 layout" in html and "Reached the capture zone under the policy" in html
    from n2n.analysis import report as rep
    from test_report import parse_tables, table_width_px

    body_px = rep.PAGE_WIDTH_PX - 2 * rep.BODY_MARGIN_PX - 17     # as Table 1's: a 1400 px window
    mine = parse_tables(html[html.index("Closed loop (Table 2 layout"):])
    assert len(mine) == 3 + 2                                      # collision, success, w/o capture; 2 x all
    for rows in mine:
        assert table_width_px(rows) <= body_px, [c.lines for c in rows[0]]
        assert all(len(c.lines) <= 2 and len(c.breaks) <= 2 for row in rows for c in row)
    from n2n.analysis.closed_loop_table import closed_loop_rows

    cols, rows = closed_loop_rows(res.sim)                 # what --wandb logs as the table closed_loop
    row = next(r for r in rows if r[:2] == ["n2n", "all"])
    assert row[cols.index("success_estimate")] == pytest.approx(res.sim.study().cell("n2n", "all", "success").estimate)
    assert row[cols.index("capture_m")] == "3"
    (sweep / "sim" / "closed_loop.json").write_text(json.dumps({"schema": "something-else", "episodes": []}))
    with pytest.raises(UserError, match="schema"):
        compare([sweep], tmp_path / "bad", report=False)
    (sweep / "sim" / "closed_loop.json").write_text("{not json")
    with pytest.raises(UserError, match="closed_loop.json"):
        compare([sweep], tmp_path / "bad", report=False)
