# Per-frame translation error on real 0009 of every checkpoint in validate_checkpoints.py output folders:
# the mean, the mean without the worst frame, and the worst frame.
import glob, sys
import numpy as np
from dvlo.metrics.trajectory import relative_motions
from dvlo.trajectory import read_kitti_poses
g = relative_motions(read_kitti_poses(sys.argv[1]))  # RAW/poses/09.txt
for f in sorted(p for d in sys.argv[2:] for p in glob.glob(f"{d}/*/09.txt")):
    e = relative_motions(read_kitti_poses(f))
    err = np.linalg.norm(e[:, :3, 3] - g[:, :3, 3], axis=1)
    w = int(err.argmax())
    print(f"| {f.split('/')[-2]} | {err.mean():.3f} | {np.delete(err, w).mean():.3f} | {w + 1} | {err[w]:.2f} | "
          f"{e[w, 2, 3]:+.2f} (true {g[w, 2, 3]:+.2f}) |")
