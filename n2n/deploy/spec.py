"""What a deployment needs to know about a trained policy: its context, frame size, feature width,
units and frame period (the Navigator and the exported graphs both read it)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from n2n.errors import UserError
from n2n.models.navnet import NavigationNet


@dataclass(frozen=True)
class NavigatorSpec:
    """What a deployment needs to know about a trained policy."""

    context: int                          # n: the model sees n+1 frames
    image_size: tuple[int, int] | None    # (H, W) of the training frames; None = used as given
    feature_dim: int                      # d, the width of a cached per-frame feature (0: not streaming)
    metres_per_unit: float                # 1.0 unless the run trained on normalised waypoints
    frame_period_s: float                 # seconds between the frames of the model's window

    def to_json(self) -> dict[str, Any]:
        return {"context": self.context, "image_size": list(self.image_size) if self.image_size else None,
                "feature_dim": self.feature_dim, "metres_per_unit": self.metres_per_unit,
                "frame_period_s": self.frame_period_s}


def navigator_spec(net: NavigationNet, cfg: dict[str, Any], metres_per_unit: float | None = None,
                   data_info: dict[str, Any] | None = None) -> NavigatorSpec:
    data = {**(cfg.get("data", {}) or {})}
    info = data_info or {}
    if not data.get("metric_waypoint_spacing") and info.get("metric_waypoint_spacing"):
        data["metric_waypoint_spacing"] = info["metric_waypoint_spacing"]  # recorded at training time
    size = data.get("image_size")
    stride = int(data.get("stride", 1) or 1)
    units = 1.0 if metres_per_unit is None else float(metres_per_unit)
    if data.get("normalize") and metres_per_unit is None:
        # GNM normalisation: one strided step ~ 1 unit (n2n.data.dataset._make_dataset)
        spacing = data.get("metric_waypoint_spacing")
        if not spacing:
            raise UserError("data.normalize is true but the run's config has no data.metric_waypoint_spacing, "
                            "so waypoints cannot be converted to metres; pass metres_per_unit= to Navigator")
        units = float(spacing) * stride
    return NavigatorSpec(context=int(net.context), image_size=(int(size[0]), int(size[1])) if size else None,
                         feature_dim=int(net.feature_dim) if net.streaming else 0, metres_per_unit=units,
                         # the training data's sample rate when recorded, else n2n's 2 Hz
                         frame_period_s=1.0 / info["sample_fps"] if info.get("sample_fps") else 0.5 * stride)
