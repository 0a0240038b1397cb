# The l0 refinement of one pair started from other l1 translations: is frame 48's wrong turn a narrow basin?
# Forward (LiDAR x) of the l1 start replaced by each value; the coarse embedding and mask as the network made them.
import numpy as np
import torch
from dvlo.checkpoint import load_checkpoint
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.model.inputs import batch_frames
from dvlo.machine import denormals_flushed
from dvlo.model.pose_head import weighted_embedding
torch.set_num_threads(1)
model = load_checkpoint("src/dvlo/assets/dvlo.pt")[0].eval()
for root, name, i in (("/tmp/raw0009", "09", 48), ("/tmp/raw0009", "09", 30), ("data/sim", "07", 48), ("data/sim", "40", 48)):
    seq = KittiOdometrySequence(root, name)
    f1 = model.encode(batch_frames([seq.scan(i)[:, :3]], [seq.image(i)], [seq.calib], model.config))
    f2 = model.encode(batch_frames([seq.scan(i - 1)[:, :3]], [seq.image(i - 1)], [seq.calib], model.config))
    true_x = float(seq.calib.cam_to_lidar(np.linalg.inv(seq.poses[i - 1]) @ seq.poses[i])[0, 3])
    with torch.no_grad(), denormals_flushed():
        m = model  # estimate()'s steps to l1, keeping the l1 refinement's embedding and mask for l0
        cost = m.cost_volume(f1[2], f2[2]); coarse = m.coarse_embedding(f1[2].xyz, f1[2].valid, cost)
        mask = m.coarse_mask(torch.cat((f1[3].feat, coarse.feat), 1))
        q, t = m.coarse_head(weighted_embedding(coarse.feat, mask, coarse.valid))
        for level, refine in zip((2, 1), m.refinement[:2]):
            q, t, coarse, mask = refine(f1[level], f2[level], coarse, mask, q, t)
        row = []
        for start in (true_x - 0.4, true_x - 0.2, float(t[0, 0]), true_x, true_x + 0.2, true_x + 0.4):
            t0 = t.clone(); t0[0, 0] = start
            _, t_l0, _, _ = m.refinement[2](f1[0], f2[0], coarse, mask, q, t0)
            row.append(f"{start:+.2f} -> {float(t_l0[0, 0]):+.2f}")
    print(f"{name} frame {i}: true {true_x:+.2f}, l1 {float(t[0, 0]):+.2f}; l0 from starts: " + ", ".join(row))
