"""Barlow Twins under DDP: two gloo processes give the one-process loss on the concatenated batch."""
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from n2n.models.losses import BarlowTwinsLoss, gather_batch

WORLD = 2
SIZES = (3, 5)  # uneven per-rank batches (a last batch without drop_last)


def _data() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return torch.randn(sum(SIZES), 6, generator=g), torch.randn(sum(SIZES), 6, generator=g)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, port: int, out: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        z1, z2 = _data()
        lo, hi = sum(SIZES[:rank]), sum(SIZES[:rank + 1])
        a, b = z1[lo:hi].clone().requires_grad_(), z2[lo:hi].clone().requires_grad_()
        loss = BarlowTwinsLoss(lambd=0.0051)(a, b)
        loss.backward()
        out[rank] = (float(loss), a.grad.clone(), b.grad.clone(), tuple(gather_batch(a.detach()).shape))
    finally:
        dist.destroy_process_group()


def test_ddp_loss_equals_the_single_process_loss_on_the_global_batch():
    z1, z2 = _data()
    a, b = z1.clone().requires_grad_(), z2.clone().requires_grad_()
    ref = BarlowTwinsLoss(lambd=0.0051)(a, b)
    ref.backward()
    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_worker, args=(_free_port(), out), nprocs=WORLD, join=True)
        got = dict(out)
    lo = 0
    for rank, n in enumerate(SIZES):
        loss, ga, gb, gathered = got[rank]
        assert loss == pytest.approx(ref.item(), rel=1e-5)
        assert gathered == (sum(SIZES), 6)
        # the gather's backward sums the ranks' (identical) gradients; DDP's averaging divides by WORLD
        torch.testing.assert_close(ga / WORLD, a.grad[lo:lo + n], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(gb / WORLD, b.grad[lo:lo + n], rtol=1e-4, atol=1e-6)
        lo += n


def test_per_rank_loss_differs_from_the_global_one():
    """What the gather fixes: the mean of per-half losses is not the global loss."""
    z1, z2 = _data()
    loss = BarlowTwinsLoss()
    halves = [loss(z1[:SIZES[0]], z2[:SIZES[0]]), loss(z1[SIZES[0]:], z2[SIZES[0]:])]
    assert abs(float(sum(halves) / 2) - float(loss(z1, z2))) > 1e-3


def test_one_process_needs_no_process_group():
    z = torch.randn(4, 3)
    assert gather_batch(z) is z
