"""The plan drawn on the camera frame it was made from, for ``n2n deploy ros --overlay-topic``."""
from __future__ import annotations

from typing import Any

import numpy as np

from n2n.deploy.gif import _disc


def draw_plan(frame: np.ndarray, waypoints: np.ndarray | None, navigator: Any) -> np.ndarray:
    """The waypoints (robot frame, metres) projected onto the ground with the training data's
    camera (its intrinsics scaled to this frame's width), as green discs. Where the robot's camera
    differs from the training camera the discs are where the policy believes the path lies."""
    from n2n.deploy.closed_loop import camera_for

    img = np.array(frame, dtype=np.uint8, copy=True)
    if waypoints is None or not len(waypoints):
        return img
    cam = camera_for(navigator, navigator.cfg)
    uv, front = cam.project(np.asarray(waypoints, dtype=float))
    scale = img.shape[1] / cam.width
    radius = max(2.0, img.shape[1] / 80)
    for (u, v), ok in zip(uv * scale, front):
        if ok:
            _disc(img, float(u), float(v), radius, (40, 230, 60))
    return img
