"""SIGReg over the GLOBAL batch across data-parallel ranks.

LeWM and stable-worldmodel compute SIGReg per rank, so under DDP each rank tests
its own slice of the batch against N(0, 1) (le-wm issue #27). Here every rank
gathers all ranks' embeddings with ``torch.distributed.nn.functional.all_gather``
(which carries gradients back to their rank) and draws the SAME projection
directions from a generator seeded by (seed, step), so every rank computes the
identical statistic of the concatenated batch.

Gradient bookkeeping: every rank backpropagates the same global loss, and the
all_gather backward sums those W copies into each rank's slice (W x dL/dx_r);
DDP then averages parameter gradients over the W ranks, which gives exactly
dL/dtheta of the global statistic (tested against one process on the
concatenated batch in ``tests/test_train_distributed.py``).
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from srwm.model.losses import sigreg


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def gather_batch(x: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Concatenate ``x`` from every rank along ``dim`` (rank order), keeping gradients; identity on 1 rank."""
    if world_size() == 1:
        return x
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(x.contiguous()), dim=dim)


class GlobalSigReg:
    """Callable (T, N_local, D) -> scalar SIGReg of the (T, N_global, D) gathered embeddings.

    ``step`` is set by the trainer before each forward; directions are drawn on the CPU from
    ``seed * 1_000_003 + step`` so they are identical on every rank and device.
    """

    def __init__(self, num_projections: int = 1024, seed: int = 0):
        self.num_projections = num_projections
        self.seed = seed
        self.step = 0

    def generator(self) -> torch.Generator:
        return torch.Generator().manual_seed(int(self.seed) * 1_000_003 + int(self.step))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return sigreg(gather_batch(x.float(), dim=1), self.num_projections, generator=self.generator())
