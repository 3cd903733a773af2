"""Renderer and generator speed: frames/s at 72x96 and 120x160 on one core, simulator steps/s,
and the wall time of generating the default dataset (8 episodes x 5 scenarios, 72x96).
Prints figures; asserts nothing about time.

    .venv/bin/python benchmarks/bench_render.py [--frames 400] [--workers 2] [--skip-dataset]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def bench_render(size: tuple[int, int], frames: int) -> float:
    from n2n.sim.camera import CameraModel
    from n2n.sim.expert import expert_action
    from n2n.sim.scenarios import make_episode
    from n2n.sim.world import SCENARIOS
    cam = CameraModel.default(size)
    eps = []
    for sc in SCENARIOS:          # mid-episode states: people and walls in view
        ep = make_episode(sc, 1)
        for _ in range(60):
            ep.step(*expert_action(ep))
        eps.append(ep)
        ep.render(cam)            # warm the per-camera caches
    t0 = time.process_time()
    for k in range(frames):
        eps[k % len(eps)].render(cam)
    return frames / (time.process_time() - t0)


def bench_steps(steps: int) -> tuple[float, float]:
    """(expert + crowd steps/s, crowd-only steps/s) over the five scenarios."""
    from n2n.sim.expert import expert_action
    from n2n.sim.scenarios import make_episode
    from n2n.sim.world import SCENARIOS
    t_all = t_crowd = 0.0
    n = 0
    for sc in SCENARIOS:
        ep = make_episode(sc, 2)
        for _ in range(steps // len(SCENARIOS)):
            t0 = time.process_time()
            v, w = expert_action(ep)
            t1 = time.process_time()
            ep.step(v, w)
            t2 = time.process_time()
            t_all += t2 - t0
            t_crowd += t2 - t1
            n += 1
    return n / t_all, n / t_crowd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--skip-dataset", action="store_true")
    args = ap.parse_args()
    for size in ((72, 96), (120, 160)):
        print(f"render {size[0]}x{size[1]}: {bench_render(size, args.frames):7.1f} frames/s (one core)")
    both, crowd = bench_steps(args.steps)
    print(f"simulation: {both:7.1f} steps/s with the expert, {crowd:7.1f} steps/s crowd + robot only")
    if args.skip_dataset:
        return
    from n2n.sim.synth import synthesize
    for workers in sorted({1, args.workers}):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = synthesize(Path(tmp) / "d", episodes_per_scenario=8, seed=0, image_size=(72, 96),
                           workers=workers, progress=False)
            dt = time.perf_counter() - t0
            print(f"default dataset (40 episodes, {s.frames} frames, 72x96), {workers} worker(s): "
                  f"{dt:5.1f} s wall; spacing {s.metric_waypoint_spacing:.3f} m")
            os.sync()


if __name__ == "__main__":
    main()
