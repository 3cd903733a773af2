"""2-D social-navigation simulator: scenarios, a social-force crowd, a unicycle robot, a
socially aware expert and an egocentric pinhole camera. Depends on numpy only.

    ep = make_episode("crowd", seed=3)
    cam = CameraModel.default((72, 96))
    while not ep.done:
        ep.step(*expert_action(ep))
        frame = ep.render(cam)            # uint8 (H, W, 3)
"""
from n2n.data.sim.camera import CameraModel, render_view
from n2n.data.sim.crowd import INTENTIONS, Crowd, Pedestrians, PedestrianSpec, SocialForceParams
from n2n.data.sim.expert import ExpertDecision, ExpertParams, expert_action, expert_decision
from n2n.data.sim.scenarios import make_episode
from n2n.data.sim.recording import EpisodeRecord, record_episode
from n2n.data.sim.world import (DT, FPS, GOAL_TOLERANCE, ROBOT_RADIUS, SCENARIOS, STEPS_PER_FRAME,
                                V_MAX, W_MAX, Appearance, Bottleneck, Episode, RobotState, Scene)

__all__ = ["CameraModel", "render_view", "INTENTIONS", "Crowd", "Pedestrians", "PedestrianSpec",
           "SocialForceParams", "ExpertDecision", "ExpertParams", "expert_action",
           "expert_decision", "make_episode", "DT", "FPS", "GOAL_TOLERANCE", "ROBOT_RADIUS",
           "SCENARIOS", "STEPS_PER_FRAME", "V_MAX", "W_MAX", "Appearance", "Bottleneck", "Episode",
           "EpisodeRecord", "record_episode", "RobotState", "Scene"]
