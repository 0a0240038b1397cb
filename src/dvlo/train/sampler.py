"""A deterministic, resumable, shardable epoch order.

torch's DistributedSampler cannot start mid-epoch; resuming "exactly where it stopped" needs the same order and a
start offset. Each epoch's permutation depends only on (seed, epoch), so a resumed or re-sharded run sees the same
samples in the same order.
"""

from __future__ import annotations

import torch
from torch.utils.data import Sampler


class EpochSampler(Sampler[int]):
    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1, drop_last: bool = True):
        self.n, self.seed, self.rank, self.world = n, seed, rank, world
        # Every rank must run the same number of steps, or DDP's all-reduce hangs: trim to a multiple of world.
        self.per_rank = n // world if drop_last else -(-n // world)
        self.epoch = 0
        self.start = 0  # samples of this rank's share already consumed (resume)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        if len(perm) < self.per_rank * self.world:  # pad by wrapping so every rank has per_rank samples
            perm += perm[: self.per_rank * self.world - len(perm)]
        return perm[self.rank : self.per_rank * self.world : self.world]

    def __iter__(self):
        return iter(self.order()[self.start :])

    def __len__(self) -> int:
        return self.per_rank - self.start
