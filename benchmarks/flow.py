"""Training and inference time per pair of the scene-flow network, DVLO fusion vs CamLiFlow-like fusion.

    .venv/bin/python benchmarks/flow.py                          # CPU, small config, synthetic 376×1241 pairs
    .venv/bin/python benchmarks/flow.py --config paper --iters 2 # the spec's size (8192 points), inference only
    .venv/bin/python benchmarks/flow.py --data /tmp/simflow      # simulated pairs (`dvlo simulate --with-flow`)
    .venv/bin/python benchmarks/flow.py --device cuda            # GPU, synchronised timings

Per fusion, batch `--batch` (default 2), after one warm-up step:
- train step: network forward + multi-scale loss + backward + AdamW step, per pair (median over --iters);
- inference: `NetworkFlowPredictor` on one sample (resize, pad, FPS, forward, outputs at full size), per pair;
- data: FPS + collate time per pair (runs in the DataLoader workers in training);
- process CPU time per pair beside the wall time (a busy shared machine disturbs it less);
- parameter count.
Timings on a shared machine are noisy: the table names the machine, the threads and the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dvlo.machine import cpu_name

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


def synthetic_pairs(n_pairs: int, n_points: int, h: int = 376, w: int = 1241, seed: int = 0):
    """KITTI-sized image pairs and random visible points with a rigid forward motion (timing only)."""
    from dvlo.flow.sample import FlowSample

    r = np.random.default_rng(seed)
    K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1.0]])
    out = []
    for i in range(n_pairs):
        u, v, z = r.uniform(0, w - 1, n_points), r.uniform(0, h - 1, n_points), r.uniform(3, 35, n_points)
        pc1 = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1).astype(np.float32)
        flow3d = np.tile(np.float32([0.0, 0.0, -1.0]), (n_points, 1))
        img = r.integers(0, 256, (h, w, 3), dtype=np.uint8)
        out.append(FlowSample(f"syn/{i}", img, np.roll(img, 3, 1), pc1, pc1 + flow3d, flow3d,
                              np.zeros(n_points, bool), np.zeros((h, w, 2), np.float32), np.ones((h, w), bool),
                              np.zeros((h, w), bool), K))
    return out




def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device):
    sync(device)
    t, c = time.perf_counter(), time.process_time()
    fn()
    sync(device)
    return time.perf_counter() - t, time.process_time() - c


def bench(fusion: str, args, samples, device) -> dict:
    from dvlo.flow.config import PRESETS
    from dvlo.flow.loss import flow_loss
    from dvlo.flow.network import FlowCollate, SceneFlowNet
    from dvlo.flow.predictor import NetworkFlowPredictor

    cfg = PRESETS[args.config]().model_copy(update={"fusion": fusion})
    torch.manual_seed(0)
    net = SceneFlowNet(cfg).to(device)
    collate = FlowCollate(cfg)
    b = args.batch
    row = {"fusion": fusion, "params": sum(p.numel() for p in net.parameters())}
    batch = samples[:b]
    data_t, _ = timed(lambda: collate(batch), device)
    row["data_ms"] = 1e3 * data_t / b
    x = collate(batch).to(device)
    if not args.no_train:
        groups = net.param_groups()
        opt = torch.optim.AdamW([{"params": groups["2d"], "lr": 5e-4}, {"params": groups["3d"], "lr": 1e-3}],
                                weight_decay=1e-6)

        def step():
            loss, _ = flow_loss(net(x), x, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 20.0)
            opt.step()

        step()  # warm-up
        times = [timed(step, device) for _ in range(args.iters)]
        row["train_ms"] = 1e3 * statistics.median(t for t, _ in times) / b
        row["train_cpu_ms"] = 1e3 * statistics.median(c for _, c in times) / b
    net.eval()
    pred = NetworkFlowPredictor(net, device)
    pred(samples[0])  # warm-up
    times = [timed(lambda: pred(samples[i % len(samples)]), device) for i in range(args.iters)]
    row["infer_ms"] = 1e3 * statistics.median(t for t, _ in times)
    row["infer_cpu_ms"] = 1e3 * statistics.median(c for _, c in times)
    if device.type == "cuda":
        row["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="small", choices=["small", "paper"])
    ap.add_argument("--data", type=Path, help="simulated flow root (sim format); default: synthetic pairs")
    ap.add_argument("--sequence", default="01")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-train", action="store_true", help="inference only")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    from dvlo.flow.config import PRESETS

    n_points = PRESETS[args.config]().n_points
    if args.data:
        from dvlo.flow.sample import SamplingConfig
        from dvlo.flow.sim import SimFlowConfig, SimFlowDataset

        ds = SimFlowDataset(args.data, [args.sequence], SimFlowConfig(sampling=SamplingConfig(n_points=n_points)))
        samples = [ds[i] for i in range(max(args.batch, 2))]
        source = f"sim {args.data} seq {args.sequence}"
    else:
        samples = synthetic_pairs(max(args.batch, 2), n_points)
        source = "synthetic 376x1241 pairs"
    rows = [bench(f, args, samples, device) for f in ("dvlo", "camliflow")]

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"scene-flow network timing: config {args.config} ({n_points} points), {source}, batch {args.batch}, "
          f"median of {args.iters}")
    print(f"machine: {platform.machine()} {cpu_name()}, {os.cpu_count()} CPUs, torch "
          f"{torch.__version__}, threads {torch.get_num_threads()}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f", load average {load:.1f}")
    cols = ["fusion", "params", "data_ms", "train_ms", "train_cpu_ms", "infer_ms", "infer_cpu_ms", "cuda_peak_mb"]
    cols = [c for c in cols if any(c in r for r in rows)]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = [r["fusion"]] + [f"{r[c]:,}" if isinstance(r.get(c), int) else (f"{r[c]:.0f}" if c in r else "-")
                                 for c in cols[1:]]
        print("| " + " | ".join(cells) + " |")
    print("(ms per pair; train = forward + loss + backward + AdamW step; infer = predictor on one sample at full "
          "image size, including its FPS)")


if __name__ == "__main__":
    main()
