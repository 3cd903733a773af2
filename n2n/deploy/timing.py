"""What every latency benchmark shares: a timed call, its median and p95, the matmul roof and
the machine's description."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch


@dataclass(frozen=True)
class Timing:
    median: float
    p95: float

    @classmethod
    def of(cls, samples_ms: Sequence[float]) -> Timing:
        a = np.asarray(samples_ms, float)
        return cls(float(np.median(a)), float(np.percentile(a, 95)))


def clock(fn: Callable[[], Any], device: torch.device) -> float:
    """Milliseconds of one call, the device synchronised on both sides."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t0) * 1e3


def matmul_roof(device: torch.device, size: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of a large fp32 matmul right now (best of `reps`): the roof on this machine, which
    need not be the one REFERENCE.md measured."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    best = float("inf")
    for _ in range(reps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * size ** 3 / best / 1e9


def cpu_model() -> str | None:
    """/proc/cpuinfo's model name (what `lscpu` shows), for the figures' hardware line."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def set_threads(threads: int | None) -> None:
    if threads:
        torch.set_num_threads(int(threads))


def check_steps(steps: int) -> None:
    from n2n.errors import UserError

    if steps < 1:
        raise UserError(f"--steps must be >= 1, got {steps}")


def load_average() -> list[float]:
    return list(os.getloadavg())
