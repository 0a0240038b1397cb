# How far does the l0 refinement move the l1 translation, on simulated validation pairs and on real 0009?
import numpy as np, torch, sys
from dvlo.checkpoint import load_checkpoint
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.model.inputs import batch_frames
from dvlo.machine import denormals_flushed
torch.set_num_threads(1)
model = load_checkpoint("src/dvlo/assets/dvlo.pt")[0].eval()
def deltas(root, name, every):
    seq = KittiOdometrySequence(root, name); out = []
    for i in range(1, len(seq), every):
        f1 = batch_frames([seq.scan(i)[:, :3]], [seq.image(i)], [seq.calib], model.config)
        f2 = batch_frames([seq.scan(i - 1)[:, :3]], [seq.image(i - 1)], [seq.calib], model.config)
        with torch.no_grad(), denormals_flushed():
            o = model(f1, f2)
        g = seq.calib.cam_to_lidar(np.linalg.inv(seq.poses[i - 1]) @ seq.poses[i])[:3, 3]
        out.append((float((o.trans[0] - o.trans[1]).norm()), float(np.linalg.norm(o.trans[0][0].numpy() - g)), float(np.linalg.norm(o.trans[1][0].numpy() - g))))
    return np.array(out)
for root, names, every in (("data/sim", ["07", "19", "25", "39", "40", "41", "42"], 5), ("/tmp/raw0009", ["09"], 1)):
    d = np.concatenate([deltas(root, n, every) for n in names])
    q = np.percentile(d[:, 0], [50, 90, 99, 100]).round(3)
    print(root, len(d), "pairs; |t_l0 - t_l1| median/p90/p99/max", q, "; error l0 mean", d[:, 1].mean().round(3), "l1", d[:, 2].mean().round(3),
          "; pairs with a move > 0.5 m:", int((d[:, 0] > 0.5).sum()), "their l0 / l1 error", d[d[:, 0] > 0.5, 1].round(2), d[d[:, 0] > 0.5, 2].round(2))
