import sys, time, torch, numpy as np, json
sys.path.insert(0, "benchmarks")
from latency import replay, RAW_DATE, DRIVE
from dvlo.odometry import Odometry
from dvlo.model.config import DVLOConfig
from dvlo.model.dvlo import DVLO
from dvlo.data.kitti_raw import KittiRawDrive
torch.set_num_threads(1)
cfgname = sys.argv[1]
mk = (lambda: DVLOConfig.paper()) if cfgname == "paper" else (lambda: DVLOConfig.small())
drive = KittiRawDrive(RAW_DATE, DRIVE)
scans = [drive.scan(i) for i in range(len(drive))]; images = [drive.image(i) for i in range(len(drive))]
torch.manual_seed(0); m = DVLO(mk())
eager = Odometry(m, drive.calib)
torch.manual_seed(0); m2 = DVLO(mk())
m2.load_state_dict(m.state_dict())
static = Odometry(DVLO(mk()), drive.calib); static.model.load_state_dict(m.state_dict()); static.model.set_static_shapes(True)
t0 = time.perf_counter()
comp = Odometry(m2, drive.calib, compile=True)
order = replay(40, len(scans))
times = []
for k, i in enumerate(order[:4]):
    t = time.perf_counter(); comp.step(scans[i], images[i]); times.append(time.perf_counter() - t)
print("compiled first 4 frames s:", [round(x, 2) for x in times], flush=True)
for o in (eager, static):
    for i in order[:4]: o.step(scans[i], images[i])
res = {"eager": [], "static": [], "compiled": []}
runners = [("eager", eager), ("static", static), ("compiled", comp)]
for k, i in enumerate(order[4:]):
    for j in range(3):
        name, o = runners[(j + k) % 3]
        t = time.perf_counter(); o.step(scans[i], images[i]); res[name].append(time.perf_counter() - t)
P = {n: np.array(o.poses) for n, o in runners}
print("pose diff static-eager", np.abs(P["static"] - P["eager"]).max(), "compiled-eager", np.abs(P["compiled"] - P["eager"]).max())
for n in res: print(n, "median ms %.1f" % (1000 * np.median(res[n])))
import torch._dynamo
print(torch._dynamo.utils.counters["stats"])
