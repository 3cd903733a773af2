"""A socially aware expert: a DWA-style planner over a fan of (v, w) arcs.

Each candidate command is rolled out for a few seconds (with the expert's own acceleration
limits) and scored by progress towards a carrot on the reference route, predicted clearance to
people (constant-velocity prediction, a larger margin in front of walking people), clearance to
walls, a keep-right preference for oncoming people, and smoothness. Two rules sit on top: follow
a person walking ahead in the robot's lane (match their speed about 1.6 m behind, pass when they
slow right down), and wait at the side in front of a bottleneck while someone comes through.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n2n.sim.geometry import (point_on_polyline, point_segment_distance, point_segment_gap,
                                   to_robot_frame)
from n2n.sim.world import DT, V_MAX, W_MAX, Episode

_V_SET = np.array([0.0, 0.2, 0.45, 0.7, 0.95, 1.2, 1.6])
_W_SET = np.array([-1.5, -0.8, -0.4, -0.18, -0.06, 0.0, 0.06, 0.18, 0.4, 0.8, 1.5])


@dataclass(frozen=True)
class ExpertParams:
    horizon: float = 3.0          # s of rollout
    dt: float = 0.3               # s between rollout points
    accel: float = 1.0            # m/s^2 the expert allows itself (smooth waypoints)
    decel: float = 2.0
    w_accel: float = 3.0          # rad/s^2
    lookahead: float = 4.0        # m along the route to the carrot
    ped_hard: float = 0.4         # m predicted gap below which a candidate counts as colliding
    wall_hard: float = 0.08
    front_margin: float = 0.5     # m extra room in front of a walking person
    follow_gap: float = 1.6       # m centre to centre behind a leader
    pass_speed: float = 0.5       # m/s: a leader slower than this gets passed
    w_goal: float = 1.0
    w_heading: float = 0.3
    w_path: float = 0.35
    w_speed: float = 0.6
    w_smooth: float = 0.15
    w_turn: float = 0.1
    w_ped: float = 2.0
    w_wall: float = 1.0
    w_keep_right: float = 1.5


@dataclass(frozen=True)
class ExpertDecision:
    """The chosen command plus why (used by the narrator and for debugging)."""

    v: float
    w: float
    mode: str                 # "cruise", "follow", "wait_bottleneck"
    v_cap: float
    leader: int | None        # index of the person being followed


def _rollout(x: float, y: float, yaw: float, v0: float, w0: float, vc: np.ndarray,
             wc: np.ndarray, p: ExpertParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions (C, N, 2), yaws and speeds (C, N) of candidates ramping from (v0, w0) to
    (vc, wc), and the rollout times (N,)."""
    n = int(round(p.horizon / p.dt))
    t = (np.arange(n) + 1) * p.dt
    dv = vc[:, None] - v0
    v = v0 + np.minimum(np.maximum(dv, -p.decel * t), p.accel * t)
    w = w0 + np.minimum(np.maximum(wc[:, None] - w0, -p.w_accel * t), p.w_accel * t)
    yaw_t = yaw + np.cumsum(w * p.dt, axis=1)
    mid = yaw_t - 0.5 * w * p.dt
    px = x + np.cumsum(v * np.cos(mid) * p.dt, axis=1)
    py = y + np.cumsum(v * np.sin(mid) * p.dt, axis=1)
    return np.stack([px, py], axis=-1), yaw_t, v, t


def _collision_cost(gap: np.ndarray, hard: np.ndarray | float, speed: np.ndarray | None,
                    cruise: float) -> np.ndarray:
    """Penalty for candidates whose predicted gap (C, N, K) to any of K obstacles falls below
    `hard` (scalar or (K,)): earlier and deeper is worse. For people, a collision the robot
    meets standing still costs much less than one it drives into (people see a stopped robot
    and walk around it; the constant-velocity prediction ignores that)."""
    n_t = gap.shape[1]
    short = hard - gap
    hit = (short > 0).any(2)
    any_hit = hit.any(1)
    first = np.where(any_hit, hit.argmax(1), n_t)
    depth = np.maximum(short, 0.0).max(axis=(1, 2))
    pen = 60.0 + 140.0 * (1.0 - first / n_t) + 200.0 * depth
    if speed is not None:
        v_hit = speed[np.arange(len(first)), np.minimum(first, n_t - 1)]
        pen *= (0.15 + v_hit) / (0.15 + cruise)
    return np.where(any_hit, pen, 0.0)


def _hard_limit(gap_now: np.ndarray, hard: float) -> np.ndarray:
    """Already closer than `hard`? Then the limit is: no closer than now."""
    return np.minimum(hard, gap_now - 0.03)


def _clear_carrot(ep: Episode, pos: np.ndarray, s0: float, lookahead: float) -> np.ndarray:
    """The farthest point up to `lookahead` along the route that the robot can see in a
    straight line (so a corner or a doorway does not pull it into a wall)."""
    scene = ep.scene
    best = point_on_polyline(scene.route, ep.route_cum, s0 + 0.6)
    if not len(scene.walls):
        return point_on_polyline(scene.route, ep.route_cum, s0 + lookahead)
    for la in (lookahead, 0.75 * lookahead, 0.5 * lookahead, 0.3 * lookahead):
        c = point_on_polyline(scene.route, ep.route_cum, s0 + la)
        line = pos + np.linspace(0.0, 1.0, 8)[:, None] * (c - pos)
        d = point_segment_gap(line, scene.walls)
        if d.min() > 0.8 * ep.robot.radius:
            return c
    return best


def _standing_groups(ep: Episode, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """People standing together are one obstacle (never cut through a conversation):
    centres (G, 2) and radii (G,)."""
    c = ep.crowd
    centres, radii = [], []
    for g in c.group_ids:
        m = act[c.group[act] == g]
        if len(m) < 2 or (np.linalg.norm(c.vel[m], axis=1) > 0.3).any():
            continue
        centre = c.pos[m].mean(0)
        centres.append(centre)
        radii.append(float((np.linalg.norm(c.pos[m] - centre, axis=1) + c.radius[m]).max()))
    return np.array(centres).reshape(-1, 2), np.array(radii)


def _detour(pos: np.ndarray, carrot: np.ndarray, centres: np.ndarray, radii: np.ndarray,
            clearance: float) -> np.ndarray:
    """If a standing group blocks the straight line to the carrot, aim beside it instead (on
    the side the line already passes), so the planner does not stall in front of the group."""
    d = carrot - pos
    length = float(np.hypot(d[0], d[1]))
    if length < 1e-6 or not len(centres):
        return carrot
    u = d / length
    rel = centres - pos
    along = rel @ u
    lateral = rel[:, 0] * -u[1] + rel[:, 1] * u[0]          # > 0: group left of the line
    need = radii + clearance
    blocking = (along > 0) & (along < length + need) & (np.abs(lateral) < need)
    if not blocking.any():
        return carrot
    k = int(np.flatnonzero(blocking)[np.argmin(along[blocking])])
    side = -1.0 if lateral[k] >= 0 else 1.0                  # pass on the far side of its centre
    normal = np.array([-u[1], u[0]])
    return centres[k] + side * normal * (need[k] + 0.3)


def _leader(ep: Episode, pose: np.ndarray) -> int | None:
    c = ep.crowd
    act = np.flatnonzero(c.active)
    if not len(act):
        return None
    rel = to_robot_frame(c.pos[act], pose)
    heading = np.array([np.cos(pose[2]), np.sin(pose[2])])
    along = c.vel[act] @ heading
    speed = np.linalg.norm(c.vel[act], axis=1)
    lane = (rel[:, 0] > 0.3) & (rel[:, 0] < 6.0) & (np.abs(rel[:, 1]) < 0.9)
    cand = np.flatnonzero(lane & (along > 0.7 * speed) & (speed > 0.2))   # walking our way
    if not len(cand):
        return None
    return int(act[cand[np.argmin(rel[cand, 0])]])


def _bottleneck_wait(ep: Episode, pos: np.ndarray, cruise: float) -> np.ndarray | None:
    """The wait point if someone is coming through a bottleneck the robot is about to enter."""
    c = ep.crowd
    act = c.active
    for neck in ep.scene.bottlenecks:
        a_r = float((pos - neck.center) @ neck.axis)
        if not (-(neck.half_length + 8.0) < a_r < -(neck.half_length + 0.2)):
            continue
        a_p = (c.pos - neck.center) @ neck.axis
        v_p = c.vel @ neck.axis
        coming = act & (v_p < -0.2) & (a_p > a_r + 0.5) & (a_p < neck.half_length + 6.0)
        if not coming.any():
            continue
        # someone already in or out of the neck on our side: let them pass first
        if (a_p[coming] < neck.half_length + 0.3).any():
            return neck.wait_point
        # otherwise go only if the robot clears the neck well before they reach it
        t_robot = (neck.half_length - a_r + 0.6) / max(cruise, 0.3)
        t_ped = (a_p[coming] - neck.half_length) / np.maximum(-v_p[coming], 0.2)
        if (t_ped < t_robot + 1.5).any():
            return neck.wait_point
    return None


def expert_decision(ep: Episode, params: ExpertParams | None = None) -> ExpertDecision:
    """The expert's command for the current state of `ep`, with its mode and leader."""
    p = params or ExpertParams()
    r = ep.robot
    pose = r.pose
    scene = ep.scene
    cruise = scene.cruise_speed
    dist_goal = ep.distance_to_goal()
    carrot = _clear_carrot(ep, r.position, ep.route_progress, p.lookahead)
    groups = _standing_groups(ep, np.flatnonzero(ep.crowd.active))
    carrot = _detour(r.position, carrot, *groups, r.radius + p.ped_hard + 0.3)
    v_cap = min(cruise, max(0.35, 0.9 * dist_goal))
    w_path = p.w_path
    mode, lead = "cruise", _leader(ep, pose)
    if lead is not None:
        speed = float(np.linalg.norm(ep.crowd.vel[lead]))
        gap = float(np.linalg.norm(ep.crowd.pos[lead] - r.position))
        if speed >= p.pass_speed:
            mode = "follow"
            v_cap = min(max(speed + 0.8 * (gap - p.follow_gap), 0.0), v_cap)
            w_path = 3.0 * p.w_path
        else:
            lead = None
    wait = _bottleneck_wait(ep, r.position, cruise)
    if wait is not None:
        mode = "wait_bottleneck"
        carrot = wait
        d_wait = float(np.linalg.norm(wait - r.position))
        v_cap = min(v_cap, 0.0 if d_wait < 0.25 else max(0.15, 0.8 * d_wait))
        w_path = 0.0

    vs = np.unique(np.concatenate([_V_SET[_V_SET <= v_cap + 1e-9], [v_cap]]))
    vc, wc = np.meshgrid(vs, _W_SET, indexing="ij")
    vc, wc = vc.ravel(), wc.ravel()
    pts, yaws, vel, t = _rollout(r.x, r.y, r.yaw, r.v, r.w, vc, wc, p)
    n_t = len(t)
    end = pts[:, -1]
    reach = V_MAX * p.horizon + 1.0     # nothing farther can matter within the horizon

    to_c = carrot - end
    d_carrot = np.hypot(to_c[:, 0], to_c[:, 1])
    cost = p.w_goal * d_carrot
    head_err = np.abs((np.arctan2(to_c[:, 1], to_c[:, 0]) - yaws[:, -1] + np.pi) % (2 * np.pi) - np.pi)
    cost += p.w_heading * np.where(d_carrot > 0.5, head_err, 0.0)
    if w_path > 0:
        segs = np.concatenate([scene.route[:-1], scene.route[1:]], axis=1)
        dpath = point_segment_gap(pts[:, 2::3], segs)
        cost += w_path * dpath.min(-1).mean(-1)
    cost += p.w_speed * np.abs(vc - v_cap) + p.w_smooth * np.abs(wc - r.w) + p.w_turn * np.abs(wc)

    # people: constant-velocity prediction (x and y kept apart: faster than a length-2 axis)
    c = ep.crowd
    rel_all = c.pos - r.position
    sp_all = np.hypot(c.vel[:, 0], c.vel[:, 1])
    # only people who could come within a couple of metres during the horizon
    near = np.hypot(rel_all[:, 0], rel_all[:, 1]) < (v_cap + sp_all) * p.horizon + 2.5
    act = np.flatnonzero(c.active & near)
    rx, ry = pts[..., 0], pts[..., 1]                                         # (C, N)
    if len(act):
        pv = c.vel[act]
        centres, radii = groups
        if len(centres):
            gx = rx[..., None] - centres[:, 0]
            gy = ry[..., None] - centres[:, 1]
            gg = np.sqrt(gx * gx + gy * gy) - radii - r.radius                # (C, N, G)
            g_now = np.hypot(*(centres - r.position).T) - radii - r.radius
            cost += _collision_cost(gg, _hard_limit(g_now, p.ped_hard), vel, cruise)
            cost += p.w_ped * np.exp(-np.maximum(gg, 0) / 0.5).max(axis=1).sum(-1)
        ppx = c.pos[act, 0] + t[:, None] * pv[:, 0]                           # (N, P)
        ppy = c.pos[act, 1] + t[:, None] * pv[:, 1]
        dxp = rx[..., None] - ppx                                             # (C, N, P)
        dyp = ry[..., None] - ppy
        dist = np.sqrt(dxp * dxp + dyp * dyp)
        gap = dist - c.radius[act] - r.radius
        speed = sp_all[act]
        vx, vy = pv[:, 0] / np.maximum(speed, 1e-9), pv[:, 1] / np.maximum(speed, 1e-9)
        cos_front = (dxp * vx + dyp * vy) / np.maximum(dist, 1e-9)
        walking = p.front_margin * np.minimum(speed / 0.8, 1.0) * (act != (-1 if lead is None else lead))
        g = gap - walking * np.minimum(np.maximum(cos_front, 0.0), 1.0)
        d_now = r.position - c.pos[act]
        n_now = np.hypot(d_now[:, 0], d_now[:, 1])
        front_now = np.minimum(np.maximum((d_now[:, 0] * vx + d_now[:, 1] * vy)
                                          / np.maximum(n_now, 1e-9), 0.0), 1.0)
        g_now = n_now - c.radius[act] - r.radius - walking * front_now
        cost += _collision_cost(g, _hard_limit(g_now, p.ped_hard), vel, cruise)
        decay = 1.0 - 0.5 * t / t[-1]
        cost += p.w_ped * (np.exp(-np.maximum(g, 0) / 0.5) * decay[None, :, None]).max(axis=1).sum(-1)
        # keep right: an oncoming person should end up on the robot's left
        heading = np.array([np.cos(r.yaw), np.sin(r.yaw)])
        rel0 = to_robot_frame(c.pos[act], pose)
        oncoming = ((pv @ heading) < -0.4) & (rel0[:, 0] > 0) & (rel0[:, 0] < 8) \
            & (np.abs(rel0[:, 1]) < 2.0)
        if oncoming.any():
            do = dist[:, :, oncoming]
            k = np.argmin(do, axis=1)                                         # (C, Po)
            ci = np.arange(len(vc))[:, None]
            oi = np.arange(oncoming.sum())[None]
            ddx = dxp[:, :, oncoming][ci, k, oi]                              # robot - person
            ddy = dyp[:, :, oncoming][ci, k, oi]
            yaw_k = yaws[ci, k]
            side = -np.cos(yaw_k) * ddy + np.sin(yaw_k) * ddx                 # > 0: person on the left
            cost += p.w_keep_right * ((side < 0.2) * np.exp(-do.min(1) / 1.5)).sum(-1)

    # walls
    if len(scene.walls):
        near_w = scene.walls[point_segment_gap(r.position, scene.walls) < reach]
        if len(near_w):
            dw = point_segment_gap(pts, near_w)
            gw = dw.min(-1) - r.radius                                        # (C, N)
            hard = _hard_limit(np.array([ep.wall_clearance()]), p.wall_hard)
            cost += _collision_cost(gw[..., None], hard, None, cruise)
            cost += p.w_wall * np.exp(-np.maximum(gw, 0) / 0.15).max(axis=1)

    k = int(np.argmin(cost))
    # the command for this step: the first DT of the ramp to the chosen candidate
    v = r.v + min(max(float(vc[k]) - r.v, -p.decel * DT), p.accel * DT)
    w = r.w + min(max(float(wc[k]) - r.w, -p.w_accel * DT), p.w_accel * DT)
    v, w = min(max(v, 0.0), V_MAX), min(max(w, -W_MAX), W_MAX)
    return ExpertDecision(v=v, w=w, mode=mode, v_cap=float(v_cap), leader=lead)


def expert_action(ep: Episode, params: ExpertParams | None = None) -> tuple[float, float]:
    """The expert's (v, w) for the current state of `ep` (within the robot's limits)."""
    d = expert_decision(ep, params)
    return d.v, d.w
