"""Where a training step's time goes: the forward of each part of the network, the rest of the forward, and the
backward, on real pairs of a sequence, as a table; and beside it what the loader's worker does for a batch.

    .venv/bin/python benchmarks/step_parts.py --data data/sim --sequence 07 --checkpoint src/dvlo/assets/dvlo.pt
    .venv/bin/python benchmarks/step_parts.py --data data/sim --sequence 07 --config paper --batch-size 2 --json OUT

One step is `model(source, target)`, the paper's loss and its backward, in training mode, with denormals flushed as
`dvlo train` runs it. A part's time is wall time between forward hooks on its modules (one thread: the hooks add a
few microseconds a call), and the range image's the time of its function; "rest of the forward" is the forward's
time less the parts' (the glue between them). The first `--warmup` steps are not counted; each column is the
median over `--steps`.

The loader's rows are the trainer's data path (`OdometryPairs` with the paper's augmentation, `PairCollate`) in this
one process: reading and pairing the batch's frames, then collating it (padding, images, range images). With
`--workers 1` they run in a worker beside the step, so a step faster than them waits for its batch. For the step's
own rows the batch's range images are dropped, so that the network makes (and the table times) them.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch


def parts_of(model) -> dict[str, list[torch.nn.Module]]:
    """The network's parts, in the order of the paper's figure -> their modules (a part a fuser-less config lacks
    is left out)."""
    parts = {
        "point branch": list(model.point_branch.levels),
        "image branch": [model.image_branch] if model.fused else [],
        "Local Fusers": list(model.local_fusers),
        "Global Fusers": list(model.global_fusers),
        "cost volume (l2)": [model.cost_volume],
        "coarse pose (l3)": [model.coarse_embedding, model.coarse_mask, model.coarse_head],
        "refinement (l2, l1, l0)": list(model.refinement),
    }
    return {name: mods for name, mods in parts.items() if mods}


class PartClock:
    """Wall seconds inside each part since the last `take` (the parts do not nest)."""

    def __init__(self, parts: dict[str, list[torch.nn.Module]]) -> None:
        self.seconds = dict.fromkeys(parts, 0.0)
        self._start = 0.0
        for name, mods in parts.items():
            for m in mods:
                m.register_forward_pre_hook(self._enter)
                m.register_forward_hook(self._leaver(name))

    def _enter(self, mod, inputs) -> None:
        self._start = time.perf_counter()

    def _leaver(self, name: str):
        def leave(mod, inputs, output) -> None:  # returns None: the output is kept
            self.seconds[name] += time.perf_counter() - self._start
        return leave

    def wrap(self, owner, attr: str, name: str) -> None:
        """Also time the function `owner.attr` (a stage that is no module), as the part `name`."""
        fn = getattr(owner, attr)
        self.seconds[name] = 0.0

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            self.seconds[name] += time.perf_counter() - t0
            return out
        setattr(owner, attr, timed)

    def take(self) -> dict[str, float]:
        out, self.seconds = self.seconds, dict.fromkeys(self.seconds, 0.0)
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="KITTI odometry root")
    ap.add_argument("--sequence", default="07")
    ap.add_argument("--checkpoint", default=None, help="weights (trained ones make denormals); default: fresh")
    ap.add_argument("--config", default="small", help="paper or small, for fresh weights")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from dataclasses import replace

    from dvlo.checkpoint import load_checkpoint
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.data.pairs import AugmentConfig, OdometryPairs
    from dvlo.machine import denormals_flushed, machine_description
    from dvlo.model import DVLO
    from dvlo.train.trainer import PairCollate, resolve_model_config

    if args.checkpoint:
        model = load_checkpoint(args.checkpoint)[0]
    else:
        torch.manual_seed(0)
        model = DVLO(resolve_model_config(args.config))
    model.train()
    B = args.batch_size
    pairs = OdometryPairs([KittiOdometrySequence(args.data, args.sequence)], AugmentConfig())
    collate = PairCollate(model.config)
    loader = []  # (load s, collate s) per batch
    for step in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        samples = [pairs[(step * B + b) % len(pairs)] for b in range(B)]
        t1 = time.perf_counter()
        batch = collate(samples)
        loader.append((t1 - t0, time.perf_counter() - t1))
    loader = loader[args.warmup:]
    source, target, T_gt = replace(batch.source, grid=None), replace(batch.target, grid=None), batch.T_gt

    import dvlo.model.dvlo as network

    clock = PartClock(parts_of(model))
    clock.wrap(network, "_range_image", "range image (§1)")
    rows = []
    with denormals_flushed():
        for step in range(args.warmup + args.steps):
            clock.take()
            t0 = time.perf_counter()
            out = model(source, target)
            t1 = time.perf_counter()
            loss, _ = model.compute_loss(out, T_gt)
            loss.backward()
            t2 = time.perf_counter()
            model.zero_grad(set_to_none=True)
            parts = clock.take()
            if step >= args.warmup:
                rows.append({**parts, "rest of the forward": (t1 - t0) - sum(parts.values()), "forward": t1 - t0,
                             "loss and backward": t2 - t1})
    median = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    step_s = median["forward"] + median["loss and backward"]
    weights = args.checkpoint or f"fresh {args.config} weights"
    print(f"Training step of {weights}, batch {B} of {args.data} {args.sequence}, {args.threads} thread(s), "
          f"{args.steps} steps after {args.warmup}; "
          f"{machine_description()}; median s:\n")
    print("| part | s | share of the step |\n|---|---|---|")
    for k, v in median.items():
        print(f"| {k} | {v:.3f} | {100 * v / step_s:.0f} % |")
    load = {"loading the pairs": statistics.median(x[0] for x in loader),
            "collating (padding, images, range images)": statistics.median(x[1] for x in loader)}
    print("\nThe loader, in one process, for a batch (median s):\n\n| stage | s | share of the step |\n|---|---|---|")
    for k, v in load.items():
        print(f"| {k} | {v:.3f} | {100 * v / step_s:.0f} % |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "median_s": median, "loader_median_s": load, "steps": rows, "loader": loader, "batch_size": B,
            "threads": args.threads,
            "checkpoint": args.checkpoint, "config": None if args.checkpoint else args.config,
            "data": f"{args.data} {args.sequence}", "machine": machine_description(),
            "python": platform.python_version(), "torch": torch.__version__}, indent=2) + "\n")


if __name__ == "__main__":
    main()
