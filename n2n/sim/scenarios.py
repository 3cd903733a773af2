"""The five scenarios, each randomised from a seed.

Builders lay a scenario out in a canonical frame (robot at the origin, heading +x), with people
timed so that they actually meet the robot; `make_episode` then moves the whole layout by a
random rigid transform so that world coordinates and headings vary between episodes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from n2n.sim.crowd import Crowd, PedestrianSpec, SocialForceParams
from n2n.sim.geometry import box_segments, rotation, transform_segments
from n2n.sim.world import SCENARIOS, Appearance, Bottleneck, Episode, RobotState, Scene

_ID = {name: i for i, name in enumerate(SCENARIOS)}


@dataclass
class _Layout:
    route: np.ndarray
    peds: list[PedestrianSpec]
    place: str
    style: str
    cruise: float
    walls: list[np.ndarray] = field(default_factory=list)
    corridor_width: float | None = None
    bottlenecks: list[tuple[np.ndarray, np.ndarray, float, float, np.ndarray]] = field(default_factory=list)


def _radius(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.22, 0.28))


def _timed(conflict: np.ndarray, direction: np.ndarray, speed: float, t_arrive: float,
           max_dist: float) -> tuple[np.ndarray, float]:
    """Start point and entry time so a person walking `direction` reaches `conflict` at t_arrive.
    People farther than max_dist enter later instead of starting far away."""
    direction = direction / np.linalg.norm(direction)
    dist = speed * max(t_arrive, 0.0)
    if dist > max_dist:
        return conflict - direction * max_dist, t_arrive - max_dist / speed
    return conflict - direction * max(dist, 2.0), max(0.0, t_arrive - max(dist, 2.0) / speed)


def _walker(rng: np.random.Generator, route: np.ndarray, speed: float, intention: str,
            *, group: int = -1, t_enter: float = 0.0, dwell: np.ndarray | None = None,
            exit_at_end: bool = True) -> PedestrianSpec:
    return PedestrianSpec(route=np.asarray(route, float), speed=speed, intention=intention,
                          radius=_radius(rng), dwell=dwell, group=group, t_enter=t_enter,
                          exit_at_end=exit_at_end)


def _standing_group(rng: np.random.Generator, centre: np.ndarray, size: int,
                    group: int) -> list[PedestrianSpec]:
    """People standing in a circle, talking (they never leave)."""
    phase = rng.uniform(0, 2 * np.pi)
    ring = 0.0 if size == 1 else 0.45 + 0.1 * size
    out = []
    for k in range(size):
        a = phase + 2 * np.pi * k / size
        p = centre + ring * np.array([np.cos(a), np.sin(a)])
        out.append(_walker(rng, [p], 0.8, "standing", group=group if size > 1 else -1,
                           dwell=np.array([np.inf]), exit_at_end=False))
    return out


def _walking_group(rng: np.random.Generator, route: np.ndarray, size: int, speed: float,
                   intention: str, group: int, t_enter: float = 0.0,
                   dwell: np.ndarray | None = None) -> list[PedestrianSpec]:
    """People walking side by side along the same route."""
    route = np.asarray(route, float)
    d = route[-1] - route[0]
    side = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    out = []
    for k in range(size):
        off = (k - (size - 1) / 2) * 0.7
        out.append(_walker(rng, route + side * off, speed, intention, group=group,
                           t_enter=t_enter, dwell=dwell))
    return out


def _corridor(length_from: float, length_to: float, width: float) -> list[np.ndarray]:
    h = width / 2
    return [np.array([[length_from, h, length_to, h], [length_from, -h, length_to, -h]])]


# ------------------------------------------------------------------ scenarios
def _crowd(rng: np.random.Generator) -> _Layout:
    cruise = float(rng.uniform(1.05, 1.3))
    dist = float(rng.uniform(19.0, 25.0))
    route = np.array([[0.0, 0.0], [dist, 0.0]])
    peds: list[PedestrianSpec] = []
    group = 0
    for _ in range(int(rng.integers(3, 6))):                       # crossing the robot's path
        xc = rng.uniform(4.0, dist - 2.0)
        side = rng.choice([-1.0, 1.0])
        direction = np.array([rng.uniform(-0.3, 0.3), -side])
        speed = float(rng.uniform(0.9, 1.4))
        t = xc / cruise + rng.uniform(-2.5, 2.5)
        start, t_enter = _timed(np.array([xc, rng.uniform(-0.5, 0.5)]), direction, speed, t, 9.0)
        end = start + direction / np.linalg.norm(direction) * 18.0
        peds.append(_walker(rng, [start, end], speed, "crossing", t_enter=t_enter))
    for _ in range(int(rng.integers(1, 4))):                       # walking towards the robot
        start = np.array([rng.uniform(10.0, dist + 4.0), rng.uniform(-2.5, 2.5)])
        end = start + np.array([-32.0, rng.uniform(-1.0, 1.0)])
        peds.append(_walker(rng, [start, end], float(rng.uniform(0.9, 1.3)), "approaching",
                            t_enter=float(rng.uniform(0.0, 6.0))))
    for _ in range(int(rng.integers(0, 3))):                       # same direction, ahead
        start = np.array([rng.uniform(3.0, 8.0), rng.uniform(-2.5, 2.5)])
        end = np.array([dist + 12.0, start[1] + rng.uniform(-1.0, 1.0)])
        peds.append(_walker(rng, [start, end], float(rng.uniform(1.0, 1.4)), "walking_ahead"))
    for _ in range(int(rng.integers(1, 3))):                       # stops for a while
        start = np.array([rng.uniform(6.0, dist), rng.uniform(-4.0, 4.0)])
        mid = np.array([rng.uniform(4.0, dist - 3.0), rng.uniform(-2.0, 2.0)])
        end = mid + (mid - start) / max(np.linalg.norm(mid - start), 1e-6) * 12.0
        peds.append(_walker(rng, [start, mid, end], float(rng.uniform(0.8, 1.2)), "stopping",
                            dwell=np.array([0.0, rng.uniform(3.0, 8.0), 0.0])))
    centres: list[np.ndarray] = []
    for _ in range(int(rng.integers(1, 3))):                       # standing groups
        centre = np.array([rng.uniform(5.0, dist - 3.0), rng.choice([-1, 1]) * rng.uniform(0.8, 3.5)])
        if any(np.linalg.norm(centre - c) < 5.0 for c in centres):
            continue        # two groups side by side would leave a trap-like gap
        centres.append(centre)
        peds += _standing_group(rng, centre, int(rng.integers(2, 5)), group)
        group += 1
    if rng.random() < 0.6:                                         # a group walking across
        xc = rng.uniform(5.0, dist - 3.0)
        side = rng.choice([-1.0, 1.0])
        direction = np.array([0.0, -side])
        speed = float(rng.uniform(0.8, 1.2))
        start, t_enter = _timed(np.array([xc, 0.0]), direction, speed,
                                xc / cruise + rng.uniform(-2.0, 3.0), 9.0)
        peds += _walking_group(rng, [start, start + direction * 18.0], int(rng.integers(2, 4)),
                               speed, "crossing", group, t_enter)
        group += 1
    place = str(rng.choice(["an open plaza", "a busy square", "a wide open courtyard"]))
    return _Layout(route, peds, place, "outdoor", cruise)


def _frontal_approach(rng: np.random.Generator) -> _Layout:
    cruise = float(rng.uniform(1.05, 1.3))
    dist = float(rng.uniform(19.0, 25.0))
    route = np.array([[0.0, 0.0], [dist, 0.0]])
    hallway = rng.random() < 0.6
    width = float(rng.uniform(3.6, 5.0)) if hallway else None
    walls = _corridor(-4.0, dist + 10.0, width) if hallway else []
    peds: list[PedestrianSpec] = []
    group = 0
    waves = [(rng.uniform(9.0, 14.0), 0.0), (rng.uniform(dist - 2.0, dist + 6.0), rng.uniform(3.0, 8.0))]
    if rng.random() < 0.5:
        waves.append((rng.uniform(dist + 4.0, dist + 10.0), rng.uniform(8.0, 12.0)))
    for x0, t_enter in waves:
        y0 = rng.uniform(-0.4, 0.4)
        speed = float(rng.uniform(1.0, 1.4))
        route_p = np.array([[x0, y0], [x0 - 40.0, y0 + rng.uniform(-0.3, 0.3)]])
        if rng.random() < 0.3:
            peds += _walking_group(rng, route_p, 2, speed, "approaching", group, float(t_enter))
            group += 1
        else:
            peds.append(_walker(rng, route_p, speed, "approaching", t_enter=float(t_enter)))
    if rng.random() < 0.5:                                         # someone standing aside
        y = rng.choice([-1, 1]) * ((width / 2 - 0.5) if width else rng.uniform(2.0, 3.0))
        peds += _standing_group(rng, np.array([rng.uniform(5.0, dist - 2.0), y]), 1, -1)
    place = (str(rng.choice(["a hallway", "a long corridor", "a wide hallway"])) if hallway
             else str(rng.choice(["a sidewalk", "an open walkway", "a park path"])))
    return _Layout(route, peds, place, "indoor" if hallway else "outdoor", cruise,
                   walls, width)


def _human_following(rng: np.random.Generator) -> _Layout:
    cruise = float(rng.uniform(1.2, 1.4))
    dist = float(rng.uniform(18.0, 24.0))
    route = np.array([[0.0, 0.0], [dist, 0.0]])
    hallway = rng.random() < 0.5
    width = float(rng.uniform(3.2, 4.5)) if hallway else None
    walls = _corridor(-4.0, dist + 12.0, width) if hallway else []
    peds: list[PedestrianSpec] = []
    lead_speed = float(rng.uniform(0.8, 1.05))
    x0 = float(rng.uniform(1.8, 2.8))
    lead_route = [[x0, rng.uniform(-0.2, 0.2)], [dist + 14.0, 0.0]]
    if rng.random() < 0.3:       # the leader stops late on, and the robot passes
        stop = [rng.uniform(0.7, 0.8) * dist, rng.uniform(-0.2, 0.2)]
        peds.append(_walker(rng, [lead_route[0], stop, lead_route[1]], lead_speed, "stopping",
                            dwell=np.array([0.0, rng.uniform(6.0, 10.0), 0.0])))
    else:
        peds.append(_walker(rng, lead_route, lead_speed, "walking_ahead"))
    for _ in range(int(rng.integers(1, 4))):                       # oncoming, other lane
        y = rng.uniform(1.0, (width / 2 - 0.5) if width else 2.5)
        x = rng.uniform(10.0, dist + 8.0)
        peds.append(_walker(rng, [[x, y], [x - 40.0, y]], float(rng.uniform(0.9, 1.3)),
                            "approaching", t_enter=float(rng.uniform(0.0, 10.0))))
    place = (str(rng.choice(["a hallway", "an office corridor"])) if hallway
             else str(rng.choice(["a campus walkway", "a sidewalk", "a park path"])))
    return _Layout(route, peds, place, "indoor" if hallway else "outdoor", cruise, walls, width)


def _narrow_passageway(rng: np.random.Generator) -> _Layout:
    cruise = float(rng.uniform(1.0, 1.25))
    dist = float(rng.uniform(19.0, 24.0))
    width = float(rng.uniform(3.0, 4.0))
    gap = float(rng.uniform(1.2, 1.8))
    xg = float(rng.uniform(0.4, 0.55) * dist)
    thick = float(rng.uniform(0.3, 1.5))
    yc = float(np.clip(rng.uniform(-0.5, 0.5), -width / 2 + gap / 2 + 0.1, width / 2 - gap / 2 - 0.1))
    h = width / 2
    walls = _corridor(-4.0, dist + 10.0, width)
    # two blocks from the side walls leave the gap [yc - gap/2, yc + gap/2]
    walls.append(box_segments(xg, yc + gap / 2, xg + thick, h)[[0, 1, 3]])
    walls.append(box_segments(xg, -h, xg + thick, yc - gap / 2)[[1, 2, 3]])
    entry, exit_ = np.array([xg - 1.2, yc]), np.array([xg + thick + 1.2, yc])
    route = np.array([[0.0, 0.0], entry, exit_, [dist, 0.0]])
    peds: list[PedestrianSpec] = []
    for _ in range(int(rng.integers(1, 3))):                       # coming through the gap
        speed = float(rng.uniform(0.9, 1.3))
        t_gap = max(0.5, (xg - rng.uniform(1.0, 6.0)) / cruise)   # arrives as the robot nears
        far = np.array([xg + thick + rng.uniform(5.0, 9.0), rng.uniform(-h + 0.6, h - 0.6)])
        path_len = np.linalg.norm(far - exit_) + thick + 2.4
        t_enter = max(0.0, t_gap - path_len / speed)
        peds.append(_walker(rng, [far, exit_ + [-0.4, 0], entry + [0.4, 0], [-12.0, rng.uniform(0.2, h - 0.6)]],
                            speed, "approaching", t_enter=float(t_enter)))
    for _ in range(int(rng.integers(0, 2))):                       # going the same way, ahead
        start = np.array([rng.uniform(2.5, xg - 2.0), rng.uniform(-h + 0.6, h - 0.6)])
        peds.append(_walker(rng, [start, entry + [0.4, 0], exit_ - [0.4, 0], [dist + 12.0, 0.0]],
                            float(rng.uniform(1.0, 1.3)), "walking_ahead"))
    if rng.random() < 0.5:                                         # standing by the wall
        y = rng.choice([-1, 1]) * (h - 0.45)
        peds += _standing_group(rng, np.array([rng.uniform(xg + thick + 3.0, dist), y]), 1, -1)
    place = str(rng.choice(["a corridor with a narrow doorway", "a hallway that narrows to a gap",
                            "a passage with a bottleneck"]))
    wait = np.array([xg - 2.4, -(h - 0.6)])   # keep right while people come through
    neck = (np.array([xg + thick / 2, yc]), np.array([1.0, 0.0]), thick / 2, gap / 2, wait)
    return _Layout(route, peds, place, "indoor", cruise, walls, width, [neck])


def _intersection(rng: np.random.Generator) -> _Layout:
    cruise = float(rng.uniform(1.05, 1.3))
    w1 = float(rng.uniform(3.0, 4.5))     # robot's corridor
    w2 = float(rng.uniform(3.0, 4.5))     # crossing corridor
    xi = float(rng.uniform(9.0, 13.0))
    arm = 16.0
    turn = int(rng.choice([0, 0, 0, 1, -1]))    # straight through, or turn left / right
    leg = float(rng.uniform(9.0, 13.0))
    h1, h2 = w1 / 2, w2 / 2
    walls = [np.array([[-4.0, h1, xi - h2, h1], [-4.0, -h1, xi - h2, -h1],
                       [xi + h2, h1, xi + arm, h1], [xi + h2, -h1, xi + arm, -h1],
                       [xi - h2, h1, xi - h2, arm], [xi + h2, h1, xi + h2, arm],
                       [xi - h2, -h1, xi - h2, -arm], [xi + h2, -h1, xi + h2, -arm]])]
    if turn == 0:
        route = np.array([[0.0, 0.0], [xi + leg, 0.0]])
        t_centre = xi / cruise
    else:
        c = 1.2   # cut the corner a little, as people do
        route = np.array([[0.0, 0.0], [xi - c, 0.0], [xi, turn * c], [xi, turn * leg]])
        t_centre = xi / cruise
    peds: list[PedestrianSpec] = []
    group = 0
    for k in range(int(rng.integers(2, 5))):                       # crossing the intersection
        side = rng.choice([-1.0, 1.0])
        direction = np.array([0.0, -side])
        speed = float(rng.uniform(0.9, 1.4))
        lane_x = xi + rng.uniform(-h2 + 0.5, h2 - 0.5)
        t_arr = t_centre + rng.uniform(-3.0, 3.0) + 2.5 * k
        start, t_enter = _timed(np.array([lane_x, 0.0]), direction, speed, t_arr, 12.0)
        end = np.array([lane_x, -side * (arm + 3.0)])
        if rng.random() < 0.25:
            peds += _walking_group(rng, [start, end], 2, speed, "crossing", group, t_enter)
            group += 1
        else:
            peds.append(_walker(rng, [start, end], speed, "crossing", t_enter=t_enter))
    if rng.random() < 0.6:                                         # oncoming in the main corridor
        x = xi + rng.uniform(4.0, arm - 2.0)
        y = rng.uniform(-h1 + 0.6, h1 - 0.6)
        peds.append(_walker(rng, [[x, y], [-12.0, y]], float(rng.uniform(0.9, 1.3)), "approaching",
                            t_enter=float(rng.uniform(0.0, 5.0))))
    if rng.random() < 0.4:                                         # stops at the corner
        y = rng.choice([-1, 1]) * (h1 - 0.5)
        start = np.array([xi - h2 - 0.5, rng.choice([-1, 1]) * (arm - 2.0)])
        spot = np.array([xi - h2 + 0.4, y])
        peds.append(_walker(rng, [start, spot, [-12.0, y]], float(rng.uniform(0.9, 1.2)), "stopping",
                            dwell=np.array([0.0, rng.uniform(4.0, 8.0), 0.0])))
    place = str(rng.choice(["a corridor intersection", "a crossing of two hallways",
                            "a four-way junction"]))
    return _Layout(route, peds, place, "indoor", cruise, walls, w1)


_BUILDERS = {"crowd": _crowd, "frontal_approach": _frontal_approach,
             "human_following": _human_following, "narrow_passageway": _narrow_passageway,
             "intersection": _intersection}


def _appearance(rng: np.random.Generator, n: int) -> Appearance:
    shirts = np.array([[200, 40, 40], [40, 90, 200], [230, 180, 30], [40, 160, 70], [150, 60, 170],
                       [240, 120, 30], [30, 170, 180], [220, 220, 220], [250, 240, 110], [200, 80, 140],
                       [120, 200, 60], [255, 150, 150]], np.uint8)   # all unlike the trousers
    trousers = np.array([[40, 40, 60], [70, 70, 75], [30, 50, 90], [90, 75, 55], [25, 25, 25]], np.uint8)
    skins = np.array([[240, 200, 170], [220, 170, 130], [180, 130, 90], [130, 90, 60], [90, 60, 40]],
                     np.uint8)
    # distinct shirts first (a shuffled palette), then random jitter so repeats differ
    order = np.concatenate([rng.permutation(len(shirts)) for _ in range(n // len(shirts) + 1)])[:n]
    jitter = rng.integers(-20, 21, size=(n, 3))
    shirt = np.clip(shirts[order].astype(int) + jitter, 0, 255).astype(np.uint8)
    return Appearance(shirt=shirt, trousers=trousers[rng.integers(0, len(trousers), n)],
                      skin=skins[rng.integers(0, len(skins), n)],
                      height=rng.uniform(1.55, 1.9, n))


def make_episode(scenario: str, seed: int, *, max_time: float | None = None,
                 params: SocialForceParams | None = None) -> Episode:
    """A fresh episode of `scenario`, fully determined by `seed`.

    max_time caps the episode (s); by default it is generous enough for the expert to arrive.
    """
    if scenario not in _BUILDERS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _ID[scenario], 7]))
    lay = _BUILDERS[scenario](rng)
    # random rigid transform of the whole layout
    theta = float(rng.uniform(-np.pi, np.pi))
    rot = rotation(theta)
    shift = rng.uniform(-20.0, 20.0, size=2)

    def tf(p: np.ndarray) -> np.ndarray:
        return np.asarray(p, float) @ rot.T + shift

    walls = (transform_segments(np.concatenate(lay.walls), rot, shift) if lay.walls
             else np.zeros((0, 4)))
    for s in lay.peds:
        s.route = tf(s.route)
    necks = tuple(Bottleneck(tf(c), rot @ a, hl, hw, tf(wp)) for c, a, hl, hw, wp in lay.bottlenecks)
    route = tf(lay.route)
    length = float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    limit = max(45.0, 2.2 * length / lay.cruise) if max_time is None else float(max_time)
    scene = Scene(scenario=scenario, seed=int(seed), walls=walls, goal=route[-1].copy(),
                  route=route, max_time=limit, cruise_speed=lay.cruise, place=lay.place,
                  corridor_width=lay.corridor_width, bottlenecks=necks, style=lay.style)
    yaw0 = theta + float(rng.uniform(-0.1, 0.1))
    robot = RobotState(float(route[0, 0]), float(route[0, 1]), yaw0,
                       v=float(lay.cruise * rng.uniform(0.4, 1.0)))
    crowd = Crowd(lay.peds, params or SocialForceParams())
    return Episode(scene=scene, robot=robot, crowd=crowd, appearance=_appearance(rng, len(lay.peds)))
