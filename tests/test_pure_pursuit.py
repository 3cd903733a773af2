"""Pure Pursuit geometry: straight line, arc, a target behind, clipping, lookahead."""
import math

import numpy as np
import pytest

from n2n.deploy import PurePursuit, PurePursuitParams

DT = 0.5


def line(speed=1.0, n=5, y=0.0):
    return np.array([[speed * DT * (k + 1), y] for k in range(n)])


def arc(radius, speed, n=5, left=True):
    """Waypoints on a circle through the origin, tangent to x, at `speed` m/s."""
    s = speed * DT * np.arange(1, n + 1)
    th = s / radius
    sign = 1.0 if left else -1.0
    return np.stack([radius * np.sin(th), sign * radius * (1 - np.cos(th))], axis=1)


def test_straight_line_drives_straight_at_the_path_speed():
    pp = PurePursuit()
    v, w = pp(line(1.0))
    assert w == pytest.approx(0.0, abs=1e-9)
    assert v == pytest.approx(1.0)


@pytest.mark.parametrize("radius,left", [(3.0, True), (2.0, False), (6.0, True)])
def test_arc_turn_rate_is_curvature_times_speed(radius, left):
    pp = PurePursuit()
    v, w = pp(arc(radius, 0.8, left=left), speed=0.8)
    assert v == pytest.approx(0.8, rel=3e-3)   # chords are a hair shorter than the arc
    assert w == pytest.approx((1 if left else -1) * v / radius, rel=0.02)
    c = pp.command(arc(radius, 0.8, left=left), speed=0.8)
    assert c.curvature == pytest.approx(2 * c.target[1] / (c.target @ c.target))


@pytest.mark.parametrize("y,sign", [(0.3, 1), (-0.3, -1), (0.0, 1)])
def test_a_point_behind_turns_in_place_towards_it(y, sign):
    pp = PurePursuit()
    wps = np.array([[-0.3, y], [-0.6, y], [-0.9, y], [-1.2, y], [-1.5, y]])
    v, w = pp(wps)
    assert v <= 0.1
    assert w == pytest.approx(sign * 1.5)


def test_commands_are_clipped_to_the_robot_limits():
    pp = PurePursuit()
    v, w = pp(line(5.0))                         # 5 m/s path
    assert v == pytest.approx(1.6) and w == 0.0
    v, w = pp(arc(0.6, 1.2, n=3))                # tight turn: w saturates, v slows to stay on the arc
    assert abs(w) <= 1.5 + 1e-9 and 0.0 <= v <= 1.6
    assert w == pytest.approx(1.5) and v == pytest.approx(1.5 * 0.6, rel=0.03)
    v, w = pp(np.zeros((5, 2)))                  # "stay"
    assert (v, w) == (0.0, 0.0)


def test_lookahead_has_a_floor_and_grows_with_speed():
    p = PurePursuitParams()
    pp = PurePursuit(p)
    assert pp.lookahead(0.0) == pytest.approx(0.2)
    assert pp.lookahead(1.5) == pytest.approx(p.k_lookahead * 1.5)
    assert pp.lookahead(1.5) > pp.lookahead(1.0) > 0.2
    c = pp.command(line(1.0), speed=1.5)
    assert np.linalg.norm(c.target) == pytest.approx(c.lookahead)


def test_replanned_frame_uses_origin_and_elapsed_time():
    """Waypoints re-expressed after the robot drove 0.6 m: the driven part is skipped and the
    speed comes from the segment being driven."""
    pp = PurePursuit()
    wps = np.array([[0.5, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]])   # speeds 1, 1, 2, 2, 2
    shifted = wps - [0.6, 0.0]
    c = pp.command(shifted, speed=1.0, elapsed=0.6, origin=np.array([-0.6, 0.0]))
    assert c.v == pytest.approx(1.0) and c.target[0] > 0
    c = pp.command(shifted, speed=1.0, elapsed=1.1, origin=np.array([-0.6, 0.0]))
    assert c.v == pytest.approx(1.6)   # 2 m/s, clipped
    assert math.isclose(c.w, 0.0, abs_tol=1e-12)


@pytest.mark.parametrize("radius", [2.0, 4.0])
def test_arc_from_a_standstill_follows_the_heading(radius):
    """At v = 0 the lookahead is its 0.2 m floor; the path must leave along the robot's heading."""
    c = PurePursuit().command(arc(radius, 0.8), speed=0.0)
    assert c.curvature == pytest.approx(1 / radius, rel=0.15)
