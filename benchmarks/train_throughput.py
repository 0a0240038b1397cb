"""Training throughput (pairs/s) of `dvlo train` under different ways of using the machine, alternated.

    .venv/bin/python benchmarks/train_throughput.py --data data/sim            # small preset, 2 rounds
    .venv/bin/python benchmarks/train_throughput.py --data data/sim --modes eager-1x1,ddp-2x1 --rounds 3
    .venv/bin/python benchmarks/train_throughput.py --data data/sim --json docs/results/train-throughput.json

Each mode is one real `dvlo train` run (its own process, a fresh run folder, `--max-steps`), so the loader, the
optimiser and DDP's all-reduce are all counted:
- `eager-1x1`: one process, one torch thread, one loader worker (the recipe of the shipped checkpoint);
- `eager-1x2`: one process, two torch threads, one loader worker;
- `ddp-2x1`: two DDP processes under torchrun (gloo), one thread and one loader worker each;
- `compiled-1x1`: `eager-1x1` with `--compile` (torch.compile, inductor). Its first steps include the compile;
  inductor's on-disk cache makes a later round's compile shorter;
- `denormals-1x1`: `eager-1x1` with DVLO_FLUSH_DENORMALS=0, the code as it ran before 2026-12-18 (denormal floats
  on the CPU's slow path). With `--init` a trained checkpoint, where they matter.
- `cached-1x1`, `cached-ddp-2x1`: `eager-1x1` and `ddp-2x1` reading each frame's range image and resized image
  from a `--frame-cache` (`dvlo.data.frame_cache`), filled before the first round, as a run's later epochs read
  it. With `--base` they run on this checkout only (the base revision may not have the cache).
- `cached-ddp-2x1-split`: `cached-ddp-2x1` with `--batch-size` split between the two processes, so that a step
  takes as many pairs as one of `eager-1x1` (the recipe's batch; only BatchNorm's statistics see half of them).
`--base REV` also runs every mode on another git revision (checked out into a temporary worktree, its `src` first on
PYTHONPATH), before this checkout's in each round; the ratios are then to the base's `eager-1x1`.
The modes run one after another, round after round (the host's drift falls on every mode alike). A mode's
pairs/s is the median of its logged intervals (`log.csv`, every `--log-every` steps) after the first interval,
which holds the start-up (and the compile); the time to the first logged interval is reported beside it.
Each mode's ratio is to `eager-1x1` of the same round, and the table gives the median over rounds.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

from compare_revisions import revision_tree  # benchmarks/, this script's folder, is on sys.path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# mode -> (processes, threads per process, extra `dvlo train` flags, extra environment)
MODES: dict[str, tuple[int, int, tuple[str, ...], dict[str, str]]] = {
    "eager-1x1": (1, 1, (), {}),
    "eager-1x2": (1, 2, (), {}),
    "ddp-2x1": (2, 1, (), {}),
    "compiled-1x1": (1, 1, ("--compile",), {}),
    "denormals-1x1": (1, 1, (), {"DVLO_FLUSH_DENORMALS": "0"}),  # as before 2026-12-18: denormals not flushed
}
CACHED = {"cached-1x1": "eager-1x1", "cached-ddp-2x1": "ddp-2x1"}  # mode -> the mode it is, with the frame cache
SPLIT = {"cached-ddp-2x1-split": "ddp-2x1"}  # mode -> the mode it is, cached and with the batch split
CACHED.update(SPLIT)
MODES.update({mode: MODES[plain] for mode, plain in CACHED.items()})


def logged_rates(log_csv: Path) -> tuple[list[float], float]:
    """A `dvlo train` log's pairs/s intervals and their median after the first (which holds the start-up)."""
    with open(log_csv, newline="") as f:
        rates = [float(r["pairs_per_s"]) for r in csv.DictReader(f) if r.get("pairs_per_s")]
    return rates, statistics.median(rates[1:] or rates)


def run_mode(mode: str, args: argparse.Namespace, out: Path, src: Path | None = None) -> dict:
    """One `dvlo train` run of `mode` (with `src`: the dvlo package of another tree) -> its logged pairs/s
    intervals and wall times."""
    procs, threads, extra, extra_env = MODES[mode]
    batch = args.batch_size // procs if mode in SPLIT else args.batch_size  # pairs per step and process
    train = ["--data", str(args.data), "--train", args.train, "--val", args.val, "--config", args.config,
             "--batch-size", str(batch), "--max-steps", str(args.steps), "--log-every", str(args.log_every),
             "--workers", "1", "--threads", str(threads), "--no-augment", "--max-gap", "2", "--reverse-prob", "0.25",
             "--out", str(out), *extra, *(["--init", str(args.init)] if args.init else []),
             *(["--frame-cache", str(args.frame_cache)] if mode in CACHED else [])]
    if procs == 1:
        cmd = [str(BIN / "dvlo"), "train", *train]
    else:
        cmd = [str(BIN / "torchrun"), f"--nproc_per_node={procs}", "-m", "dvlo", "train", *train]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), **extra_env}
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(src), env.get("PYTHONPATH"))))
    t0 = time.monotonic()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if done.returncode != 0:
        raise SystemExit(f"{mode} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    rates, steady = logged_rates(out / "log.csv")
    first_interval_s = args.log_every * batch * procs / rates[0]
    return {"pairs_per_s": steady, "intervals": rates, "wall_s": wall,
            "first_interval_s": first_interval_s}


def fill_frame_cache(args: argparse.Namespace) -> None:
    """Every training frame into `args.frame_cache`, as a run's first epoch leaves it."""
    from dvlo.cli.train import parse_sequences
    from dvlo.data.frame_cache import FrameCache
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.train.trainer import resolve_model_config

    t0 = time.monotonic()
    cache = FrameCache(args.frame_cache, resolve_model_config(args.config))
    for name in parse_sequences(args.train):
        seq = KittiOdometrySequence(args.data, name)
        for i in range(len(seq)):
            cache.frame(seq, i)
    print(f"frame cache filled in {time.monotonic() - t0:.0f} s", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data" / "sim", help="KITTI odometry root (simulated)")
    ap.add_argument("--train", default="00-06")
    ap.add_argument("--val", default="07", help="unused within --steps (no epoch ends), but dvlo train needs one")
    ap.add_argument("--config", default="small")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=60, help="steps per run (fewer than an epoch: no validation)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--init", type=Path, help="start every run from this checkpoint's weights (e.g. the shipped "
                    "src/dvlo/assets/dvlo.pt: a trained network makes denormal floats, a fresh one hardly any)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--base", help="also run every mode on this git revision, first in each round")
    ap.add_argument("--json", type=Path, help="also write the results here (timing.json-style)")
    ap.add_argument("--frame-cache", type=Path, help="the cached modes' frame cache (filled where it lacks a frame); "
                    "default: a temporary one")
    args = ap.parse_args(argv)
    modes = args.modes.split(",")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise SystemExit(f"unknown mode(s) {unknown}; known: {', '.join(MODES)}")
    if any(m in SPLIT for m in modes) and args.batch_size % 2:
        raise SystemExit(f"--batch-size {args.batch_size} cannot be split between two processes")
    cached = [m for m in modes if m in CACHED]
    import torch

    from dvlo.machine import cpu_name

    rounds: list[dict[str, dict]] = []
    with tempfile.TemporaryDirectory() as tmp, (revision_tree(args.base) if args.base else nullcontext()) as base:
        trees: list[tuple[str, Path | None]] = [("", None)]  # (label suffix, src of the dvlo package)
        if base is not None:
            trees.insert(0, (f" @ {args.base}", base / "src"))
        runs = [(suffix, src, mode) for suffix, src in trees for mode in modes if src is None or mode not in CACHED]
        labels = [mode + suffix for suffix, _, mode in runs]
        if cached:
            args.frame_cache = args.frame_cache or Path(tmp) / "frame-cache"
            fill_frame_cache(args)
        for r in range(args.rounds):
            rounds.append({})
            for suffix, src, mode in runs:
                out = Path(tmp) / f"{mode}-{r}"
                rounds[-1][mode + suffix] = run_mode(mode, args, out, src)
                shutil.rmtree(out, ignore_errors=True)
                print(f"round {r + 1}: {mode + suffix} {rounds[-1][mode + suffix]['pairs_per_s']:.2f} pairs/s",
                      flush=True)
    base = ("eager-1x1" if "eager-1x1" in modes else modes[0]) + trees[0][0]
    rows = []
    for mode in labels:
        rates = [rd[mode]["pairs_per_s"] for rd in rounds]
        ratios = [rd[mode]["pairs_per_s"] / rd[base]["pairs_per_s"] for rd in rounds]
        first = [rd[mode]["first_interval_s"] for rd in rounds]
        rows.append({"mode": mode, "pairs_per_s": statistics.median(rates), "ratio": statistics.median(ratios),
                     "rounds": rates, "first_interval_s": first})
    host = f"{cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {platform.machine()}"
    init = f", --init {args.init}" if args.init else ", fresh weights"
    print(f"\n`dvlo train --config {args.config} --batch-size {args.batch_size}`{init}, {args.steps} steps a run, "
          f"{args.rounds} alternated round(s); {host}\n")
    print(f"| mode | pairs/s (median) | × {base} | each round | first {args.log_every} steps, s |")
    print("|---|---|---|---|---|")
    for row in rows:
        each = " / ".join(f"{v:.2f}" for v in row["rounds"])
        first = " / ".join(f"{v:.0f}" for v in row["first_interval_s"])
        print(f"| {row['mode']} | {row['pairs_per_s']:.2f} | {row['ratio']:.2f} | {each} | {first} |")
    if args.json:
        result = {"host": host, "date": time.strftime("%Y-%m-%d"), "config": args.config, "base": args.base,
                  "batch_size": args.batch_size, "steps": args.steps, "rounds": args.rounds,
                  "init": None if args.init is None else str(args.init), "rows": rows,
                  "raw": rounds}
        tmp_json = args.json.with_name(f".{args.json.name}.tmp")
        tmp_json.parent.mkdir(parents=True, exist_ok=True)
        tmp_json.write_text(json.dumps(result, indent=2) + "\n")
        tmp_json.replace(args.json)


if __name__ == "__main__":
    main()
