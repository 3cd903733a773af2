"""The embedded simulator: scenarios, crowd, unicycle, expert, camera."""
from __future__ import annotations

import numpy as np
import pytest

from n2n.sim.camera import CameraModel, render_view
from n2n.sim.crowd import INTENTIONS, Crowd, PedestrianSpec
from n2n.sim.expert import expert_action
from n2n.sim.scenarios import make_episode
from n2n.sim.world import DT, SCENARIOS, V_MAX, W_MAX, Appearance
from n2n.sim.geometry import point_segment_distance, to_robot_frame
from n2n.sim.recording import record_episode

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def runs():
    """20 full expert episodes (4 per scenario), recorded at 2 Hz without a camera."""
    out = {}
    for sc in SCENARIOS:
        for seed in SEEDS:
            ep = make_episode(sc, seed)
            rec, _ = record_episode(ep)
            out[(sc, seed)] = (ep, rec)
    return out


def _segments_cross(p: np.ndarray, q: np.ndarray) -> bool:
    """Does polyline p (N, 2) cross polyline q (M, 2)?"""
    a, b = p[:-1, None], p[1:, None]
    c, d = q[None, :-1], q[None, 1:]

    def orient(u, v, w):
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))

    return bool(((orient(a, b, c) != orient(a, b, d)) & (orient(c, d, a) != orient(c, d, b))).any())


# ----------------------------------------------------------------- world basics
def test_scenarios_are_seeded_and_deterministic():
    for sc in SCENARIOS:
        a, b, c = make_episode(sc, 5), make_episode(sc, 5), make_episode(sc, 6)
        for _ in range(15):
            a.step(*expert_action(a))
            b.step(*expert_action(b))
        assert np.array_equal(a.robot.pose, b.robot.pose)
        assert np.array_equal(a.crowd.pos, b.crowd.pos)
        assert np.array_equal(a.walls, b.walls)
        assert not np.allclose(a.goal, c.goal)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_episode("mall", 0)


def test_episode_api_shapes():
    ep = make_episode("crowd", 1)
    peds = ep.pedestrians
    n = len(peds)
    assert n >= 5 and peds.positions.shape == (n, 2) and peds.velocities.shape == (n, 2)
    assert peds.radii.shape == (n,) and peds.groups.shape == (n,) and peds.active.dtype == bool
    assert set(peds.intentions) <= set(INTENTIONS)
    assert {"crossing", "approaching", "standing"} <= set(peds.intentions)
    assert (peds.groups >= 0).sum() >= 2            # at least one group
    ep.step(1.0, 0.0)
    assert ep.time == pytest.approx(DT) and ep.steps == 1
    assert np.isfinite(ep.min_clearance()) and not ep.done


def test_unicycle_limits_and_exact_arc():
    ep = make_episode("frontal_approach", 0)
    x, y, yaw = ep.robot.x, ep.robot.y, ep.robot.yaw
    ep.step(5.0, 9.0)
    assert ep.robot.v == V_MAX and ep.robot.w == W_MAX
    r = V_MAX / W_MAX
    assert ep.robot.x == pytest.approx(x + r * (np.sin(yaw + W_MAX * DT) - np.sin(yaw)))
    assert ep.robot.y == pytest.approx(y - r * (np.cos(yaw + W_MAX * DT) - np.cos(yaw)))
    ep.step(-1.0, -9.0)
    assert ep.robot.v == 0.0 and ep.robot.w == -W_MAX


def test_people_yield_to_a_robot_that_drives_at_them():
    spec = [PedestrianSpec(route=[[6.0, 0.0], [-20.0, 0.0]], speed=1.2, intention="approaching")]
    alone, met = Crowd(spec), Crowd([PedestrianSpec(route=[[6.0, 0.0], [-20.0, 0.0]], speed=1.2,
                                                    intention="approaching")])
    robot = np.array([0.0, 0.0])
    dev = 0.0
    for k in range(40):
        alone.step(DT, (k + 1) * DT, np.zeros((0, 4)), np.array([500.0, 0.0]), np.zeros(2), 0.3)
        met.step(DT, (k + 1) * DT, np.zeros((0, 4)), robot, np.array([1.0, 0.0]), 0.3)
        robot = robot + np.array([1.0, 0.0]) * DT
        dev = max(dev, abs(met.pos[0, 1] - alone.pos[0, 1]))
    assert abs(alone.pos[0, 1]) < 1e-9 and dev > 0.3
    # a blind robot driving straight at oncoming people forces some of them to yield
    forced = []
    for seed in range(6):
        ep = make_episode("frontal_approach", seed)
        while not ep.done and ep.time < 25:
            ep.step(1.5, 0.0)
        forced.append(ep.forced_yields)
    assert sum(f > 0 for f in forced) >= 2, forced


# ------------------------------------------------------------------------ expert
def test_expert_succeeds_safely(runs):
    ok = [rec.reached_goal and rec.min_clearance >= 0.3 and ep.min_wall_clearance_seen >= 0.0
          for ep, rec in runs.values()]
    assert np.mean(ok) >= 0.9, {k: (r.reached_goal, round(r.min_clearance, 2)) for k, (_, r) in runs.items()}
    # and a social one: people rarely have to step out of its way
    assert np.mean([rec.forced_yields > 0 for _, rec in runs.values()]) <= 0.2


def test_expert_respects_unicycle_limits(runs):
    for _, rec in runs.values():
        assert (rec.v >= 0).all() and (rec.v <= V_MAX + 1e-12).all()
        assert (np.abs(rec.w) <= W_MAX + 1e-12).all()
        assert 11 <= rec.num_frames and 30 <= rec.num_frames <= 90


def test_human_following_keeps_a_person_ahead(runs):
    fractions = []
    for seed in SEEDS:
        _, rec = runs[("human_following", seed)]
        moving = [t for t in range(rec.num_frames) if rec.mode[t] != "arrived"]
        ahead = 0
        for t in moving:
            p = rec.ped_pos[t]
            p = p[~np.isnan(p[:, 0])]
            rel = to_robot_frame(p, rec.poses[t])
            ahead += bool(((rel[:, 0] > 0) & (rel[:, 0] < 5) & (np.abs(rel[:, 1]) < 1.5)).any())
        fractions.append(ahead / len(moving))
        assert "follow" in rec.mode
    assert np.mean(fractions) >= 0.7 and min(fractions) >= 0.5, fractions


def test_intersection_someone_crosses_the_robots_path(runs):
    for seed in SEEDS:
        _, rec = runs[("intersection", seed)]
        crossed = False
        for i in range(rec.ped_pos.shape[1]):
            path = rec.ped_pos[:, i]
            path = path[~np.isnan(path[:, 0])]
            if len(path) >= 2 and _segments_cross(path, rec.position):
                crossed = True
        assert crossed, seed


def test_frontal_approach_someone_walks_toward_the_robot(runs):
    for seed in SEEDS:
        _, rec = runs[("frontal_approach", seed)]
        found = False
        for t in range(rec.num_frames):
            ok = ~np.isnan(rec.ped_pos[t, :, 0])
            rel = to_robot_frame(rec.ped_pos[t, ok], rec.poses[t])
            c, s = np.cos(rec.yaw[t]), np.sin(rec.yaw[t])
            v = rec.ped_vel[t, ok]
            vx = c * v[:, 0] + s * v[:, 1]
            found |= bool(((rel[:, 0] > 0.5) & (rel[:, 0] < 8) & (np.abs(rel[:, 1]) < 1.5)
                           & (vx < -0.5)).any())
        assert found, seed


def test_narrow_passageway_robot_goes_through_a_gap(runs):
    waited = []
    for seed in SEEDS:
        ep, rec = runs[("narrow_passageway", seed)]
        (neck,) = ep.scene.bottlenecks
        # the walls really leave a gap narrower than 2 m around the neck's centre
        across = np.array([-neck.axis[1], neck.axis[0]])
        probe = neck.center + np.linspace(-3, 3, 601)[:, None] * across
        free = point_segment_distance(probe, ep.walls)[0].min(1) > 0.02
        centre = 300
        lo = centre - np.argmin(free[:centre][::-1]) if not free[:centre].all() else 0
        hi = centre + np.argmin(free[centre:])
        width = (hi - lo) * 0.01
        assert 0.8 < width < 2.0, width
        gap = np.stack([neck.center - across * neck.half_width, neck.center + across * neck.half_width])
        assert _segments_cross(rec.position, gap), seed
        waited.append("wait_bottleneck" in rec.mode)
    assert any(waited)     # someone came through the other way and the robot let them


# ------------------------------------------------------------------------ camera
def test_projection_of_known_points():
    cam = CameraModel(height=72, width=96, fx=48.0, fy=48.0, cx=48.0, cy=36.0, height_m=0.5,
                      pitch_rad=0.0)
    uv, ok = cam.project(np.array([[2.0, 0.0], [2.0, 1.0], [4.0, -2.0]]))
    assert ok.all()
    np.testing.assert_allclose(uv, [[48, 36 + 48 * 0.25], [24, 48], [72, 42]])
    _, ok = cam.project(np.array([[-1.0, 0.0]]))
    assert not ok[0]
    # pitched camera: a point on the optical axis lands on the principal point
    cam = CameraModel.default((72, 96), pitch_rad=0.2)
    d = 3.0
    axis_pt = np.array([[d * np.cos(0.2), 0.0, cam.height_m - d * np.sin(0.2)]])
    np.testing.assert_allclose(cam.project(axis_pt)[0], [[cam.cx, cam.cy]], atol=1e-9)


def _one_person(pos: np.ndarray) -> tuple:
    app = Appearance(shirt=np.array([[250, 0, 0]], np.uint8), trousers=np.array([[0, 0, 250]], np.uint8),
                     skin=np.array([[0, 250, 0]], np.uint8), height=np.array([1.7]))
    return np.array([pos], float), np.array([0.25]), np.array([True]), app


def test_render_agrees_with_projection():
    cam = CameraModel.default((72, 96))
    pose = np.array([1.0, 2.0, 0.7])
    target = np.array([4.0, 1.0])            # robot frame
    from n2n.sim.geometry import to_world_frame
    pos, rad, act, app = _one_person(to_world_frame(target, pose))
    img = render_view(cam, pose, np.zeros((0, 4)), pos, rad, act, app, "outdoor")
    empty = render_view(cam, pose, np.zeros((0, 4)), pos, rad, ~act, app, "outdoor")
    assert img.dtype == np.uint8 and img.shape == (72, 96, 3)
    # the front of the shirt (1.1 m up) is where the projection says, and is reddish
    front = target - 0.25 * target / np.linalg.norm(target)
    (u, v), = cam.project(np.array([[front[0], front[1], 1.1]]))[0]
    px = img[int(v), int(u)].astype(int)
    assert px[0] > 120 and px[0] > px[1] + 60 and px[0] > px[2] + 60, px
    changed = np.flatnonzero((img != empty).any(axis=(0, 2)))
    (uc, _), = cam.project(target[None])[0]
    assert changed.min() <= uc <= changed.max() + 1 and changed.max() - changed.min() < 20


def test_walls_occlude_people():
    cam = CameraModel.default((48, 64))
    pose = np.array([0.0, 0.0, 0.0])
    wall = np.array([[3.0, -5.0, 3.0, 5.0]])
    pos, rad, act, app = _one_person(np.array([6.0, 0.0]))
    hidden = render_view(cam, pose, wall, pos, rad, act, app, "indoor")
    none = render_view(cam, pose, wall, pos, rad, ~act, app, "indoor")
    assert np.array_equal(hidden, none)
    open_view = render_view(cam, pose, np.zeros((0, 4)), pos, rad, act, app, "indoor")
    assert not np.array_equal(open_view, none)


def test_episode_render_and_camera_dict():
    cam = CameraModel.default((24, 32))
    ep = make_episode("narrow_passageway", 0)
    img = ep.render(cam)
    assert img.shape == (24, 32, 3) and img.dtype == np.uint8 and img.std() > 5
    again = CameraModel.from_dict(cam.to_dict(), cam.image_size)
    assert again == cam
    with pytest.raises(ValueError):
        CameraModel.default((2, 2))
