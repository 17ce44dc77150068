"""Global SIGReg: 2 CPU processes on gloo under DDP give the loss and gradients of 1 process on the
concatenated batch (and a per-rank SIGReg, what LeWM does, does not)."""

import socket

import torch
import torch.multiprocessing as mp
from einops import rearrange

from srwm.model.losses import sigreg
from srwm.train.sigreg_dist import GlobalSigReg

N, T, DIN, D = 8, 2, 5, 6


def _data():
    g = torch.Generator().manual_seed(0)
    return torch.randn(2 * N, T, DIN, generator=g)


def _net():
    torch.manual_seed(3)
    return torch.nn.Sequential(torch.nn.Linear(DIN, 16), torch.nn.Tanh(), torch.nn.Linear(16, D))


def _rank(rank, world, port, out):
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        net = torch.nn.parallel.DistributedDataParallel(_net())
        x = _data()[rank * N : (rank + 1) * N]
        reg = GlobalSigReg(num_projections=64, seed=5)
        reg.step = 7
        loss = reg(rearrange(net(x), "b t d -> t b d"))
        loss.backward()
        local = sigreg(rearrange(net(x), "b t d -> t b d"), 64, generator=reg.generator())
        out[rank] = {
            "loss": loss.detach().clone(),
            "local": local.detach().clone(),
            "grads": [p.grad.detach().clone() for p in net.parameters()],
        }
    finally:
        dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_global_sigreg_two_gloo_ranks_equal_one_process_on_the_concatenated_batch():
    torch.set_num_threads(1)
    net = _net()
    reg = GlobalSigReg(num_projections=64, seed=5)
    reg.step = 7
    ref = reg(rearrange(net(_data()), "b t d -> t b d"))  # no process group: plain SIGReg of the whole batch
    ref.backward()
    ref_grads = [p.grad for p in net.parameters()]

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        out = manager.dict()
        mp.start_processes(_rank, args=(2, _free_port(), out), nprocs=2, join=True, start_method="spawn")
        res = dict(out)
    for r in (0, 1):
        torch.testing.assert_close(res[r]["loss"], ref.detach(), atol=1e-6, rtol=1e-5)
        for g, gr in zip(res[r]["grads"], ref_grads):
            torch.testing.assert_close(g, gr, atol=1e-6, rtol=1e-5)
    # the per-rank statistic (what single-GPU SIGReg code computes under DDP) is a different loss
    assert not torch.allclose(res[0]["local"], ref.detach(), atol=1e-4)
