"""Run under torchrun by test_train.py: a few DDP steps, then every rank writes its own weights."""

import sys
from pathlib import Path

import torch
import torch.distributed as dist

from dvlo.train.config import TrainConfig
from dvlo.train.trainer import Trainer

data, out = sys.argv[1], Path(sys.argv[2])
cfg = TrainConfig(data=data, train=["00"], val=[], model="small", epochs=1, batch_size=1, workers=0, max_steps=2,
                  log_every_steps=1)
trainer = Trainer(cfg, out, device="cpu", progress=False)
rank = trainer.dist.rank
assert trainer.dist.world == 2, trainer.dist
# fit() tears the process group down; keep the weights to write afterwards.
trainer.fit()
torch.save(trainer.model.state_dict(), out / f"rank{rank}.pt")
assert not dist.is_initialized()
