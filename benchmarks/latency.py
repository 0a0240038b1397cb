"""Streaming latency of DVLO at the paper size vs KISS-ICP, on the real KITTI raw frames of drive 0013.

    .venv/bin/python benchmarks/latency.py                 # CPU, all local-fusion variants, 10 timed frames
    .venv/bin/python benchmarks/latency.py --quick         # smoke run: 3 timed frames
    .venv/bin/python benchmarks/latency.py --device cuda   # GPU (synchronised timings, CUDA peak memory)

What it measures, per frame, batch 1, paper config (64×1800 grid, 384×1296 image):
- `Odometry.step` (encode the new frame once + estimate against the kept previous encoding), median and p90 over
  the timed frames after warm-up, for the three local fusers (cluster = the paper's, attention, conv) and lidar-only;
- KISS-ICP (`kiss_icp.kiss_icp.KissICP`, default config) on the same scans;
- peak memory: the process's max RSS (resource.getrusage) after each run — cumulative, so later rows can only grow —
  and on CUDA the peak allocated device memory;
- the cluster network again with the early exit at l1 (`--finest-level 1`: no l0 refinement, a speed option);
- the number of parameters per module;
- the time spent inside the Local Fusers alone (all four levels, per frame, by forward hooks): process CPU time on
  CPU, CUDA events on CUDA (they do not synchronise, so the frame's own latency is timed as without the hooks).
  The fusers are a small part of the whole network, and the paper's cluster-vs-attention gap is a property of the
  fusion step;
- beside the wall-clock latency, the process CPU time per frame (all threads summed), which a busy shared machine
  disturbs less than wall time (with 1 thread it is the latency on an idle core).
The five real frames are replayed forwards and backwards (0 1 2 3 4 3 2 1 0 1 …) so consecutive frames stay
neighbours. Timings on a shared machine are noisy: the table says which machine and how many torch threads, and
each row's host steal (`dvlo.machine.cpu_counters`: the share of the machine's CPU time the hypervisor gave to other
guests while the row ran; "-" off Linux). A row with much steal is slow for reasons outside the code. On CPU the
header also gives a matmul's GFLOP/s on 1 thread and on the benchmark's threads (`dvlo.machine.thread_scaling`),
measured before the rows: what a second thread is worth on the host at that moment.
"""

from __future__ import annotations

import argparse
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dvlo.machine import cpu_counters, cpu_name, format_steal, keep_freed_memory, steal_share, thread_scaling

REPO = Path(__file__).resolve().parents[1]
RAW_DATE = REPO.parent / "shared" / "data" / "kitti-raw-mini" / "2011_09_26"
DRIVE = "2011_09_26_drive_0013_sync"


def replay(n: int, count: int) -> list[int]:
    cycle = list(range(count)) + list(range(count - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(n)]


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)  # a CPU-GPU sync point: without it we would time the kernel launches only


def time_dvlo(cfg, calib, scans, images, order, warmup, device, finest_level=0):
    from dvlo.model import DVLO
    from dvlo.odometry import Odometry

    torch.manual_seed(0)
    odo = Odometry(DVLO(cfg), calib, device, finest_level)
    fusing = FuserClock(odo.model, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, cpu, fuse = [], [], []
    for k, i in enumerate(order):
        sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        odo.step(scans[i], images[i])
        sync(device)
        fuse_ms = fusing.take_ms()  # after the sync: CUDA events are complete
        if k >= warmup:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            fuse.append(fuse_ms)
    gpu = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return np.array(times) * 1000.0, np.array(cpu) * 1000.0, np.array(fuse), gpu, odo.model


class FuserClock:
    """The time spent inside a model's Local Fusers (none: 0). CPU: process CPU time. CUDA: events recorded on the
    stream, read after the caller's synchronisation, so the hooks add no synchronisation of their own."""

    def __init__(self, model, device) -> None:
        self.cuda = device.type == "cuda"
        self.spans: list[list] = []  # [start, end] of each fuser call since the last take_ms (fusers do not nest)
        for fuser in getattr(model, "local_fusers", []):
            fuser.register_forward_pre_hook(self._enter)
            fuser.register_forward_hook(self._leave)

    def _enter(self, mod, inputs) -> None:
        self.spans.append([self._stamp(), None])

    def _leave(self, mod, inputs, output) -> None:  # None: a forward hook's return value would replace the output
        self.spans[-1][1] = self._stamp()

    def _stamp(self):
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.process_time()

    def take_ms(self) -> float:
        """Milliseconds inside the fusers since the last call; on CUDA, call it after a synchronisation."""
        ms = sum(start.elapsed_time(end) if self.cuda else 1000.0 * (end - start) for start, end in self.spans)
        self.spans.clear()
        return ms


def time_kiss(scans, order, warmup):
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    icp = KissICP(load_config(None))  # the default config (voxel size from max range 100 m)
    times, cpu = [], []
    for k, i in enumerate(order):
        pts = scans[i][:, :3].astype(np.float64)
        t0, c0 = time.perf_counter(), time.process_time()
        icp.register_frame(pts, np.array([]))  # no per-point timestamps: no deskew
        if k >= warmup:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return np.array(times) * 1000.0, np.array(cpu) * 1000.0


def param_table(model) -> list[tuple[str, int]]:
    return [(name, sum(p.numel() for p in child.parameters())) for name, child in model.named_children()]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--frames", type=int, default=10, help="timed frames per variant (after warm-up)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 timed frames, 1 warm-up")
    ap.add_argument("--config", choices=("paper", "small"), default="paper", help="model preset (default: paper)")
    ap.add_argument("--malloc", choices=("keep", "default"), default="keep",
                    help="keep: glibc keeps freed memory for reuse, as the dvlo command does "
                         "(dvlo.machine.keep_freed_memory); default: glibc's own thresholds")
    args = ap.parse_args(argv)
    kept = args.malloc == "keep" and keep_freed_memory()
    if args.quick:
        args.frames, args.warmup = 3, 1
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("benchmarks/latency.py: --device cuda given but torch.cuda.is_available() is False")

    from dvlo.data.kitti import read_image, read_scan
    from dvlo.data.kitti_raw import KittiRawDrive
    from dvlo.model.config import PRESETS

    drive = KittiRawDrive(RAW_DATE, DRIVE)
    scans = [read_scan(p) for p in drive.scan_paths]
    images = [read_image(p) for p in drive.image_paths]
    order = replay(args.warmup + args.frames, len(scans))
    base_rss = rss_mib()
    probe = thread_scaling(torch.get_num_threads()) if device.type == "cpu" else None

    rows = []
    models = {}
    for name, changes, finest in [
        (f"DVLO cluster ({args.config})", dict(local_fusion="cluster"), 0),
        ("DVLO attention", dict(local_fusion="attention"), 0),
        ("DVLO conv", dict(local_fusion="conv"), 0),
        ("DVLO lidar-only", dict(modality="lidar-only"), 0),
        ("DVLO cluster, exit at l1 (--finest-level 1)", dict(local_fusion="cluster"), 1),
    ]:
        cfg = PRESETS[args.config](**changes)
        counters = cpu_counters()
        ms, cpu, fuse, gpu, model = time_dvlo(cfg, drive.calib, scans, images, order, args.warmup, device, finest)
        if not finest:  # the early exit runs the same model: no column of its own in the parameter table
            models[name] = model
        fuse_ms = np.median(fuse) if hasattr(model, "local_fusers") else float("nan")
        rows.append((name, np.median(ms), np.percentile(ms, 90), np.median(cpu), fuse_ms, rss_mib(), gpu,
                     steal_share(counters, cpu_counters())))
    counters = cpu_counters()
    ms, cpu = time_kiss(scans, order, args.warmup)
    rows.append(("KISS-ICP (default config)", np.median(ms), np.percentile(ms, 90), np.median(cpu), float("nan"),
                 rss_mib(), float("nan"), steal_share(counters, cpu_counters())))

    print(f"machine: {platform.machine()} {cpu_name()}, {torch.get_num_threads()} torch threads "
          f"of {__import__('os').cpu_count()} CPUs, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    print(f"torch {torch.__version__}; {args.frames} timed frames after {args.warmup} warm-up; "
          f"{len(scans)} real frames of {DRIVE} replayed; scans of {min(len(s) for s in scans)}-"
          f"{max(len(s) for s in scans)} points; process RSS before the models: {base_rss:.0f} MiB; malloc: "
          + ("freed memory kept (keep_freed_memory)" if kept else "glibc's default thresholds"))
    if probe:
        print(probe)
    print()
    print("| method | median ms/frame | p90 ms/frame | median CPU ms/frame | "
          "Local Fusers ms/frame (CPU time; CUDA: events) | peak RSS MiB (cumulative) | peak GPU MiB | "
          "host steal |")
    print("|---|---|---|---|---|---|---|---|")
    for name, med, p90, cpu_ms, fuse_ms, rss, gpu, steal in rows:
        gpu_s = "-" if np.isnan(gpu) else f"{gpu:.0f}"
        fuse_s = "-" if np.isnan(fuse_ms) else f"{fuse_ms:.1f}"
        print(f"| {name} | {med:.1f} | {p90:.1f} | {cpu_ms:.1f} | {fuse_s} | {rss:.0f} | {gpu_s} | "
              f"{format_steal(steal)} |")
    print()
    print("| module | cluster | attention | conv | lidar-only |")
    print("|---|---|---|---|---|")
    tables = [dict(param_table(m)) for m in models.values()]
    names = list(dict.fromkeys(n for t in tables for n in t))
    for n in names + ["total"]:
        vals = [sum(t.values()) if n == "total" else t.get(n) for t in tables]
        print(f"| {n} | " + " | ".join("-" if v is None else f"{v:,}" for v in vals) + " |")


if __name__ == "__main__":
    main()
