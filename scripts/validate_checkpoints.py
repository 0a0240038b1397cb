"""Validate checkpoints after the fact, as `dvlo train` validates, and compare them frame by frame:

    .venv/bin/python scripts/validate_checkpoints.py --data data/sim --val 07,19,25,39-42 --out DIR \\
        NAME=CK.pt [NAME2=CK2.pt ...]

Each checkpoint streams the validation sequences through the odometry, as the trainer's validation does
(`dvlo.train.trainer.stream_sequences`), and gets DIR/NAME/metrics.json, DIR/NAME/XX.txt (cam0 poses) and the
trainer's log.csv columns (val_t_rel, val_rpe_t, ...) in DIR/NAME/validation.json. Then every checkpoint is
compared with the first on the same frame pairs: per drive, the mean per-frame RPE of each and their difference,
and pooled over all frames the mean difference with a standard error from the spread of the per-drive
differences (a drive's frames are correlated, so the frames are not independent samples; the drives are taken as
such). With one drive (a short real one, such as KITTI raw 0009), blocks of 5 consecutive frame pairs stand in for
the drives. Beside the means, the pooled median per-frame RPE of each: on a short real drive one lost frame can
set most of the mean's difference. This is for checkpoints saved mid-epoch, which the trainer does not validate.
Use --threads 1 on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dvlo.errors import DvloInputError


def paired_rpe(pairs_a: dict, pairs_b: dict, block: int = 5) -> dict:
    """Per drive and pooled per-frame RPE of two estimates of the same drives, and B − A. `block`: the frame pairs
    of a block, the unit of the standard error when there is only one drive."""
    from dvlo.metrics.trajectory import frame_errors, rpe_errors

    drives, diffs_t, diffs_r, n, frames = {}, [], [], [], {"ta": [], "tb": [], "ra": [], "rb": []}
    for name, (gt, est_a) in pairs_a.items():
        ta, ra = rpe_errors(gt, est_a, frame_errors(gt, est_a))  # [n-1] m, degrees
        tb, rb = rpe_errors(gt, pairs_b[name][1], frame_errors(gt, pairs_b[name][1]))
        drives[name] = {"rpe_t_a": float(ta.mean()), "rpe_t_b": float(tb.mean()), "d_rpe_t": float((tb - ta).mean()),
                        "rpe_r_a": float(ra.mean()), "rpe_r_b": float(rb.mean()), "d_rpe_r": float((rb - ra).mean())}
        diffs_t.append(tb - ta)
        diffs_r.append(rb - ra)
        for key, v in (("ta", ta), ("tb", tb), ("ra", ra), ("rb", rb)):
            frames[key].append(v)
        n.append(len(ta))
    per_t = np.array([d["d_rpe_t"] for d in drives.values()])
    per_r = np.array([d["d_rpe_r"] for d in drives.values()])
    k = len(per_t)
    # Pooled over frames = the frame-weighted mean of the per-drive means; its standard error from the drives'
    # spread around it (weighted), so that correlated frames within a drive are not counted as independent.
    w = np.array(n) / sum(n)

    def se(per: np.ndarray, mean: float) -> float | None:
        return float(np.sqrt((w**2 * (per - mean) ** 2).sum() * k / (k - 1))) if k > 1 else None

    def block_se(d: np.ndarray) -> float | None:  # one drive: the spread of its blocks' means
        m = len(d) // block
        return float(d[: m * block].reshape(m, block).mean(1).std(ddof=1) / np.sqrt(m)) if m > 1 else None

    pooled_t, pooled_r = float(np.concatenate(diffs_t).mean()), float(np.concatenate(diffs_r).mean())
    if k > 1:
        se_t, se_r, se_from = se(per_t, pooled_t), se(per_r, pooled_r), "drives"
    else:
        se_t, se_r, se_from = block_se(diffs_t[0]), block_se(diffs_r[0]), f"{block}-frame blocks"
    median = {k: float(np.median(np.concatenate(v))) for k, v in frames.items()}
    return {"drives": drives, "d_rpe_t": pooled_t, "d_rpe_t_se": se_t, "d_rpe_r": pooled_r,
            "d_rpe_r_se": se_r, "se_from": se_from, "drives_b_better_t": int((per_t < 0).sum()),
            "drives_b_better_r": int((per_r < 0).sum()), "drives_total": k,
            "median_rpe_t_a": median["ta"], "median_rpe_t_b": median["tb"], "median_rpe_r_a": median["ra"],
            "median_rpe_r_b": median["rb"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--val", required=True, help="sequences, e.g. 07,19,25,39-42")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("checkpoints", nargs="+", help="NAME=CHECKPOINT.pt; the first is the reference")
    args = ap.parse_args()
    import torch

    from dvlo.checkpoint import load_checkpoint
    from dvlo.cli.train import parse_sequences
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.fileio import write_text_atomic
    from dvlo.metrics.report import evaluate_trajectories
    from dvlo.train.trainer import stream_sequences, validation_fields
    from dvlo.trajectory import write_kitti_poses

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        named = [c.split("=", 1) for c in args.checkpoints]
        if any(len(c) != 2 for c in named):
            raise DvloInputError(None, "give each checkpoint as NAME=PATH")
        seqs = [KittiOdometrySequence(args.data, s) for s in parse_sequences(args.val)]
        runs = {}
        for name, path in named:
            model = load_checkpoint(path)[0]
            pairs = stream_sequences(model, seqs)
            out = args.out / name
            metrics = evaluate_trajectories(pairs, out_dir=out)
            for seq, (_, est) in pairs.items():
                write_kitti_poses(out / f"{seq}.txt", est)
            fields = {"checkpoint": path, **validation_fields(metrics),
                      "t_rel": {s: m["t_rel"] for s, m in metrics["sequences"].items()}}
            write_text_atomic(out / "validation.json", json.dumps(fields, indent=2) + "\n")
            print(json.dumps({"name": name, **fields}))
            runs[name] = pairs
    except DvloInputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    (ref, ref_pairs), *others = runs.items()
    for name, pairs in others:
        cmp = {"a": ref, "b": name, **paired_rpe(ref_pairs, pairs)}
        write_text_atomic(args.out / f"paired-{ref}-{name}.json", json.dumps(cmp, indent=2) + "\n")
        pm = {k: "" if cmp[f"{k}_se"] is None else f" ± {cmp[f'{k}_se']:.4f}" for k in ("d_rpe_t", "d_rpe_r")}
        print(f"{name} − {ref}: pooled RPE {cmp['d_rpe_t']:+.4f}{pm['d_rpe_t']} m, {cmp['d_rpe_r']:+.4f}"
              f"{pm['d_rpe_r']} °; better on {cmp['drives_b_better_t']} / {cmp['drives_b_better_r']} of "
              f"{cmp['drives_total']} drives (t / r); standard errors from the {cmp['se_from']}; median per-frame "
              f"RPE {cmp['median_rpe_t_b']:.4f} m, {cmp['median_rpe_r_b']:.4f} ° against {cmp['median_rpe_t_a']:.4f}, "
              f"{cmp['median_rpe_r_a']:.4f}")


if __name__ == "__main__":
    main()
