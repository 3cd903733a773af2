"""DAgger in the embedded simulator: β's schedule, the seed ranges, the expert's labels, the
rollouts and the aggregate they write, and the stage run end to end (n2n/runner/dagger.py)."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from fixtures import REPO, TINY_OVERRIDES, baseline_names, card_horizon, make_gnm

from n2n.errors import UserError


def tiny_n2n_cfg(root=None, *extra: str) -> dict:
    from n2n.policies import get_policy

    data = ["data.name=gnm", f"data.root={root}"] if root is not None else []
    policy = get_policy("narrate2nav")
    return policy.config(policy.tiny, overrides=[*data, "data.image_size=[36,48]", *TINY_OVERRIDES, *extra])


def tiny_job(cfg, out=None, **kw):
    import torch

    from n2n.deploy.dagger_rollout import RolloutJob
    from n2n.policies import policy_for

    torch.manual_seed(0)
    net = policy_for(cfg).build_net(cfg)
    return RolloutJob(cfg=cfg, state_dict=net.state_dict(), data_info={}, out=None if out is None else str(out), **kw)


# ----------------------------------------------------------------------------- schedule and seeds

def test_beta_decays_geometrically_from_its_start():
    from n2n.deploy.dagger_rollout import beta_at

    assert [beta_at(0.5, 0.5, i) for i in range(4)] == [0.5, 0.25, 0.125, 0.0625]
    assert beta_at(1.0, 1.0, 7) == 1.0 and beta_at(0.0, 0.5, 0) == 0.0
    assert beta_at(0.8, 0.9, 2) == pytest.approx(0.648)


def test_rollout_validation_and_test_seeds_never_meet():
    from n2n.deploy.closed_loop import EVAL_SEED_OFFSET, MAX_EPISODES, episode_seed
    from n2n.deploy.dagger_rollout import VAL_SEED_OFFSET, rollout_seed, validation_seed
    from n2n.sim.synth import TRAIN_SEED_MIN

    rollouts = {rollout_seed(s, r, e) for s in range(3) for r in range(4) for e in range(50)}
    assert len(rollouts) == 3 * 4 * 50 and min(rollouts) >= TRAIN_SEED_MIN
    val = [validation_seed(e) for e in range(EVAL_SEED_OFFSET - VAL_SEED_OFFSET)]
    assert (min(val), max(val)) == (1_000, 9_999)
    assert max(val) < episode_seed(0, 0) == EVAL_SEED_OFFSET        # the lowest test seed
    limit = (TRAIN_SEED_MIN - EVAL_SEED_OFFSET) // MAX_EPISODES
    assert episode_seed(limit - 1, MAX_EPISODES - 1) < TRAIN_SEED_MIN  # the highest test seed
    with pytest.raises(UserError, match="val_episodes"):
        validation_seed(EVAL_SEED_OFFSET - VAL_SEED_OFFSET)
    with pytest.raises(UserError, match="val_episodes"):
        validation_seed(-1)


def test_dagger_defaults_list_every_simulator_scenario():
    from n2n.config.stages import DAGGER
    from n2n.sim.world import SCENARIOS

    assert DAGGER.defaults()["scenarios"] == list(SCENARIOS)


@pytest.mark.parametrize("bad, match", [("[crowd, nope]", r"scenarios\[1\]: unknown scenario 'nope'"),
                                        ("[]", "scenarios: empty")])
def test_bad_dagger_scenarios_are_user_errors(bad, match):
    with pytest.raises(UserError, match=match):
        tiny_n2n_cfg(None, "stages=[finetune,dagger,eval]", f"dagger.scenarios={bad}")


def test_dagger_is_optional_and_eval_deploys_it_when_listed():
    from n2n.policies import get_policy
    from n2n.runner.plan import plan_stages

    cfg = tiny_n2n_cfg(None)
    assert "dagger" not in cfg["stages"]
    assert [p.stage for p in plan_stages(cfg, "fp")] == ["teacher", "pretrain", "finetune", "eval"]
    plans = plan_stages(tiny_n2n_cfg(None, "stages=[teacher,pretrain,finetune,dagger,eval]"), "fp")
    assert [p.stage for p in plans] == ["teacher", "pretrain", "finetune", "dagger", "eval"]
    assert plans[-1].upstream == ("dagger",) and plans[3].upstream == ("finetune",)
    # the stages before dagger keep their hashes: a finished pipeline's stages are reused
    assert [p.hash for p in plans[:3]] == [p.hash for p in plan_stages(cfg, "fp")[:3]]
    for name in ("gnm", "vint", "nomad", "citywalker", "narrate2nav"):
        policy = get_policy(name)
        assert policy.stages[-1].name == "dagger" and policy.stages[-1].needs == (policy.final_stage,)


# ----------------------------------------------------------------------------- labels

def test_expert_label_is_its_rollout_in_a_copy_and_leaves_the_world_alone():
    from n2n.sim.camera import CameraModel
    from n2n.sim.expert import expert_action
    from n2n.sim.labels import expert_future
    from n2n.sim.scenarios import make_episode

    ep = make_episode("frontal_approach", 2**24 + 7)
    for _ in range(12):   # off the expert's path: a state the expert did not drive into
        ep.step(0.6, 0.3)
    before = copy.deepcopy(ep)
    label = expert_future(ep, 6, 5, camera=CameraModel.default((24, 32)))
    mine = copy.deepcopy(before)
    points = []
    for _ in range(6):
        for _ in range(5):
            mine.step(*expert_action(mine))
        points.append(mine.robot.pose)
    np.testing.assert_array_equal(label.poses, np.array(points))
    assert len(label.frames) == 6 and label.frames[0].shape == (24, 32, 3) and label.steps == 30
    # the world the learner drives is as it was: the same state, and it steps on identically
    assert (ep.time, ep.steps) == (before.time, before.steps)
    np.testing.assert_array_equal(ep.robot.pose, before.robot.pose)
    np.testing.assert_array_equal(ep.crowd.pos, before.crowd.pos)
    for _ in range(5):
        ep.step(0.5, 0.0)
        before.step(0.5, 0.0)
    np.testing.assert_array_equal(ep.crowd.pos, before.crowd.pos)


def test_beta_one_drives_the_experts_states_through_the_loop(tmp_path):
    """β = 1 is behaviour cloning's data: every executed plan is the expert's, so the episode is
    the oracle's (the expert's waypoints through the same loop), whatever the network."""
    from n2n.deploy.closed_loop import LoopParams, OracleDriver, camera_for, run_episode
    from n2n.deploy.dagger_rollout import run_rollouts
    from n2n.deploy.navigator import Navigator
    from n2n.policies import policy_for

    cfg = tiny_n2n_cfg(None)
    job = tiny_job(cfg, tmp_path, episodes=(("frontal_approach", 2**24 + 3),), beta=1.0, max_time=4.0)
    out = run_rollouts(job)
    assert out.states and not any(s.learner_drove for s in out.states)
    net = policy_for(cfg).build_net(cfg)
    net.load_state_dict(job.state_dict)
    nav = Navigator(net.eval(), cfg)
    oracle = run_episode(OracleDriver(nav, camera_for(nav, cfg), params=LoopParams(capture_m=0.0)),
                         "frontal_approach", 2**24 + 3, max_time=4.0)
    np.testing.assert_allclose(out.episodes[0].trajectory, oracle.trajectory, atol=1e-9)


def test_batched_rollouts_equal_one_episode_at_a_time(tmp_path):
    """The lockstep batch across episodes drives each episode as it would alone."""
    from n2n.deploy.dagger_rollout import run_rollouts

    cfg = tiny_n2n_cfg(None)
    eps = (("frontal_approach", 2**24 + 3), ("crowd", 2**24 + 4))
    both = run_rollouts(tiny_job(cfg, episodes=eps, max_time=3.0))
    for k, ep in enumerate(eps):
        alone = run_rollouts(tiny_job(cfg, episodes=(ep,), max_time=3.0))
        np.testing.assert_allclose(both.episodes[k].trajectory, alone.episodes[0].trajectory, atol=1e-4)


@pytest.mark.parametrize("name", baseline_names())
def test_every_baselines_navigators_share_one_inference_network_for_the_batch(name):
    """The rollouts batch every lane through one network: a baseline whose deployed step is a
    folded copy (GNM, ViNT) must give every Navigator the same copy, not one each."""
    import torch

    from n2n.deploy.navigator import Navigator, predict_batch
    from n2n.policies import get_policy, policy_for

    policy = get_policy(name)
    cfg = policy.config(policy.tiny, overrides=["data.image_size=[36,48]", *card_horizon(name)])
    torch.manual_seed(0)
    net = policy_for(cfg).build_net(cfg).eval().for_inference()
    assert net.for_inference() is net
    navs = [Navigator(net, cfg) for _ in range(2)]
    assert navs[0].net is navs[1].net
    rng = np.random.default_rng(0)
    for nav in navs:
        for _ in range(nav.context + 1):
            frame = rng.integers(0, 255, (36, 48, 3), dtype=np.uint8)
            nav.push(frame, goal_image=frame if "goal_image" in net.needs else None, encode=False,
                     past_waypoints=np.zeros((nav.context, 2)) if "past_waypoints" in net.needs else None)
    plans = predict_batch(navs, [(2.0, 0.5), (3.0, -1.0)])
    assert len(plans) == 2 and plans[0].shape == plans[1].shape and plans[0].shape[1] == 2
    assert np.isfinite(plans).all()


# ----------------------------------------------------------------------------- the aggregate

def test_the_aggregate_grows_by_the_visited_states_and_the_loader_reads_it(tmp_path):
    from n2n.data.dataset import GNMDataset
    from n2n.deploy.dagger_rollout import run_rollouts
    from n2n.ingest import gnm
    from n2n.sim.aggregate import append_states, start_aggregate

    src = make_gnm(tmp_path / "data", T=16, size=(36, 48))
    params = dict(context=5, image_size=[36, 48], cache_frames=False)
    source = GNMDataset(str(src), **params)
    start_aggregate(tmp_path / "agg", src, {"train": source.split_names("train"), "val": source.split_names("val")})
    before = len(GNMDataset(str(tmp_path / "agg"), **params).split("train"))
    assert before == len(source.split("train"))
    cfg = tiny_n2n_cfg(src)
    out = run_rollouts(tiny_job(cfg, tmp_path / "agg", episodes=(("frontal_approach", 2**24 + 3),), beta=0.5,
                                max_time=4.0))
    plans = -(-out.sim_steps // 5)   # one plan per frame period of the episode
    assert len(out.states) == plans == 8
    assert 0 < sum(s.learner_drove for s in out.states) < plans   # β = 0.5 mixes both
    append_states(tmp_path / "agg", out.states)
    agg = GNMDataset(str(tmp_path / "agg"), **params)
    train = agg.split("train")
    assert len(train) == before + plans                            # exactly one sample per visited state
    names = set(gnm.read_split(tmp_path / "agg", "train"))
    assert {s.name for s in out.states} <= names
    k = next(i for i in range(len(train)) if train.index.trajectories[train.index.windows[i, 0]].name.startswith("dagger"))
    sample = train[k]
    traj = train.index.trajectories[train.index.windows[k, 0]]
    assert len(traj) == 5 + 1 + 6 and sample["frame"] == 5 and sample["text"]   # n past, the state, n + 1 ahead
    assert sample["future_frames"].shape == (5, 3, 36, 48) and int(sample["goal_offset"]) == 6
    # appending the same states again adds nothing
    append_states(tmp_path / "agg", out.states)
    assert len(GNMDataset(str(tmp_path / "agg"), **params).split("train")) == before + plans


# ----------------------------------------------------------------------------- the stage

@pytest.mark.slow
def test_the_stage_runs_a_round_end_to_end_and_is_reused_by_hash(tmp_path, capsys):
    from n2n.hashing import damaged_artifacts
    from n2n.io import read_json_or_none
    from n2n.config.loader import Experiment
    from n2n.policies import load_policy, policy_for
    from n2n.runner.pipeline import RunOptions, run_experiment

    src = make_gnm(tmp_path / "data", T=16, size=(36, 48))
    cfg = tiny_n2n_cfg(src, "stages=[finetune,dagger,eval]", "finetune.epochs=1", "dagger.iterations=1",
                       "dagger.episodes=1", "dagger.scenarios=[frontal_approach]", "dagger.val_episodes=1",
                       "dagger.max_time=3", "dagger.max_steps=2", "dagger.batch_size=8", "dagger.workers=1")
    exp = Experiment(cfg, policy=policy_for(cfg))
    rec = run_experiment(exp, RunOptions(out=tmp_path / "out", run_name="a"))
    assert rec.status == "done", rec.error
    folder = (rec.folder / rec.stages["dagger"]).resolve()
    metrics = json.loads((folder / "metrics.json").read_text())
    assert [r["round"] for r in metrics["rounds"]] == [0, 1]
    assert metrics["rounds"][1]["states"] == 6 and metrics["rounds"][1]["optimizer_steps"] == 2
    assert metrics["aggregate"]["train"] == 4 + 6
    assert metrics["training"]["steps"] == 2 and metrics["training"]["samples"] == 16
    record = read_json_or_none(folder / "stage.json")
    assert any(k.startswith("aggregate/dagger_r01_") for k in record["artifacts"])
    assert load_policy(rec.folder).artifact.stage == "dagger"
    capsys.readouterr()
    again = run_experiment(exp, RunOptions(out=tmp_path / "out", run_name="b"))
    assert again.status == "done" and f"reusing {folder.name}" in capsys.readouterr().out
    jpg = next(folder.glob("aggregate/dagger_r01_*/0.jpg"))
    jpg.write_bytes(jpg.read_bytes()[:-10])
    assert damaged_artifacts(folder, record)


@pytest.mark.slow   # loads 45 configs
def test_the_dagger_sweep_matches_its_arms_and_leaves_the_dagger_budget_alone(tmp_path):
    """experiments/sweeps/dagger.yaml: every policy three ways over 3 seeds; the sweep's stage budget
    reaches the training stages, not the dagger stage (whose budget is per round); the β = 1 arm
    differs from DAgger in β alone (the same rounds, episodes and optimiser steps)."""
    from n2n.runner.sweep import load_sweep

    jobs = load_sweep(REPO / "experiments/sweeps/dagger.yaml", out=tmp_path).jobs
    assert len(jobs) == 5 * 3 * 3
    cfgs = {(j.variant, j.seed): j.load().cfg for j in jobs if j.variant.startswith(("gnm", "narrate2nav"))}
    dag, bc, plain = cfgs[("gnm_dagger", 0)], cfgs[("gnm_bc", 0)], cfgs[("gnm", 0)]
    assert dag["train"]["max_steps"] == plain["train"]["max_steps"] == 1280
    assert dag["dagger"]["max_steps"] == 100 and dag["dagger"]["patience"] == 2
    assert (bc["dagger"]["beta"], bc["dagger"]["beta_decay"]) == (1.0, 1.0)
    assert {k: v for k, v in bc["dagger"].items() if not k.startswith("beta")} == \
        {k: v for k, v in dag["dagger"].items() if not k.startswith("beta")}
    assert "dagger" in dag["stages"] and "dagger" not in plain["stages"]
    assert cfgs[("narrate2nav_dagger", 1)]["stages"] == ["teacher", "pretrain", "finetune", "dagger", "eval"]


@pytest.mark.slow   # a spawn pool starts torch twice
def test_rollouts_over_two_processes_equal_one(tmp_path):
    """How a round's episodes are split over processes changes nothing: each episode's β draws are
    its own stream, and the merged output keeps the episodes' order."""
    from n2n.deploy.dagger_rollout import rollouts

    cfg = tiny_n2n_cfg(None)
    eps = (("frontal_approach", 2**24 + 3), ("crowd", 2**24 + 4))
    one = rollouts(tiny_job(cfg, tmp_path / "a", episodes=eps, beta=0.5, max_time=2.0, mix_seed=3), workers=1)
    two = rollouts(tiny_job(cfg, tmp_path / "b", episodes=eps, beta=0.5, max_time=2.0, mix_seed=3), workers=2)
    assert [(e.scenario, e.seed) for e in two.episodes] == list(eps)
    assert [(s.name, s.learner_drove) for s in one.states] == [(s.name, s.learner_drove) for s in two.states]
    for a, b in zip(one.episodes, two.episodes):
        np.testing.assert_allclose(a.trajectory, b.trajectory, atol=1e-4)


def test_a_round_trains_the_stage_it_follows_under_the_dagger_budget_on_one_device():
    from n2n.runner.dagger import round_config

    cfg = tiny_n2n_cfg(None, "stages=[finetune,dagger,eval]", "dagger.max_steps=7", "dagger.lr=0.003",
                       "finetune.patience=3", "finetune.freeze_encoder=true", "trainer.devices=2")
    r = round_config(cfg, "finetune", "dagger")
    assert (r["finetune"]["max_steps"], r["finetune"]["lr"], r["finetune"]["patience"]) == (7, 0.003, None)
    assert r["finetune"]["freeze_encoder"] is True          # the stage's own options stay
    assert r["trainer"]["devices"] == 1 and cfg["trainer"]["devices"] == 2


def test_a_dagger_stage_after_a_stage_reading_a_derived_table_is_refused(tmp_path):
    """The aggregate holds frames and labels, not an upstream stage's derived tables: after
    pretraining (the Teacher's ctx table) the stage is a user error; after fine-tuning it is not."""
    from n2n.policies import get_policy
    from n2n.runner.dagger import _check
    from n2n.runner.eval_stage import build_dataset

    cfg = tiny_n2n_cfg(make_gnm(tmp_path / "data", T=16, size=(36, 48)))
    dataset, policy = build_dataset(cfg), get_policy("narrate2nav")
    _check(policy, "finetune", cfg, None, dataset)
    with pytest.raises(UserError, match="pretrain trains on tables derived from an upstream stage"):
        _check(policy, "pretrain", cfg, None, dataset)


# ----------------------------------------------------------------------------- the scripted drift

DRIFT_YAW = 0.6   # rad: the deployed robot starts this far off the route's heading, either side


def _drift_episode(offset: dict):
    """A scripted scenario: a straight 10 m route across an empty plaza. The demonstrations start on
    it facing along it (``offset["yaw"] = 0``), the deployed robot DRIFT_YAW off to one side (the
    side from the simulator seed's parity)."""
    from n2n.sim.crowd import Crowd
    from n2n.sim.world import Appearance, Episode, RobotState, Scene

    def make(scenario, seed, *, max_time=None, params=None):
        yaw = offset["yaw"] * (1.0 if seed % 2 else -1.0)
        route = np.stack([np.linspace(0.0, 10.0, 11), np.zeros(11)], axis=1)
        scene = Scene(scenario=scenario, seed=int(seed), walls=np.zeros((0, 4)), goal=route[-1].copy(), route=route,
                      max_time=25.0 if max_time is None else float(max_time), cruise_speed=1.0,
                      place="an open plaza", corridor_width=None)
        nobody = np.zeros((0, 3), np.uint8)
        return Episode(scene=scene, robot=RobotState(0.0, 0.0, yaw, v=0.5), crowd=Crowd([]),
                       appearance=Appearance(nobody, nobody, nobody, np.zeros(0)))
    return make


@pytest.mark.slow
def test_a_dagger_round_recovers_where_behaviour_cloning_provably_drifts(tmp_path, monkeypatch):
    """Behaviour cloning on demonstrations that never leave the route cannot learn to return to it:
    every demonstrated state has the goal dead ahead, so nothing in the data says which way to
    turn (the goal's lateral input never varies, and its weights never move from their random
    start). Started 0.6 rad off the route, the cloned policy fails on both sides; DAgger's rounds,
    whose expert labels the states the learner visits, bring it to the goal on both. (The
    goal is never masked here: with it masked a state says nothing of which side it is on.)"""
    import pickle

    import n2n.deploy.closed_loop as closed_loop
    import n2n.sim.scenarios as scenarios
    from n2n.config.loader import Experiment
    from n2n.deploy.closed_loop import ExpertDriver, LoopParams, NavigatorDriver, camera_for, run_episode
    from n2n.deploy.navigator import Navigator
    from n2n.policies import policy_for
    from n2n.runner.pipeline import RunOptions, run_experiment
    from n2n.sim.synth import synthesize

    offset = {"yaw": 0.0}
    make = _drift_episode(offset)
    monkeypatch.setattr(scenarios, "make_episode", make)
    monkeypatch.setattr(closed_loop, "make_episode", make)
    data = tmp_path / "data"
    synthesize(data, episodes_per_scenario=4, image_size=(36, 48), workers=1, progress=False,
               scenarios=["frontal_approach"])
    for traj in data.glob("frontal_approach_*"):   # the premise: not one demonstrated state off the route
        poses = pickle.loads((traj / "traj_data.pkl").read_bytes())
        assert not np.abs(poses["yaw"]).any() and not np.abs(poses["position"][:, 1]).any()

    offset["yaw"] = DRIFT_YAW
    assert all(run_episode(ExpertDriver(), "frontal_approach", s).success for s in (0, 1))   # the expert recovers
    cfg = tiny_n2n_cfg(data, "stages=[finetune,dagger,eval]", "finetune.epochs=30", "model.goal_mask_prob=0.0",
                       "dagger.scenarios=[frontal_approach]", "dagger.iterations=2", "dagger.episodes=4",
                       "dagger.val_episodes=2", "dagger.max_steps=300", "dagger.lr=1e-3", "dagger.workers=1")
    rec = run_experiment(Experiment(cfg, policy=policy_for(cfg)), RunOptions(out=tmp_path / "out", run_name="drift"))
    assert rec.status == "done", rec.error

    def outcomes(stage: str) -> list[tuple[bool, str | None]]:
        nav = Navigator.from_checkpoint((rec.folder / rec.stages[stage]).resolve())
        out = []
        for seed in (10**6, 10**6 + 1):   # one start on each side
            nav.reset()
            driver = NavigatorDriver(nav, camera_for(nav, nav.cfg), stage, LoopParams(capture_m=0.0))
            r = run_episode(driver, "frontal_approach", seed)
            out.append((r.success, r.failure))
        return out

    assert not any(success for success, _ in outcomes("finetune"))
    assert outcomes("dagger") == [(True, None)] * 2
    metrics = json.loads(((rec.folder / rec.stages["dagger"]).resolve() / "metrics.json").read_text())
    assert metrics["best_round"] >= 1 and metrics["rounds"][0]["val"]["success"] == 0.0
    assert all(r["learner_states"] > 0 for r in metrics["rounds"][1:])
