"""Odometry accuracy and speed of a DVLO checkpoint beside KISS-ICP, on held-out sequences (issue 5's table).

    .venv/bin/python benchmarks/odometry.py --data /work/data/simtest --sequences 21,22,23,24 \
        [--checkpoint src/dvlo/assets/dvlo.pt] [--raw] [--out out/bench-odometry]

For every sequence it streams all frames through `Odometry.step` (the network alone, and refined by direct
alignment, `dvlo.direct_alignment`) and through KISS-ICP, evaluates each with the
KITTI devkit metric (t_rel, r_rel; "-" where a path is shorter than 100 m), ATE (SE(3)-aligned) and the median
ms per frame, and prints one markdown table with the machine and thread count. `--raw` adds the five real
frames of data/kitti/raw-mini after convert-raw (too short for t_rel: ATE and RPE only).

It writes OUT/METHOD/SEQUENCE/{metrics.json, timing.json, SEQUENCE.txt} (and the plots unless `--no-plots`) and
OUT/summary.json (machine, threads, torch, checkpoint, and the table's rows): the raw output behind the README's
odometry table (scripts/results_tables.py).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from dvlo.machine import cpu_name

REPO = Path(__file__).resolve().parents[1]
RAW_DATE = REPO / "data" / "kitti" / "raw-mini" / "2011_09_26"


def repo_relative(path) -> str:
    """PATH relative to the repository where it lies inside it (so that a committed summary names no home)."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def main() -> None:
    from dvlo.checkpoint import shipped_checkpoint
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.fileio import write_text_atomic
    from dvlo.metrics.report import evaluate_trajectories
    from dvlo.pipeline import COMPARED, make_odometry, run_sequence, write_run
    from dvlo.viz.trajectory_plots import plot_pairs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--sequences", default="")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--raw", action="store_true", help="also the real KITTI raw frames (after convert-raw)")
    ap.add_argument("--out", type=Path, default=Path("out/bench-odometry"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-plots", action="store_true", help="write no trajectory plots")
    args = ap.parse_args()
    checkpoint = args.checkpoint or shipped_checkpoint()

    seqs = [KittiOdometrySequence(args.data, s) for s in filter(None, args.sequences.split(","))]
    if args.raw:
        from dvlo.cli import main as dvlo_main

        raw_root = Path(tempfile.mkdtemp(prefix="dvlo-raw-"))
        try:
            dvlo_main(["convert-raw", str(RAW_DATE), "2011_09_26_drive_0013_sync", str(raw_root), "--sequence",
                       "raw0013"])
        except SystemExit as e:
            if e.code:
                raise
        seqs.append(KittiOdometrySequence(raw_root, "raw0013"))

    rows = []
    for seq in seqs:
        for name, method, align in COMPARED:
            odo = make_odometry(method, seq.calib, checkpoint, args.device, align=align)
            run = run_sequence(seq, odo, name, args.device)
            pair, out = {seq.name: (seq.poses, run.poses_cam0)}, args.out / name / seq.name
            write_run(run, out)  # per sequence, so that each sequence keeps its own timing.json
            m = evaluate_trajectories(pair, out)["sequences"][seq.name]
            if not args.no_plots:
                plot_pairs(out, pair, label=name)
            rows.append((seq.name, name, len(seq), m, run.timing()))

    def cell(v, fmt):
        return "-" if v is None else format(v, fmt)

    summary = {
        "machine": cpu_name(),
        "threads": torch.get_num_threads(),
        "device": args.device,
        "torch": torch.__version__,
        "checkpoint": repo_relative(checkpoint),
        "rows": [{"sequence": name, "method": method, "frames": n, "path_length": m["path_length"],
                  "t_rel": m["t_rel"], "r_rel": m["r_rel"], "ate_rmse": m["ate_rmse"],
                  "ms_per_frame_median": t["ms_per_frame_median"]} for name, method, n, m, t in rows],
    }
    write_text_atomic(args.out / "summary.json", json.dumps(summary, indent=2) + "\n")

    print(f"\nmachine: {cpu_name()}, {torch.get_num_threads()} torch threads, device {args.device}; "
          f"checkpoint {checkpoint}\n")
    print("| sequence | method | frames | path m | t_rel % | r_rel °/100m | ATE m | RPE m (median) | ms/frame median |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, method, n, m, t in rows:
        print(f"| {name} | {method} | {n} | {m['path_length']:.0f} | {cell(m['t_rel'], '.2f')} | "
              f"{cell(m['r_rel'], '.2f')} | {m['ate_rmse']:.3f} | {m['rpe_trans_median']:.3f} | "
              f"{t['ms_per_frame_median']:.1f} |")


if __name__ == "__main__":
    main()
