"""Do a checkpoint's fused point features carry the motion that the camera sees where the LiDAR is degenerate?

    .venv/bin/python benchmarks/feature_probe.py --data /work/data/sim --sequences 43,44 \
        [--checkpoint src/dvlo/assets/dvlo.pt] [--every 12] [--black-images]

For straight drives (the tunnels 43-46 of scripts/make_sim_data.sh): each probed pair (i, i−1) is matched by brute
force over shifts dx of frame i's points along the LiDAR x axis (the driving direction), −1 to +3 m in 5 cm steps:
every point of frame i, moved by dx, is paired with its 3D-nearest point of frame i−1, and the shift is scored by
- geometry: the mean 3D distance of the pairs (flat where the LiDAR is degenerate: a tunnel's walls look the same
  at every dx);
- camera colour: the mean L1 difference of the images' 3×3-mean colours at the two points' projections, on every
  point of the scan and on the points of each network level (the information the camera offers at that density);
- features l0..l2: the mean cosine similarity of the two points' fused features F_G (what the network can match).
The best-scoring shift of a pair is compared with its true forward motion. Points taken: ahead (3 m < x < 30 m),
on the walls (|y| > 2 m), and seen by the camera, in both scores alike. A network whose fused features carry the
camera's texture finds the motion the way the colour does; one whose features are geometric finds what the
geometry finds. `--black-images` feeds black images to the network (the colour rows still use the real images).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import uniform_filter
from scipy.spatial import cKDTree

from dvlo.machine import machine_description

SHIFTS = np.round(np.arange(-1.0, 3.0 + 1e-9, 0.05), 2)  # m along LiDAR x


def colour_at(xyz: np.ndarray, image: np.ndarray, calib) -> tuple[np.ndarray, np.ndarray]:
    """3×3-mean RGB (0..1) of the image at each LiDAR point's projection, and which points the camera sees."""
    from dvlo.geometry import project_to_image

    uv, depth, _ = (x.numpy() for x in project_to_image(*(torch.from_numpy(a) for a in (xyz, calib.P2, calib.Tr))))
    h, w = image.shape[:2]
    seen = (depth > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    blur = np.stack([uniform_filter(image[..., c].astype(np.float64) / 255.0, 3) for c in range(3)], -1)
    px = np.clip(np.round(uv).astype(np.int64), 0, [w - 1, h - 1])  # clipped only for points not seen
    return blur[px[:, 1], px[:, 0]], seen


def best_shift(x1: np.ndarray, x2: np.ndarray, score) -> float:
    """The shift of SHIFTS with the highest score(pairs j of the moved x1 in x2, their distances)."""
    tree = cKDTree(x2)
    scores = []
    for dx in SHIFTS:
        dist, j = tree.query(x1 + np.array([dx, 0.0, 0.0]))
        scores.append(score(j, dist))
    return float(SHIFTS[int(np.argmax(scores))])


def probe(model, seq, every: int, black_images: bool) -> dict[str, np.ndarray]:
    """Per method, rows (true forward motion, best shift) over the probed pairs."""
    from dvlo.data.pairs import OdometryPairs
    from dvlo.model.inputs import batch_frames

    pairs = OdometryPairs([seq])
    out: dict[str, list[tuple[float, float]]] = {}

    def frame(k: int):
        scan, image = seq.scan(k)[:, :3], seq.image(k)
        fed = np.zeros_like(image) if black_images else image
        with torch.no_grad():
            levels = model.encode(batch_frames([scan], [fed], [seq.calib], model.config))
        return scan.astype(np.float64), image, levels

    for i in range(max(every // 2, 1), len(seq), every):
        (s1, im1, e1), (s2, im2, e2) = frame(i), frame(i - 1)
        true = float(pairs.ground_truth(0, i, i - 1)[0, 3])

        def add(name: str, found: float) -> None:
            out.setdefault(name, []).append((true, found))

        def points(xyz: np.ndarray, image: np.ndarray):
            colour, seen = colour_at(xyz, image, seq.calib)
            keep = seen & (xyz[:, 0] > 3.0) & (xyz[:, 0] < 30.0) & (np.abs(xyz[:, 1]) > 2.0)
            return keep, colour

        k1, c1 = points(s1, im1)
        _, c2 = points(s2, im2)
        add("geometry, every point", best_shift(s1[k1], s2, lambda j, d: -d.mean()))
        add("camera colour, every point", best_shift(s1[k1], s2, lambda j, d: -np.abs(c1[k1] - c2[j]).sum(1).mean()))
        for lv in range(3):
            def level(e):
                v = e[lv].valid[0].reshape(-1).numpy()
                x = e[lv].xyz[0].reshape(3, -1).T.numpy()[v].astype(np.float64)
                f = e[lv].feat[0].reshape(e[lv].feat.shape[1], -1).T.numpy()[v]
                return x, f / (np.linalg.norm(f, axis=1, keepdims=True) + 1e-9)

            (x1, f1), (x2, f2) = level(e1), level(e2)
            k, col1 = points(x1, im1)
            _, col2 = points(x2, im2)
            add(f"camera colour, l{lv} points",
                best_shift(x1[k], x2, lambda j, d: -np.abs(col1[k] - col2[j]).sum(1).mean()))
            add(f"features F_G, l{lv}", best_shift(x1[k], x2, lambda j, d: (f1[k] * f2[j]).sum(1).mean()))
    return {name: np.asarray(rows) for name, rows in out.items()}


def main() -> None:
    from dvlo.checkpoint import load_checkpoint, shipped_checkpoint
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.model import DVLO
    from dvlo.model.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sequences", default="43")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--every", type=int, default=12, help="probe every this many frames")
    ap.add_argument("--black-images", action="store_true", help="black images into the network")
    ap.add_argument("--fresh", choices=("paper", "small"), default=None,
                    help="a freshly initialised network of this preset instead of a checkpoint: the colour rows at "
                         "its levels' point densities (its feature rows mean nothing)")
    args = ap.parse_args()
    if args.fresh is not None:
        torch.manual_seed(0)
        model, source = DVLO(PRESETS[args.fresh]()).eval(), f"fresh {args.fresh} network (untrained)"
    else:
        source = f"checkpoint {args.checkpoint or shipped_checkpoint()}"
        model = load_checkpoint(args.checkpoint or shipped_checkpoint())[0].eval()
    print(f"Machine: {machine_description()}, {torch.get_num_threads()} torch thread(s); {source}"
          + ("; black images into the network" if args.black_images else ""))
    print("| sequence | matched by | pairs | true motion m (mean) | mean abs error of the best shift m "
          "| pairs within 0.1 m | correlation with the true motion |")
    print("|---|---|---|---|---|---|---|")
    for name in filter(None, args.sequences.split(",")):
        for method, r in probe(model, KittiOdometrySequence(args.data, name), args.every, args.black_images).items():
            err = np.abs(r[:, 1] - r[:, 0])
            corr = np.corrcoef(r[:, 0], r[:, 1])[0, 1] if r[:, 1].std() > 0 and r[:, 0].std() > 0 else float("nan")
            print(f"| {name} | {method} | {len(r)} | {r[:, 0].mean():.3f} | {err.mean():.3f} | {(err <= 0.1).sum()} "
                  f"| {corr:.2f} |")


if __name__ == "__main__":
    main()
