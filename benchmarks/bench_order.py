"""Does a bench figure depend on what ran before it? One case timed alone beside the same case
timed right after other backends' steps, interleaved in one process.

    .venv/bin/python benchmarks/bench_order.py [--case gnm] [--after narrate2nav] [--backends onnx,onnx-int8]
        [--image-size 96 96] [--rounds 30] [--threads 2]

Each round times one ``--case`` eager step alone (after its own step), then one after a step of
each ``--after`` policy on each of ``--backends``: once with the sessions as n2n builds them
(spinning off) and once with ONNX Runtime's default spinning, as the bench built them before.
It prints the medians and the ratios after / alone; a ratio within the spread between rounds
(printed) is noise. It asserts nothing about time.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init only


def main(argv: list[str] | None = None) -> int:
    import numpy as np
    import torch

    import n2n.deploy.export as export
    from n2n.deploy.bench_policies import PolicyCase, _step_inputs, build_policy, parse_image_size
    from n2n.deploy.navigator import Navigator
    from n2n.deploy.timing import cpu_model, load_average, set_threads

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="gnm")
    p.add_argument("--after", default="narrate2nav")
    p.add_argument("--backends", default="onnx,onnx-int8")
    p.add_argument("--image-size", nargs=2, default=["96", "96"])
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    set_threads(args.threads)
    size = parse_image_size(args.image_size)

    def case(name: str) -> PolicyCase:
        net, cfg, hw = build_policy(name, size)
        return PolicyCase(name, net, cfg, hw, {}, {})

    target = case(args.case)
    target.navs["eager"] = Navigator(target.net, target.cfg)
    others = [case(n.strip()) for n in args.after.split(",")]
    backends = [b.strip() for b in args.backends.split(",")]
    spinning = {}
    for other in others:
        for b in backends:
            other.navs[b] = Navigator(other.net, other.cfg, backend=b)
    saved = dict(export.NO_SPINNING)
    export.NO_SPINNING.clear()   # ONNX Runtime's defaults: the sessions spin after a run
    try:
        for other in others:
            for b in backends:
                spinning[(other.name, b)] = Navigator(other.net, other.cfg, backend=b)
    finally:
        export.NO_SPINNING.update(saved)

    k = iter(range(10**9))

    def step(c: PolicyCase, nav: Navigator) -> None:
        frame, kw = _step_inputs(c, next(k))
        nav.step(frame, (2.0, 0.5), **kw)

    def timed(fn) -> float:
        t0 = time.perf_counter()
        fn()
        return (time.perf_counter() - t0) * 1e3

    mine = target.navs["eager"]
    pairs = [(target, mine), *((o, n) for o in others for n in o.navs.values()),
             *((next(o for o in others if o.name == name), n) for (name, _), n in spinning.items())]
    for c, nav in pairs:   # a full window first: the steady state
        for _ in range(nav.context + 3):
            step(c, nav)
    times: dict[str, list[float]] = {"alone": [], "after (spinning off)": [], "after (spinning on)": []}
    with torch.inference_mode():
        for _ in range(args.rounds):
            step(target, mine)
            times["alone"].append(timed(lambda: step(target, mine)))
            for other in others:
                for b in backends:
                    step(other, other.navs[b])
            times["after (spinning off)"].append(timed(lambda: step(target, mine)))
            for other in others:
                for b in backends:
                    step(other, spinning[(other.name, b)])
            times["after (spinning on)"].append(timed(lambda: step(target, mine)))
    alone = float(np.median(times["alone"]))
    q = np.percentile(times["alone"], [25, 75])
    print(f"{args.case} eager step, {size[0]}x{size[1]}, batch 1, {args.threads} threads, {args.rounds} rounds; "
          f"'after': right after one step of {args.after} on {','.join(backends)}")
    for name, t in times.items():
        m = float(np.median(t))
        print(f"  {name:<22} median {m:7.2f} ms   ratio to alone {m / alone:5.2f}")
    print(f"  spread of 'alone' between rounds: interquartile {q[0]:.2f}-{q[1]:.2f} ms "
          f"({q[0] / alone:.2f}-{q[1] / alone:.2f} of its median)")
    print(f"CPU {cpu_model()}, load average {load_average()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
