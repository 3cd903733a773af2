"""n2n's deployed step of each baseline beside the published code's, side by side in one process.

    .venv/bin/python benchmarks/bench_published.py VISUALNAV_TRANSFORMER [--diffusion-policy DIR]
        [--rounds 30] [--threads 2] [--student-backends eager,onnx] [--no-student] [--gnm-variants]

VISUALNAV_TRANSFORMER is a checkout of github.com/robodhruv/visualnav-transformer (its
``train/`` goes on ``sys.path``); NoMaD's noise network is ``diffusion_policy``'s
ConditionalUnet1D (github.com/real-stanford/diffusion_policy, ``--diffusion-policy``; NoMaD is
left out without it). Neither is copied into n2n; the published models need efficientnet_pytorch,
diffusers, einops and torchvision in the environment that runs this.

Each baseline at its published config (train/config/{gnm,vint,nomad}.yaml) and input size
(GNM and ViNT 64x85, NoMaD 96x96), batch 1, random weights, ``--threads`` threads:

* published: the network's forward on ready tensors, as deployment/src/navigate.py calls it
  each step (GNM and ViNT: ``model(obs, goal)`` over the whole stacked window; NoMaD: the
  vision encoder and distance head, then 10 DDPM steps over ``num_samples`` noise samples and
  the cumulative sum). Its image transforms (PIL -> tensor -> normalise, every frame every step)
  are left out, which favours the published side;
* n2n: one ``Navigator.step`` from a uint8 frame (preprocessing included), the ``eager`` backend
  (the default): GNM re-encodes its stacked window, ViNT and NoMaD stream.

Every round times each case once in a fresh random order (``round_orders``, as ``n2n bench``).
It prints medians, n2n / published (below 1: n2n faster) and each step's share of the fp32
matmul roof (benchmarks/bench_train.py's ``matmul_roof``, before and after). Then Narrate2Nav's
paper Student at 96x96 and 224x224, streaming, on its best of ``--student-backends``, beside the
baselines. ``--gnm-variants`` instead times GNM's net variant by variant beside the published
forward (where the step goes). It asserts nothing about time.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("HF_HUB_OFFLINE", "1")   # random init only: never wait on a hub
HERE = Path(__file__).resolve().parent


@dataclass
class Case:
    name: str
    run: Callable[[], Any]
    gflop: float = float("nan")
    params: int = 0
    times: list[float] = field(default_factory=list)

    @property
    def median(self) -> float:
        return statistics.median(self.times)


def published_models(repo: Path, diffusion_policy: Path | None, samples: list[int]) -> dict[str, Case]:
    """The published networks and their per-step calls, keyed gnm / vint / nomad-<k>sample(s)."""
    import numpy as np
    import torch

    sys.path.insert(0, str(repo / "train"))
    if diffusion_policy is not None:
        sys.path.insert(0, str(diffusion_policy))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # torchvision's ConvNormActivation notice
        from vint_train.models.gnm.gnm import GNM
        from vint_train.models.vint.vint import ViNT

    g = torch.Generator().manual_seed(0)
    out: dict[str, Case] = {}
    # train/config/gnm.yaml and vint.yaml: context 5 (6 frames), 64x85, 5 waypoints with angles
    obs, goal = torch.randn(1, 18, 64, 85, generator=g), torch.randn(1, 3, 64, 85, generator=g)
    gnm = GNM(5, 5, True, 1024, 1024).eval()
    out["gnm"] = Case("gnm", lambda: gnm(obs, goal), params=_count(gnm))
    vint = ViNT(5, 5, True, "efficientnet-b0", 512, mha_num_attention_heads=4, mha_num_attention_layers=4,
                mha_ff_dim_factor=4).eval()
    out["vint"] = Case("vint", lambda: vint(obs, goal), params=_count(vint))
    if diffusion_policy is None:
        return out
    from diffusers import DDPMScheduler
    from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D
    from vint_train.models.nomad.nomad import DenseNetwork
    from vint_train.models.nomad.nomad_vint import NoMaD_ViNT, replace_bn_with_gn

    # train/config/nomad.yaml: context 3 (4 frames), 96x96, 256-d, 8 waypoints, 10 diffusion steps
    encoder = replace_bn_with_gn(NoMaD_ViNT(obs_encoding_size=256, context_size=3, mha_num_attention_heads=4,
                                            mha_num_attention_layers=4, mha_ff_dim_factor=4)).eval()
    noise_net = ConditionalUnet1D(input_dim=2, global_cond_dim=256, down_dims=[64, 128, 256],
                                  cond_predict_scale=False).eval()
    dist_net = DenseNetwork(256).eval()
    scheduler = DDPMScheduler(num_train_timesteps=10, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                              prediction_type="epsilon")
    n_obs, n_goal = torch.randn(1, 12, 96, 96, generator=g), torch.randn(1, 3, 96, 96, generator=g)
    mask = torch.zeros(1).long()   # goal-conditioned, as navigate.py steps toward a subgoal

    def nomad_step(k: int) -> Any:
        cond = encoder(n_obs, n_goal, input_goal_mask=mask)
        dist_net(cond)
        cond = cond.repeat(k, 1)
        action = torch.randn((k, 8, 2))
        scheduler.set_timesteps(10)
        for t in scheduler.timesteps[:]:
            action = scheduler.step(model_output=noise_net(sample=action, timestep=t, global_cond=cond),
                                    timestep=t, sample=action).prev_sample
        return np.cumsum(action.reshape(k, -1, 2).numpy(), axis=1)   # navigate.py's get_action

    params = _count(encoder) + _count(noise_net) + _count(dist_net)
    for k in samples:
        name = "nomad" if k == 8 else f"nomad-{k}sample"
        out[name] = Case(name, lambda k=k: nomad_step(k), params=params)
    return out


def _count(module: Any) -> int:
    return sum(p.numel() for p in module.parameters())


def n2n_case(name: str, size: tuple[int, int] | None, backend: str = "eager") -> tuple[Case, Any]:
    """n2n's Navigator step of a bench key (its published size where ``size`` is None)."""
    from n2n.deploy.bench_policies import PolicyCase, _step_inputs, build_policy
    from n2n.deploy.navigator import Navigator
    from n2n.models.networks import count_parameters

    net, cfg, hw = build_policy(name, size)
    pc = PolicyCase(name, net, cfg, hw, {}, {})
    nav = Navigator(net, cfg, backend=backend)
    counter = iter(range(10**9))

    def step() -> Any:
        frame, kw = _step_inputs(pc, next(counter))
        return nav.step(frame, (2.0, 0.5), **kw)

    for _ in range(nav.context + 1):   # a full window: the steady state
        step()
    return Case(f"n2n {name}" + (f" ({backend})" if backend != "eager" else ""), step,
                params=int(count_parameters(net)["total"])), (nav, pc)


def gnm_variants(published: Case) -> list[Case]:
    """Where n2n's GNM step goes against the published forward: the net alone on the same window
    (NCHW, unfolded: the network as it trains), with its BatchNorms folded, NHWC, both (the
    deployed copy), and the whole Navigator step (preprocessing, window stacking, goal image)."""
    import copy

    import torch

    from n2n.models.baselines.common import fold_batch_norms
    from n2n.models.navnet import Observation

    ours, (nav, pc) = n2n_case("gnm", None)
    net = pc.net.eval()
    g = torch.Generator().manual_seed(0)
    obs = Observation(frames=torch.randint(0, 256, (1, 6, 3, 64, 85), generator=g, dtype=torch.uint8),
                      goal_image=torch.randint(0, 256, (1, 3, 64, 85), generator=g, dtype=torch.uint8))
    folded = copy.deepcopy(net)
    folded.obs_encoder, folded.goal_encoder = fold_batch_norms(net.obs_encoder), fold_batch_norms(net.goal_encoder)
    nhwc = copy.deepcopy(net).to(memory_format=torch.channels_last)
    both = nav.net   # the Navigator's eager network: net.for_inference()
    return [published, Case("net as trained (NCHW)", lambda: net.heads(obs)),
            Case("BatchNorms folded", lambda: folded.heads(obs)), Case("NHWC", lambda: nhwc.heads(obs)),
            Case("folded + NHWC (deployed)", lambda: both.heads(obs)), Case("Navigator.step (deployed)", ours.run)]


def flops_of(fn: Callable[[], Any]) -> float:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        fn()
    return counter.get_total_flops() / 1e9


def time_interleaved(cases: list[Case], rounds: int, warmup: int = 3) -> None:
    import torch

    from n2n.deploy.bench_policies import round_orders

    with torch.inference_mode():
        for case in cases:
            for _ in range(warmup):
                case.run()
        for order in round_orders(len(cases), rounds):
            for j in order:
                t0 = time.perf_counter()
                cases[j].run()
                cases[j].times.append((time.perf_counter() - t0) * 1e3)


def main(argv: list[str] | None = None) -> int:
    import torch

    sys.path.insert(0, str(HERE))
    from bench_train import matmul_roof
    from n2n.deploy.bench_policies import step_gflops
    from n2n.deploy.timing import cpu_model, load_average, set_threads

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("repo", type=Path, help="a visualnav-transformer checkout")
    p.add_argument("--diffusion-policy", type=Path, default=None, help="a diffusion_policy checkout (NoMaD)")
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--student-backends", default="eager,onnx")
    p.add_argument("--no-student", action="store_true")
    p.add_argument("--gnm-variants", action="store_true", help="only GNM: where its step goes, variant by variant")
    args = p.parse_args(argv)
    if not (args.repo / "train" / "vint_train" / "models").is_dir():
        print(f"bench_published: {args.repo} is not a visualnav-transformer checkout (no train/vint_train/models)",
              file=sys.stderr)
        return 2
    set_threads(args.threads)
    load0 = load_average()[0]
    roof = [matmul_roof(args.threads)]
    published = published_models(args.repo, args.diffusion_policy, [8, 1])
    if args.gnm_variants:
        variants = gnm_variants(published["gnm"])
        time_interleaved(variants, args.rounds)
        print(f"GNM at 64x85, batch 1, {args.threads} threads, {args.rounds} interleaved rounds; CPU {cpu_model()}; "
              f"load average {load0:.2f} at the start, {load_average()[0]:.2f} at the end")
        for c in variants:
            print(f"  {c.name:<28} {c.median:8.2f} ms   {c.median / variants[0].median:5.2f}x published")
        return 0
    pairs: list[tuple[Case, Case]] = []
    for name, pub in published.items():
        ours, (nav, pc) = n2n_case(name, None)
        pub.gflop, ours.gflop = flops_of(pub.run), step_gflops(nav, pc)
        pairs.append((pub, ours))
    cases = [c for pair in pairs for c in pair]
    time_interleaved(cases, args.rounds)
    roof.append(matmul_roof(args.threads))

    def share(c: Case, roofs: list[float]) -> str:   # of the mean of the roofs measured around it
        return f"{c.gflop / (c.median / 1e3) / statistics.mean(roofs):6.1%}"

    print(f"batch 1, random weights, {args.threads} threads, {args.rounds} interleaved rounds; "
          f"CPU {cpu_model()}; load average {load0:.2f} at the start, {load_average()[0]:.2f} after the baselines; "
          f"fp32 matmul roof {roof[0]:.0f} / {roof[1]:.0f} GFLOP/s (before / after)", flush=True)
    print(f"{'policy':<16} {'params pub / n2n':>18} {'GFLOP pub / n2n':>16} {'published ms':>13} {'n2n ms':>8} "
          f"{'n2n/pub':>8} {'roof pub':>9} {'roof n2n':>9}")
    for pub, ours in pairs:
        print(f"{pub.name:<16} {pub.params / 1e6:8.2f}M/{ours.params / 1e6:6.2f}M {pub.gflop:7.3f}/{ours.gflop:7.3f} "
              f"{pub.median:13.2f} {ours.median:8.2f} {ours.median / pub.median:8.2f} {share(pub, roof):>9} "
              f"{share(ours, roof):>9}", flush=True)
    if any(p.name == "nomad" for p, _ in pairs):
        print("  nomad: navigate.py denoises 8 samples and steers by the first; n2n's NoMaD (sample_choice "
              "'first') denoises only the one it uses")
    if args.no_student:
        return 0
    for size in ((96, 96), (224, 224)):
        row = []
        for backend in (b.strip() for b in args.student_backends.split(",")):
            case, (nav, pc) = n2n_case("narrate2nav", size, backend)
            case.gflop = step_gflops(eager_navigator(nav), pc)
            row.append(case)
        before = matmul_roof(args.threads)
        time_interleaved(row, max(5, args.rounds // 2))
        roofs = [before, matmul_roof(args.threads)]
        best = min(row, key=lambda c: c.median)
        timed = ", ".join(f"{c.name.removeprefix('n2n narrate2nav').strip(' ()') or 'eager'} {c.median:.1f} ms" for c in row)
        print(f"paper Student, streaming, {size[0]}x{size[1]}: best {best.name} {best.median:.2f} ms ({timed}), "
              f"{best.gflop:.2f} GFLOP, {share(best, roofs).strip()} of roof ({roofs[0]:.0f} / {roofs[1]:.0f} GFLOP/s); "
              f"load average {load_average()[0]:.2f}")
        print("  beside the baselines above: " + "; ".join(
            f"{ours.name.removeprefix('n2n ')} {ours.median:.2f} ms (Student / it {best.median / ours.median:.2f})"
            for _, ours in pairs), flush=True)
    return 0


def eager_navigator(nav: Any) -> Any:
    """FLOPs are counted on the PyTorch network: an eager Navigator over the same net."""
    from n2n.deploy.navigator import Navigator

    return nav if nav.backend == "eager" else Navigator(nav.net, nav.cfg)


if __name__ == "__main__":
    sys.exit(main())
