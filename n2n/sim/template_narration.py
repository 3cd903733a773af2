"""Template narrator: what a VLM would say about a frame, from the simulator's ground truth.

For frame t it describes the scene, the people in view (distance in words, side, what they are
doing and will do over the next 2.5 s, the future being known), the robot's trajectory over the
next 2.5 s relative to those people, a short chain of thought and the action. Wording is drawn
from several templates and synonyms by a seeded RNG. `noise` emulates VLM mistakes: with that
probability each left/right statement is mirrored, each distance is misjudged, and each sentence
is dropped. Noise uses its own RNG stream, so a noisy narration words things exactly like the
clean one, apart from the injected errors (listed in `errors`).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from n2n.sim.geometry import to_robot_frame, wrap_angle
from n2n.sim.recording import EpisodeRecord

HORIZON = 5                 # future frames described (2.5 s at 2 Hz)
VIEW_HALF_ANGLE = np.radians(50.0)   # the camera's 45 deg half FOV plus a little margin
VIEW_RANGE = 10.0           # m
MAX_UNITS = 4               # people (or groups) described per frame

_NUM = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven",
        8: "eight", 9: "nine", 10: "ten"}
_MIRROR = {"left": "right", "right": "left"}


def _num(n: int) -> str:
    return _NUM.get(n, str(n))


@dataclass
class _Unit:
    """A person, or people of one group seen together."""

    ids: list[int]
    pos: np.ndarray          # (2,) robot frame, nearest member
    centre: np.ndarray       # (2,) robot frame, mean
    vel: np.ndarray          # (2,) robot frame (rotation only: velocity over the ground)
    dist: float
    bearing: float           # rad, + = left
    intention: list[str]
    motion: str = ""
    cross_dir: str | None = None      # "right_to_left" / "left_to_right"
    crosses_path: bool = False
    prediction: str = ""
    future: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (F, 2) frame-t coords


@dataclass
class _Say:
    """Sentence builder: template choice from one RNG, injected errors from another."""

    words: np.random.Generator
    noise_rng: np.random.Generator
    noise: float
    errors: list[str] = field(default_factory=list)

    def pick(self, options: list[str] | tuple[str, ...]) -> str:
        return str(options[int(self.words.integers(len(options)))])

    def flip(self) -> bool:
        return self.noise > 0 and bool(self.noise_rng.random() < self.noise)


def _side_of(bearing: float) -> str:
    if abs(bearing) < np.radians(8.0):
        return "ahead"
    return "left" if bearing > 0 else "right"


def _bearing_words(bearing: float, side: str, say: _Say) -> str:
    a = abs(np.degrees(bearing))
    if side == "ahead":
        return say.pick(["straight ahead", "right in front", "directly ahead", "dead ahead"])
    if a < 22:
        return say.pick([f"slightly to the {side}", f"a little to the {side}", f"just {side} of centre"])
    if a < 40:
        return say.pick([f"to the {side}", f"ahead on the {side}", f"on the {side}"])
    return say.pick([f"on the far {side}", f"at the {side} edge of the view", f"off to the {side}"])


def _distance_words(d: float, say: _Say) -> str:
    if d < 1.0:
        return say.pick(["less than a metre away", "within arm's reach", "very close, under a metre away"])
    if d < 1.6:
        return say.pick(["about a metre away", "roughly one metre away", "very close, about a metre away"])
    if d < 8.5:
        n = int(round(d))
        return say.pick([f"about {n} m away", f"roughly {n} metres away", f"some {n} m away",
                         f"around {n} metres away"])
    return say.pick(["far away", "in the distance", "well ahead, more than 8 m away"])


def _closeness(d: float) -> str:
    return "very close" if d < 1.5 else "close" if d < 3.0 else "a few metres away" if d < 6.0 else "far"


def _who(u: _Unit, say: _Say) -> str:
    n = len(u.ids)
    if n == 1:
        return say.pick(["a person", "a pedestrian", "someone", "a man", "a woman"])
    if n == 2:
        return say.pick(["two people", "a pair of people", "a couple"])
    return say.pick([f"a group of {_num(n)}", f"{_num(n)} people together", f"a group of {_num(n)} people"])


def _classify(u: _Unit, rec: EpisodeRecord, t: int) -> None:
    """Motion now (from velocity) and what happens next (from the true future)."""
    speed = float(np.linalg.norm(u.vel))
    n = len(u.ids)
    stopping = "stopping" in u.intention
    fut = u.future
    fut_speed = None
    if len(fut) >= 2:
        fut_speed = float(np.linalg.norm(fut[-1] - fut[0]) / ((len(fut) - 1) / rec.fps))
    if speed < 0.25:
        if stopping and fut_speed is not None and fut_speed > 0.4:
            u.motion, u.prediction = "stopped", "will start walking again soon"
        elif stopping:
            u.motion, u.prediction = "stopped", "will stay put for now"
        else:
            u.motion = "standing"
            u.prediction = "will stay where they are" + ("" if n == 1 else ", talking")
        return
    along, lateral = u.vel[0] / speed, u.vel[1] / speed
    if stopping and fut_speed is not None and fut_speed < 0.5 * speed:
        u.motion, u.prediction = "slowing", "will stop in a moment"
        return
    if along > 0.6:
        u.motion, u.prediction = "walking_ahead", "will keep walking ahead"
    elif along < -0.6:
        u.motion = "approaching"
        side = "left" if u.pos[1] > 0 else "right"
        u.prediction = f"will pass on the robot's {side}"
    else:
        u.motion = "crossing"
        u.cross_dir = "right_to_left" if lateral > 0 else "left_to_right"
        crosses = len(fut) >= 2 and (fut[:, 0] > 0).any() and \
            np.sign(fut[-1, 1]) != np.sign(u.centre[1]) and abs(fut[-1, 1] - u.centre[1]) > 0.5
        u.crosses_path = bool(crosses)
        u.prediction = "will cross the robot's path" if crosses else "will cross well ahead of the robot"
        if crosses and (fut[:, 0] < 0).all():
            u.prediction = "will cross behind the robot"


def _units(rec: EpisodeRecord, t: int) -> list[_Unit]:
    pose = rec.poses[t]
    T = rec.num_frames
    pos = rec.ped_pos[t]
    vis = ~np.isnan(pos[:, 0])
    if not vis.any():
        return []
    rel = to_robot_frame(np.nan_to_num(pos), pose)
    dist = np.linalg.norm(rel, axis=1)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    vis &= (dist < VIEW_RANGE) & (np.abs(bearing) < VIEW_HALF_ANGLE) & (rel[:, 0] > 0.2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    vel_w = np.nan_to_num(rec.ped_vel[t])
    vel_r = np.stack([c * vel_w[:, 0] + s * vel_w[:, 1], -s * vel_w[:, 0] + c * vel_w[:, 1]], axis=1)
    fut_idx = list(range(t, min(T, t + HORIZON + 1)))
    units: list[_Unit] = []
    taken: set[int] = set()
    for i in np.flatnonzero(vis)[np.argsort(dist[vis])]:
        if i in taken:
            continue
        g = rec.group[i]
        members = [i] if g < 0 else [j for j in np.flatnonzero(vis & (rec.group == g))
                                     if np.linalg.norm(rel[j] - rel[i]) < 3.0]
        taken.update(int(j) for j in members)
        cen = rel[members].mean(0)
        fut = rec.ped_pos[fut_idx][:, members].mean(1)
        fut = to_robot_frame(fut[~np.isnan(fut[:, 0])], pose)
        u = _Unit(ids=[int(j) for j in members], pos=rel[i], centre=cen,
                  vel=vel_r[members].mean(0), dist=float(dist[i]), bearing=float(bearing[i]),
                  intention=sorted({rec.intention[j] for j in members}), future=fut)
        _classify(u, rec, t)
        units.append(u)
        if len(units) == MAX_UNITS:
            break
    return units


def _person_sentence(u: _Unit, say: _Say, k: int) -> tuple[str, dict[str, Any]]:
    side_true = _side_of(u.bearing)
    side = side_true
    if side in _MIRROR and say.flip():
        side = _MIRROR[side]
        say.errors.append(f"lr_swap:human{k}")
    d_said = u.dist
    if say.flip():
        d_said = u.dist * float(say.noise_rng.choice([0.45, 0.6, 1.7, 2.2]))
        say.errors.append(f"distance:human{k}")
    cross_dir = u.cross_dir
    if cross_dir and side != side_true:       # a mirrored view mirrors the motion too
        cross_dir = "left_to_right" if cross_dir == "right_to_left" else "right_to_left"
    who = _who(u, say)
    where = _bearing_words(u.bearing if side == side_true else -u.bearing, side, say)
    dist_w = _distance_words(d_said, say)
    plural = len(u.ids) > 1
    be = "are" if plural else "is"
    if u.motion == "crossing":
        frm, to = cross_dir.split("_to_")
        doing = say.pick([f"walking across from {frm} to {to}", f"crossing from the {frm} to the {to}",
                          f"moving from {frm} to {to} across the way"])
    elif u.motion == "approaching":
        doing = say.pick(["walking toward the robot", "coming this way", "heading straight for the robot",
                          "approaching head-on"])
    elif u.motion == "walking_ahead":
        doing = say.pick(["walking ahead in the same direction", "walking away from the robot, the same way",
                          "going the same way as the robot"])
    elif u.motion == "slowing":
        doing = say.pick(["slowing down", "slowing to a halt", "easing up"])
    elif u.motion == "stopped":
        doing = say.pick(["standing still after stopping", "has stopped", "paused in place"])
    else:
        doing = say.pick(["standing", "standing still", "standing and talking" if plural else "standing around"])
    pred = u.prediction
    if side != side_true:
        pred = pred.replace("left", "@").replace("right", "left").replace("@", "right")
    form = int(say.words.integers(3))
    if form == 0:
        text = f"There {be} {who} {dist_w}, {where}, {doing}; {'they' if plural else 'the person'} {pred}."
    elif form == 1:
        text = f"{who.capitalize()} {be} {doing} {where}, {dist_w}, and {pred}."
    else:
        text = f"{where.capitalize()}, {dist_w}, {who} {be} {doing} and {pred}."
    part = {"ids": u.ids, "count": len(u.ids), "intention": u.intention, "motion": u.motion,
            "distance_m": round(d_said, 2), "distance_true_m": round(u.dist, 2),
            "distance_words": dist_w, "closeness": _closeness(d_said), "side": side,
            "side_true": side_true, "bearing_deg": round(float(np.degrees(u.bearing)), 1),
            "crossing_direction": cross_dir, "crosses_path": u.crosses_path, "prediction": pred,
            "text": text}
    return text, part


def _scene_sentence(rec: EpisodeRecord, t: int, n_people: int, say: _Say) -> tuple[str, dict[str, Any]]:
    count = "nobody" if n_people == 0 else "one person" if n_people == 1 else f"{_num(n_people)} people"
    walls = rec.corridor_width is not None
    where = rec.place
    lead = say.pick([f"The robot is navigating {where}", f"This is {where}", f"The scene is {where}",
                     f"The view shows {where}"])
    extra = ""
    if rec.bottlenecks:
        gap = 2 * rec.bottlenecks[0]["half_width"]
        extra = say.pick([f", with a gap about {gap:.1f} m wide ahead", ", where the way narrows to a doorway",
                          f", narrowing to an opening of roughly {gap:.1f} m"])
    elif walls:
        extra = say.pick([f", about {rec.corridor_width:.0f} m wide", " with walls on both sides",
                          f", walls on either side about {rec.corridor_width:.0f} m apart"])
    seen = say.pick([f"; {count} in view.", f", and {count} {'are' if n_people > 1 else 'is'} visible.",
                     f"; the camera sees {count}."])
    goal_r = to_robot_frame(rec.goal, rec.poses[t])
    gd = float(np.linalg.norm(goal_r))
    gb = float(np.arctan2(goal_r[1], goal_r[0]))
    gside = _side_of(gb)
    if gside in _MIRROR and say.flip():
        gside = _MIRROR[gside]
        say.errors.append("lr_swap:goal")
    gdir = "straight ahead" if gside == "ahead" else (f"slightly {gside}" if abs(gb) < 0.5 else
                                                      f"to the {gside}" if abs(gb) < 2.0 else "behind")
    goal = say.pick([f" The goal is about {gd:.0f} m away, {gdir}.", f" The goal lies {gdir}, roughly {gd:.0f} m off.",
                     f" It is heading to a goal {gd:.0f} m away, {gdir}."])
    text = lead + extra + seen + goal
    width = None if rec.corridor_width is None else round(rec.corridor_width, 2)
    part = {"scenario": rec.scenario, "place": where, "people_in_view": n_people, "walls": walls,
            "corridor_width_m": width, "goal_distance_m": round(gd, 1), "goal_side": gside,
            "text": text}
    return text, part


def _future(rec: EpisodeRecord, t: int) -> np.ndarray:
    """Robot poses t .. t+HORIZON in the frame at t: (F, 3) with yaw relative."""
    idx = list(range(t, min(rec.num_frames, t + HORIZON + 1)))
    xy = to_robot_frame(rec.position[idx], rec.poses[t])
    yaw = wrap_angle(rec.yaw[idx] - rec.yaw[t])
    return np.concatenate([xy, np.asarray(yaw)[:, None]], axis=1)


def _trajectory(rec: EpisodeRecord, t: int, units: list[_Unit], parts: list[dict[str, Any]],
                say: _Say) -> tuple[str, dict[str, Any]]:
    fut = _future(rec, t)
    steps = len(fut) - 1
    v_now = float(rec.v[t])
    if steps == 0:
        text = say.pick(["The robot has arrived and stays where it is.", "The robot holds its position."])
        return text, {"distance_m": 0.0, "turn": "none", "speed": "stopped", "relations": [], "text": text}
    travelled = float(np.linalg.norm(np.diff(fut[:, :2], axis=0), axis=1).sum())
    v_fut = travelled / (steps / rec.fps)
    dyaw = float(fut[-1, 2])
    lat = float(fut[-1, 1])
    if v_fut < 0.15:
        speed = "stops"
    elif v_fut < 0.75 * v_now - 0.05:
        speed = "slows down"
    elif v_fut > 1.3 * v_now + 0.1:
        speed = "speeds up"
    else:
        speed = "keeps its pace"
    turn = ("turns left" if dyaw > 0.5 else "turns right" if dyaw < -0.5 else
            "veers left" if lat > 0.4 or dyaw > 0.2 else "veers right" if lat < -0.4 or dyaw < -0.2
            else "goes straight")
    if speed == "stops":
        turn = "stays"
    if turn.endswith(("left", "right")) and say.flip():
        turn = turn.replace("left", "@").replace("right", "left").replace("@", "right")
        say.errors.append("lr_swap:trajectory")
    idx = list(range(t, t + steps + 1))
    relations = []
    for k, u in enumerate(units):
        if u.dist > 6.0:
            continue
        pp = rec.ped_pos[idx][:, u.ids].mean(1)
        ok = ~np.isnan(pp[:, 0])
        if ok.sum() < 2:
            continue
        rel = np.stack([to_robot_frame(pp[j], rec.poses[idx[j]]) for j in np.flatnonzero(ok)])
        d = np.linalg.norm(rel, axis=1)
        j = int(np.argmin(d))
        gone_by = rel[-1, 0] < 0.3
        if gone_by:
            side = "left" if rel[j, 1] > 0 else "right"
            rel_kind = "passes"
        elif u.motion == "walking_ahead" and rec.mode[t] == "follow":
            side, rel_kind = None, "follows"
        elif speed in ("stops", "slows down"):
            side, rel_kind = None, "yields to"
        else:
            side, rel_kind = ("left" if rel[j, 1] > 0 else "right"), "keeps clear of"
        side_said = side
        if side in _MIRROR and say.flip():
            side_said = _MIRROR[side]
            say.errors.append(f"lr_swap:trajectory_human{k}")
        relations.append({"human": k, "relation": rel_kind, "person_side": side_said,
                          "min_distance_m": round(float(d.min()), 2)})
    speed_w = {"stops": say.pick(["comes to a stop", "stops", "halts"]),
               "slows down": say.pick(["slows down", "eases off", "reduces speed"]),
               "speeds up": say.pick(["speeds up", "picks up speed", "accelerates"]),
               "keeps its pace": say.pick(["keeps its pace", "holds a steady speed", "moves on at the same speed"])}[speed]
    turn_w = "" if turn in ("stays", "goes straight") else f" and {turn}"
    text = say.pick([f"Over the next 2.5 s the robot {speed_w}{turn_w}, covering about {travelled:.1f} m",
                     f"In the next few seconds it {speed_w}{turn_w} (about {travelled:.1f} m)",
                     f"Plan for the next 2.5 s: the robot {speed_w}{turn_w}, roughly {travelled:.1f} m"])
    if turn == "goes straight" and speed != "stops":
        text += say.pick([", straight on", ", keeping straight", ""])
    clauses = []
    used: set[str] = set()
    for r in relations:
        noun = ("person" if parts[r["human"]]["count"] == 1 else
                "pair" if parts[r["human"]]["count"] == 2 else "group")
        who = f"the other {noun}" if noun in used else f"the {noun}"
        used.add(noun)
        if r["relation"] == "passes":
            robot_side = _MIRROR[r["person_side"]]
            clauses.append(say.pick([f"passes to the {robot_side} of {who}", f"goes by {who}, keeping them on its {r['person_side']}"]))
        elif r["relation"] == "follows":
            clauses.append(say.pick([f"follows {who} at a distance", f"stays behind {who}"]))
        elif r["relation"] == "yields to":
            clauses.append(say.pick([f"gives way to {who}", f"lets {who} go first"]))
        else:
            clauses.append(f"keeps clear of {who} on its {r['person_side']}")
    if clauses:
        text += "; it " + ", and ".join(clauses[:2])
    text += "."
    part = {"distance_m": round(travelled, 2), "speed_mps": round(v_fut, 2), "speed": speed, "turn": turn,
            "end_xy": [round(float(fut[-1, 0]), 2), round(float(fut[-1, 1]), 2)],
            "relations": relations, "text": text}
    return text, part


def _reasoning(rec: EpisodeRecord, t: int, units: list[_Unit], parts: list[dict[str, Any]],
               traj: dict[str, Any], say: _Say) -> tuple[str, dict[str, Any]]:
    mode = rec.mode[t]
    steps: list[str] = []
    cause = "clear"
    crossing = [k for k, u in enumerate(units) if u.motion == "crossing" and u.crosses_path
                and u.dist < 7]
    onc = [k for k, u in enumerate(units) if u.motion == "approaching" and u.dist < 7]
    group = [k for k, u in enumerate(units) if u.motion == "standing" and len(u.ids) > 1 and u.dist < 7]
    near = [k for k, u in enumerate(units) if u.dist < 2.0]

    def who(k: int) -> str:
        p = parts[k]
        noun = "person" if p["count"] == 1 else "pair" if p["count"] == 2 else "group"
        return f"the {noun} on the {p['side']}" if p["side"] in _MIRROR else f"the {noun} ahead"

    if mode == "arrived":
        cause = "arrived"
        steps.append(say.pick(["The goal has been reached.", "The robot is at its goal."]))
    elif mode == "wait_bottleneck" and not units:
        cause = "bottleneck"
        steps.append(say.pick(["The opening ahead is only wide enough for one.",
                               "The doorway ahead is narrow."]))
        steps.append(say.pick(["The robot keeps to the side in case someone comes through from the other side.",
                               "It moves aside and takes it slowly, leaving the opening free for anyone coming through."]))
    elif mode == "wait_bottleneck":
        cause = "bottleneck"
        steps.append(say.pick(["The opening ahead is only wide enough for one.",
                               "The doorway is too narrow to share."]))
        steps.append(say.pick(["Someone is coming through from the other side, so the robot waits at the side and lets them pass first.",
                               "Since a person is about to come through, the robot steps aside and waits its turn."]))
    elif mode == "follow":
        cause = "follow"
        steps.append(say.pick(["The person ahead walks the same way at a similar speed.",
                               "Someone is walking ahead in the robot's lane."]))
        steps.append(say.pick(["Overtaking would crowd them, so the robot follows about 1.5 m behind.",
                               "The robot matches their pace and keeps a comfortable gap instead of cutting past."]))
    elif crossing:
        cause = "crossing"
        k = crossing[0]
        steps.append(f"{who(k).capitalize()} is about to cross in front of the robot.")
        if traj.get("speed") in ("stops", "slows down"):
            steps.append(say.pick(["Cutting in front of them would be rude and risky, so the robot slows and lets them pass.",
                                   "The robot yields: it slows down until their path is clear."]))
        else:
            steps.append(say.pick(["There is enough room to pass behind them, so the robot adjusts its path and continues.",
                                   "Their path will be clear in time, so the robot carries on behind them."]))
    elif onc:
        cause = "oncoming"
        k = onc[0]
        steps.append(f"{who(k).capitalize()} is coming toward the robot.")
        steps.append(say.pick(["To pass comfortably, the robot keeps to the right and leaves them room on its left.",
                               "Keeping right gives both a comfortable distance as they pass."]))
    elif group:
        cause = "group"
        k = group[0]
        steps.append(f"{who(k).capitalize()} is standing together, talking.")
        steps.append(say.pick(["Walking between them would be rude, so the robot goes around the group.",
                               "The robot plans a path around them rather than through the group."]))
    elif near:
        cause = "close"
        steps.append(say.pick(["Someone is very close, so the robot keeps its distance and moves carefully.",
                               "With a person this close, the robot gives them extra space."]))
    else:
        steps.append(say.pick(["Nothing blocks the way, so the robot heads straight for the goal.",
                               "The path ahead is clear; the robot keeps going toward the goal.",
                               "No one is in the way, so it continues toward the goal at its normal speed."]))
    text = " ".join(steps)
    return text, {"cause": cause, "expert_mode": mode, "steps": steps, "text": text}


def _action(rec: EpisodeRecord, t: int, traj: dict[str, Any], say: _Say) -> tuple[str, dict[str, Any]]:
    speed, turn = traj.get("speed", "stopped"), traj.get("turn", "none")
    mode = rec.mode[t]
    if mode == "wait_bottleneck":
        label = "wait"
    elif mode == "follow":
        label = "follow"
    elif speed in ("stops", "stopped"):
        label = "stop"
    elif speed == "slows down":
        label = "slow_down"
    elif turn in ("turns left", "turns right", "veers left", "veers right"):
        label = turn.replace(" ", "_").replace("turns", "turn").replace("veers", "veer")
    else:
        label = "go_straight"
    words = {"wait": ["wait", "hold and wait"], "follow": ["follow", "follow at a distance"],
             "stop": ["stop", "halt"], "slow_down": ["slow down", "ease off"],
             "turn_left": ["turn left"], "turn_right": ["turn right"], "veer_left": ["veer left", "bear left"],
             "veer_right": ["veer right", "bear right"], "go_straight": ["go straight", "continue straight"]}
    text = say.pick(["Action: ", "Decision: ", "Next: "]) + say.pick(words[label]) + "."
    return text, {"label": label, "v": round(float(rec.v[t]), 3), "w": round(float(rec.w[t]), 3),
                  "text": text}


# CLIP's text encoder reads 77 tokens (start and end markers included): the default text fits.
TEXT_TOKENS = 77
# Sentences left out first when the text is too long; the action is always kept.
_DROP_ORDER = ("human3", "human2", "human1", "scene", "trajectory", "human0", "reasoning")
_TOKEN = re.compile(r"[a-z]+|[0-9]|[^\sa-z0-9]", re.IGNORECASE)


def token_estimate(text: str) -> int:
    """An upper estimate of CLIP's BPE token count (markers included): one per word, digit and
    punctuation mark, one more per 8 letters of a long word (rare words split), plus 10%."""
    pieces = sum(1 + (len(w) - 1) // 8 for w in _TOKEN.findall(text))
    return 2 + pieces + (pieces + 9) // 10     # 10% margin, measured against open_clip's tokenizer


def _fit(sentences: list[tuple[str, str]], max_tokens: int | None) -> list[tuple[str, str]]:
    if max_tokens is None:
        return sentences
    kept = list(sentences)
    for name in _DROP_ORDER:
        if token_estimate(" ".join(s for _, s in kept)) <= max_tokens:
            break
        kept = [(n, s) for n, s in kept if n != name]
    return kept


def narrate(rec: EpisodeRecord, t: int, *, noise: float = 0.0, seed: int = 0,
            max_tokens: int | None = TEXT_TOKENS) -> dict[str, Any]:
    """The narration of frame t: {"text", "scene", "humans", "trajectory", "reasoning",
    "action", "errors"}. Deterministic in (rec.seed, t, seed). The text keeps within
    ``max_tokens`` CLIP tokens by leaving out the less important sentences (further people
    first, then the scene); the structured parts are all kept. None keeps every sentence."""
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise}")
    say = _Say(words=np.random.default_rng([int(rec.seed) % (2**63), t, int(seed), 0]),
               noise_rng=np.random.default_rng([int(rec.seed) % (2**63), t, int(seed), 1]), noise=noise)
    units = _units(rec, t)
    scene_t, scene = _scene_sentence(rec, t, len([i for u in units for i in u.ids]), say)
    humans, human_t = [], []
    for k, u in enumerate(units):
        s, part = _person_sentence(u, say, k)
        humans.append(part)
        human_t.append(s)
    traj_t, traj = _trajectory(rec, t, units, humans, say)
    reason_t, reason = _reasoning(rec, t, units, humans, traj, say)
    action_t, action = _action(rec, t, traj, say)
    sentences = [("scene", scene_t)] + [(f"human{k}", s) for k, s in enumerate(human_t)] + \
        [("trajectory", traj_t), ("reasoning", reason_t), ("action", action_t)]
    kept = []
    for name, s in _fit(sentences, max_tokens):
        if say.flip():
            say.errors.append(f"drop:{name}")
            continue
        kept.append(s)
    if not kept:   # a VLM always says something
        kept = [action_t]
        say.errors.remove("drop:action")
    return {"text": " ".join(kept), "scene": scene, "humans": humans, "trajectory": traj,
            "reasoning": reason, "action": action, "errors": say.errors}
