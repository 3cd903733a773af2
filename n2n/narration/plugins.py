"""The ``narrator`` plugin kind: what turns a frame with its future path into a narration.

A narrator is built with ``registry.build("narrator", name, **params)`` and has

- ``signature``: a short string naming what produced a narration (backend, model, prompt), kept
  in every line of ``narrations.jsonl`` so that a rerun resumes only its own work;
- ``narrate(frame: overlay.Frame) -> dict``: at least ``{"text": str}``; extra keys are kept.

It raises ``NarrationFailed`` when one sample cannot be narrated (recorded, the others go on) and
``UserError`` when none can (a wrong key, a dataset the backend cannot read).

Built-ins: ``template`` (the embedded simulator's ground-truth templates, n2n.sim.template_narration) and
``openai`` (any OpenAI-compatible chat-completions server, n2n.narration.vlm).
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from n2n.narration.overlay import Frame
from n2n.errors import UserError
from n2n.registry import register


class NarrationFailed(Exception):
    """One sample could not be narrated, after ``attempts`` tries."""

    def __init__(self, message: str, attempts: int = 1):
        super().__init__(message)
        self.attempts = attempts


@register("narrator", "template")
class TemplateNarrator:
    """What a VLM would say, written from the simulator's ground truth (embedded data only)."""

    signature: str  # names its output: "template", or with its noise and seed

    def __init__(self, noise: float = 0.0, seed: int = 0):
        if not 0.0 <= float(noise) <= 1.0:
            raise UserError(f"narrator template: noise is a probability in [0, 1], got {noise}")
        self.noise, self.seed = float(noise), int(seed)
        self.signature = "template" if (self.noise, self.seed) == (0.0, 0) else \
            f"template:noise={self.noise:g}:seed={self.seed}"
        self._records: dict[Path, Any] = {}
        self._lock = threading.Lock()

    def _record(self, traj_dir: Path) -> Any:
        from n2n.sim.synth import load_record
        with self._lock:
            if traj_dir not in self._records:
                if not (traj_dir / "scene.json").is_file() or not (traj_dir / "pedestrians.npz").is_file():
                    raise UserError(f"{traj_dir}: the template narrator reads the simulator's ground "
                                    f"truth (scene.json, pedestrians.npz), which only the embedded "
                                    f"dataset has; narrate real data with --narrator openai")
                self._records[traj_dir] = load_record(traj_dir)
            return self._records[traj_dir]

    def narrate(self, frame: Frame) -> dict[str, Any]:
        from n2n.sim.template_narration import narrate
        return narrate(self._record(frame.image_path.parent), frame.index, noise=self.noise, seed=self.seed)
