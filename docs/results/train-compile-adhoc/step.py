"""Experiment: eager vs torch.compile training step, small preset."""
import sys, time, os
import torch
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.data.pairs import OdometryPairs, AugmentConfig, PairingConfig
from dvlo.model import DVLO
from dvlo.model.config import DVLOConfig
from dvlo.train.trainer import PairCollate

mode = sys.argv[1]; steps = int(sys.argv[2]); threads = int(sys.argv[3]) if len(sys.argv) > 3 else 1
torch.set_num_threads(threads)
cfg = DVLOConfig.small()
seq = KittiOdometrySequence("/work/main/data/sim", "00")
pairs = OdometryPairs([seq], AugmentConfig(enabled=False), seed=0, pairing=PairingConfig(max_gap=2, reverse_probability=0.25))
collate = PairCollate(cfg)
batches = [collate([pairs[(8 * s + j) % len(pairs)] for j in range(8)]) for s in range(4)]
torch.manual_seed(0)
model = DVLO(cfg); model.train()
opt = torch.optim.Adam(model.param_groups(1e-4), lr=1e-4)
fwd = model
if mode != "eager":
    fwd = torch.compile(model, dynamic=False)
def step(b):
    out = fwd(b.source, b.target)
    loss, parts = model.compute_loss(out, b.T_gt)
    opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
    return loss.item()
t0 = time.perf_counter(); l = step(batches[0]); t1 = time.perf_counter()
print(f"{mode}: first step {t1-t0:.1f} s loss {l:.3f}", flush=True)
ts = []
for s in range(steps):
    t = time.perf_counter(); step(batches[s % len(batches)]); ts.append(time.perf_counter() - t)
    print(f"  step {s} {ts[-1]:.3f}", flush=True)
ts = sorted(ts[1:]); med = ts[len(ts)//2]
print(f"{mode}: median {med:.3f} s/step = {8/med:.2f} pairs/s")
