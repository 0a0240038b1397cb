"""Streaming latency of this checkout against another git revision, alternated, for speed work on a noisy host.

    .venv/bin/python benchmarks/compare_revisions.py --base 2a21c65            # paper config, 1 thread, 4 rounds
    .venv/bin/python benchmarks/compare_revisions.py --base HEAD~1 --config small --threads 2 --rounds 6
    .venv/bin/python benchmarks/compare_revisions.py --base 2a21c65 --config small --mode train   # training steps
    .venv/bin/python benchmarks/compare_revisions.py --base HEAD~1 --mode fusers --local-fusion attention

The base revision is checked out into a temporary git worktree. Each round runs one child process per tree
(PYTHONPATH = that tree's src), base first, on the same real frames of drive 0013 (replayed 0 1 2 3 4 3 2 1 …, 3
warm-up and 13 timed `Odometry.step` calls, freshly initialised weights with seed 0), so a slow spell of a shared
host hits both sides alike. The table gives each tree's median over rounds of the per-round median, as process CPU
time per frame (all threads summed: less disturbed by other jobs than wall time) and as wall time, and the ratio of
this checkout to the base. It also checks that both trees predict the same poses. `--mode train` times instead one
optimiser step (forward, loss, backward, Adam) on a batch of two pairs in training mode, and compares the losses.
`--mode fusers` times the four Local Fusers alone (eval, no grad) on the inputs each frame gave them while it was
streamed, and compares the sums of their outputs. Both trees run with glibc keeping freed memory, as the `dvlo`
command runs (`--malloc default`: glibc's own thresholds), set through glibc's environment so any revision gets it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RAW_DATE = REPO / "data" / "kitti" / "raw-mini" / "2011_09_26"
DRIVE = "2011_09_26_drive_0013_sync"
ORDER = [0, 1, 2, 3, 4, 3, 2, 1] * 2
WARMUP = 3


@contextmanager
def revision_tree(rev: str):
    """A temporary detached git worktree of `rev` -> its path; removed afterwards. (Also train_throughput.py's.)"""
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), rev],
                       capture_output=True, check=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], capture_output=True)


def child(config: str, threads: int, mode: str, local_fusion: str, finest_level: int) -> None:
    """Time one tree (whichever dvlo is importable) and print one JSON line."""
    import torch

    from dvlo.data.kitti_raw import KittiRawDrive
    from dvlo.model import DVLO
    from dvlo.model.config import PRESETS

    torch.set_num_threads(threads)
    drive = KittiRawDrive(RAW_DATE, DRIVE)
    scans = [drive.scan(i) for i in range(5)]
    images = [drive.image(i) for i in range(5)]
    torch.manual_seed(0)
    model = DVLO(PRESETS[config](local_fusion=local_fusion))
    steps = {"stream": _stream_step, "train": _train_step, "fusers": _fuser_step}
    step = steps[mode](model, drive, scans, images, finest_level)
    cpu, wall, outputs = [], [], []
    for n, i in enumerate(ORDER):
        c0, w0 = time.process_time(), time.perf_counter()
        outputs.append(step(i))
        if n >= WARMUP:
            cpu.append(1000 * (time.process_time() - c0))
            wall.append(1000 * (time.perf_counter() - w0))
    print(json.dumps({"cpu": statistics.median(cpu), "wall": statistics.median(wall), "outputs": outputs}))


def _stream_step(model, drive, scans, images, finest_level):
    """`Odometry.step` of frame i -> its pose."""
    from dvlo.odometry import Odometry

    odo = Odometry(model, drive.calib, "cpu", finest_level)
    return lambda i: odo.step(scans[i], images[i]).tolist()


def _fuser_step(model, drive, scans, images, finest_level):
    """The four Local Fusers on the inputs frame i gave them while streamed -> the sum of their outputs."""
    import torch

    from dvlo.odometry import Odometry

    inputs, frame = {}, [0]

    def keep(level: int):
        def hook(mod, inp, out) -> None:  # returns None: a forward hook's return value would replace the output
            inputs[(frame[0], level)] = inp

        return hook

    hooks = [fuser.register_forward_hook(keep(level)) for level, fuser in enumerate(model.local_fusers)]
    odo = Odometry(model, drive.calib, "cpu")
    for i in range(len(scans)):  # every frame is encoded once, when it arrives
        frame[0] = i
        odo.step(scans[i], images[i])
    for h in hooks:
        h.remove()

    @torch.no_grad()
    def step(i: int) -> float:
        return sum(float(fuser(*inputs[(i, level)]).sum()) for level, fuser in enumerate(model.local_fusers))

    return step


def _train_step(model, drive, scans, images, finest_level):
    """One optimiser step on the batch of the pairs (i, i−1) and (i−1, i) -> its loss (no augmentation)."""
    import torch

    from dvlo.model.inputs import batch_frames

    opt = torch.optim.Adam(model.param_groups(1e-4), lr=1e-3)
    model.train()

    def step(i: int) -> float:
        j = i - 1 if i > 0 else 1
        src = batch_frames([scans[i], scans[j]], [images[i], images[j]], drive.calib, model.config)
        tgt = batch_frames([scans[j], scans[i]], [images[j], images[i]], drive.calib, model.config)
        T = torch.eye(4).expand(2, 4, 4)  # the loss value does not matter here, only its cost
        loss, _ = model.compute_loss(model(src, tgt), T)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    return step


def run_child(tree: Path, config: str, threads: int, mode: str, local_fusion: str, finest_level: int,
              keep_memory: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree / "src"), "OMP_NUM_THREADS": str(threads)}
    if keep_memory:  # what dvlo.machine.keep_freed_memory sets, as glibc's environment tunables (any revision)
        from dvlo.machine import KEEP_FREED_BYTES

        env.update(MALLOC_MMAP_THRESHOLD_=str(KEEP_FREED_BYTES), MALLOC_TRIM_THRESHOLD_=str(KEEP_FREED_BYTES))
    cmd = [sys.executable, __file__, "--child", "--config", config, "--threads", str(threads), "--mode", mode,
           "--local-fusion", local_fusion, "--finest-level", str(finest_level)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", help="git revision to compare against (required unless --child)")
    ap.add_argument("--config", choices=("paper", "small"), default="paper")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--mode", choices=("stream", "train", "fusers"), default="stream",
                    help="stream: Odometry.step per frame; train: one optimiser step on a batch of 2 pairs; "
                         "fusers: the four Local Fusers alone on one frame's inputs")
    ap.add_argument("--local-fusion", choices=("cluster", "attention", "conv"), default="cluster",
                    help="the model's Local Fuser (default: the paper's cluster)")
    ap.add_argument("--finest-level", type=int, default=0,
                    help="stream mode: stop the refinement at this level (the early exit of `dvlo odometry`)")
    ap.add_argument("--malloc", choices=("keep", "default"), default="keep",
                    help="keep (both trees): glibc keeps freed memory, as the dvlo command sets it; default: "
                         "glibc's own thresholds")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.config, args.threads, args.mode, args.local_fusion, args.finest_level)
    if not args.base:
        ap.error("--base REVISION is required")
    from dvlo.machine import cpu_counters, cpu_name, format_steal, steal_share

    unit, what = {"stream": ("frame", "pose"), "train": ("step", "first-step loss"),
                  "fusers": ("frame", "output sum")}[args.mode]
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.base], capture_output=True,
                         text=True, check=True).stdout.strip()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, check=True).stdout.strip()
    with revision_tree(rev) as base_tree:
        counters = cpu_counters()
        rounds = {"base": [], "this": []}
        for r in range(args.rounds):
            for side, tree in (("base", base_tree), ("this", REPO)):
                rounds[side].append(run_child(tree, args.config, args.threads, args.mode, args.local_fusion,
                                               args.finest_level, args.malloc == "keep"))
            print(f"round {r + 1}/{args.rounds}: base {rounds['base'][-1]['cpu']:.1f}, this checkout "
                  f"{rounds['this'][-1]['cpu']:.1f} CPU ms/{unit}", file=sys.stderr)
        steal = steal_share(counters, cpu_counters())
    # Poses: every frame. Losses: the first step only, because later steps start from weights that rounding has
    # already moved apart.
    n = 1 if args.mode == "train" else len(ORDER)
    base_out, this_out = (np.array(rounds[side][0]["outputs"][:n]) for side in ("base", "this"))
    diff = float(np.abs(base_out - this_out).max())
    rel = diff / max(float(np.abs(base_out).max()), 1e-30)  # an output sum of many values needs a relative scale
    med = {s: {k: statistics.median(x[k] for x in rounds[s]) for k in ("cpu", "wall")} for s in rounds}
    print(f"machine: {platform.machine()} {cpu_name()}, {os.cpu_count()} CPUs, {args.threads} torch thread(s); "
          f"{args.config} config ({args.local_fusion} Local Fuser), {args.mode} mode"
          f"{f', exit at l{args.finest_level}' if args.finest_level else ''}, "
          f"{len(ORDER) - WARMUP} timed {unit}s after {WARMUP} warm-up, "
          f"{args.rounds} rounds; host steal {format_steal(steal)} of the machine's CPU time; malloc "
          f"{'keeps freed memory' if args.malloc == 'keep' else 'with glibc defaults'}")
    print(f"| tree | CPU ms/{unit} per round | median CPU ms/{unit} | median wall ms/{unit} |")
    print("|---|---|---|---|")
    this = f"this checkout ({head}{' + uncommitted changes' if dirty else ''})"
    for side, name in (("base", f"base {rev}"), ("this", this)):
        per_round = ", ".join(f"{x['cpu']:.1f}" for x in rounds[side])
        print(f"| {name} | {per_round} | {med[side]['cpu']:.1f} | {med[side]['wall']:.1f} |")
    print(f"this checkout / base: CPU {med['this']['cpu'] / med['base']['cpu']:.3f}, wall "
          f"{med['this']['wall'] / med['base']['wall']:.3f}; largest {what} difference {diff:.2e} "
          f"(relative to the largest base value: {rel:.1e})")


if __name__ == "__main__":
    main()
