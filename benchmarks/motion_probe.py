"""Does a checkpoint measure the motion between its two frames, or recall a typical speed from the scene?

    .venv/bin/python benchmarks/motion_probe.py --data /work/data/sim --sequences 07,25 \
        [--checkpoint src/dvlo/assets/dvlo.pt] [--every 10]

Every `--every`-th frame i of each sequence is paired four ways: with i−1 (what odometry sees), with i−2 (twice
the motion), reversed (i−1 as the source: the motion negated) and with itself (no motion). A network that
measures the motion predicts twice, minus and zero the forward (LiDAR x) translation of the first pair; one that
has learned the sequence's speed from appearance predicts about the same for all four. The table gives, per pair
kind, the mean true and predicted forward translation and the mean absolute error of the whole translation, for the
prediction (l0) and for the coarser poses it was refined from (l1, l2, l3): whether the refinement refines.
`--black-images` replaces every camera image by a black one of the same size: whether the camera matters.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dvlo.machine import machine_description

KINDS = {"(i, i-1)": (0, -1), "(i, i-2)": (0, -2), "(i-1, i) reversed": (-1, 0), "(i, i) same frame": (0, 0)}


def probe(model, seq, every: int, device: str, black_images: bool = False) -> dict[str, np.ndarray]:
    """Per pair kind, rows [true x, predicted x, |t error| of l0, l1, l2, l3] over frames 2, 2+every, ..."""
    from dvlo.data.pairs import OdometryPairs
    from dvlo.model.inputs import batch_frames

    def image(k: int) -> np.ndarray:
        im = seq.image(k)
        return np.zeros_like(im) if black_images else im

    pairs = OdometryPairs([seq])  # for its ground truth of any two frames
    out: dict[str, list] = {k: [] for k in KINDS}
    for i in range(2, len(seq), every):
        # Frames i, i−1, i−2 are read and encoded once each; the four pairs only re-run the pose estimation.
        with torch.no_grad():
            enc = {k: model.encode(batch_frames([seq.scan(k)[:, :3]], [image(k)], [seq.calib],
                                                model.config).to(device))
                   for k in (i, i - 1, i - 2)}
        for kind, (a, b) in KINDS.items():
            src, dst = i + a, i + b
            with torch.no_grad():
                poses = model.estimate(enc[src], enc[dst])
            t = torch.stack(poses.trans)[:, 0].double().cpu().numpy()  # [4, 3] l0..l3
            T_gt = pairs.ground_truth(0, src, dst)
            out[kind].append((T_gt[0, 3], t[0, 0], *np.linalg.norm(t - T_gt[:3, 3], axis=1)))
    return {k: np.asarray(v) for k, v in out.items()}


def main() -> None:
    from dvlo.checkpoint import load_checkpoint, shipped_checkpoint
    from dvlo.data.kitti import KittiOdometrySequence

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sequences", default="07")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--every", type=int, default=10, help="probe every this many frames")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--black-images", action="store_true", help="black camera images: does the camera matter?")
    args = ap.parse_args()
    checkpoint = args.checkpoint or shipped_checkpoint()
    model = load_checkpoint(checkpoint, device=args.device)[0]

    print(f"Machine: {machine_description()}, {torch.get_num_threads()} torch thread(s); checkpoint {checkpoint}"
          + ("; black camera images" if args.black_images else ""))
    print("| sequence | pair | pairs | true forward x m | predicted forward x m | mean translation error m "
          "| error of l1 / l2 / l3 m |")
    print("|---|---|---|---|---|---|---|")
    for name in filter(None, args.sequences.split(",")):
        seq = KittiOdometrySequence(args.data, name)
        for kind, r in probe(model, seq, args.every, args.device, args.black_images).items():
            coarse = " / ".join(f"{e:.3f}" for e in r[:, 3:].mean(0))
            print(f"| {name} | {kind} | {len(r)} | {r[:, 0].mean():+.3f} | {r[:, 1].mean():+.3f} | {r[:, 2].mean():.3f} "
                  f"| {coarse} |")


if __name__ == "__main__":
    main()
