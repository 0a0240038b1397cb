# Real 0009: does a nearby object make the network lose the forward motion? Mask near points and re-run the pair.
import numpy as np, torch
from dvlo.checkpoint import load_checkpoint
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.model.inputs import batch_frames
from dvlo.machine import denormals_flushed
torch.set_num_threads(1)
model = load_checkpoint("src/dvlo/assets/dvlo.pt")[0].eval()
seq = KittiOdometrySequence("/tmp/raw0009", "09")
gt = seq.poses
def fwd(i, j, keep=lambda x: np.ones(len(x), bool)):
    s1, s2 = seq.scan(i)[:, :3], seq.scan(j)[:, :3]
    s1, s2 = s1[keep(s1)], s2[keep(s2)]
    f1 = batch_frames([s1], [seq.image(i)], [seq.calib], model.config)
    f2 = batch_frames([s2], [seq.image(j)], [seq.calib], model.config)
    with torch.no_grad(), denormals_flushed():
        T = model(f1, f2).matrix[0].numpy()
    return round(float(T[0, 3]), 2)  # LiDAR x = forward
near = lambda r: (lambda x: np.hypot(x[:, 0], x[:, 1]) > r)
left = lambda x: ~((x[:, 1] > 0.5) & (np.hypot(x[:, 0], x[:, 1]) < 8))
right = lambda x: ~((x[:, 1] < -0.5) & (np.hypot(x[:, 0], x[:, 1]) < 8))
for i in (48, 10, 6, 30):
    g = np.linalg.inv(gt[i - 1]) @ gt[i]
    print(i, "true fwd", round(float(g[2, 3]), 2), "| as recorded", fwd(i, i - 1), "| no points within 5 m", fwd(i, i - 1, near(5)),
          "8 m", fwd(i, i - 1, near(8)), "| no near-left", fwd(i, i - 1, left), "| no near-right", fwd(i, i - 1, right))
print("---")
def fwd2(i, j, black=False, drop_far=None):
    s1, s2 = seq.scan(i)[:, :3], seq.scan(j)[:, :3]
    im1, im2 = seq.image(i), seq.image(j)
    if black: im1, im2 = np.zeros_like(im1), np.zeros_like(im2)
    f1 = batch_frames([s1], [im1], [seq.calib], model.config); f2 = batch_frames([s2], [im2], [seq.calib], model.config)
    with torch.no_grad(), denormals_flushed():
        out = model(f1, f2)
    return [round(float(t[0, 0]), 2) for t in out.trans]  # l0..l3 forward
for i, j in ((48, 47), (47, 46), (49, 48), (48, 46)):
    g = np.linalg.inv(gt[j]) @ gt[i]
    print(i, j, "true", round(float(g[2, 3]), 2), "l0..l3", fwd2(i, j), "black images", fwd2(i, j, black=True))
