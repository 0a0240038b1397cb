"""Streaming latency of DVLO at the paper size vs KISS-ICP, on the real KITTI raw frames of drive 0013.

    .venv/bin/python benchmarks/latency.py                 # CPU, all local-fusion variants, 10 timed frames
    .venv/bin/python benchmarks/latency.py --quick         # smoke run: 3 timed frames
    .venv/bin/python benchmarks/latency.py --device cuda   # GPU (synchronised timings, CUDA peak memory)

What it measures, per frame, batch 1, paper config (64×1800 grid, 384×1296 image):
- `Odometry.step` (encode the new frame once + estimate against the kept previous encoding), median and p90 over
  the timed frames after warm-up, for the three local fusers (cluster = the paper's, attention, conv) and lidar-only;
- KISS-ICP (`dvlo.baselines.KissIcpOdometry`: KISS-ICP's default config, no de-skew) on the same scans;
- peak memory: the process's max RSS (resource.getrusage) after each row's warm-up — cumulative, so later rows can
  only grow — and on CUDA the peak allocated device memory during that warm-up;
- the cluster network again with the early exit at l1 (`--finest-level 1`: no l0 refinement, a speed option);
- the work in matrix products and convolutions per frame (GFLOP, torch's FlopCounterMode, one more frame after
  the timed ones) and, on CPU, the time that work alone would take at the host probe's matmul rate: a floor under
  the latency that no removal of overhead can pass without changing the network;
- the number of parameters per module;
- the time spent inside the Local Fusers alone (all four levels, per frame, by forward hooks): process CPU time on
  CPU, CUDA events on CUDA (they do not synchronise, so the frame's own latency is timed as without the hooks).
  The fusers are a small part of the whole network, and the paper's cluster-vs-attention gap is a property of the
  fusion step;
- beside the wall-clock latency, the process CPU time per frame (all threads summed), which a busy shared machine
  disturbs less than wall time (with 1 thread it is the latency on an idle core).
The five real frames are replayed forwards and backwards (0 1 2 3 4 3 2 1 0 1 …) so consecutive frames stay
neighbours. (At each reversal, every fourth frame, KISS-ICP's constant-velocity guess is two steps off: those frames
took it 103-114 ms against 16-36 on the others, so its p90 says more about the replay than about KISS-ICP. DVLO
has no motion prior.) Every DVLO row streams through its own `Odometry`, and the timed frames interleave those rows: each
frame runs all of them back to back, starting one row later each frame, so that the host's drift falls on every
row alike; each row's ratio to the first is the median of its per-frame ratios. KISS-ICP runs on its own after
them. Timings on a shared machine are noisy: the table says which machine and how many torch threads, and the host
steal during the timed frames (`dvlo.machine.cpu_counters`: the share of the machine's CPU time the hypervisor gave
to other guests; "-" off Linux). Much steal makes a run slow for reasons outside the code. On CPU the header also
gives a matmul's GFLOP/s on 1 thread and on the benchmark's threads (`dvlo.machine.thread_scaling`), measured
before the rows: what a second thread is worth on the host at that moment.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from dvlo.compiled import cache_dir
from dvlo.machine import cpu_counters, cpu_name, format_steal, keep_freed_memory, steal_share, thread_scaling

REPO = Path(__file__).resolve().parents[1]
RAW_DATE = REPO / "data" / "kitti" / "raw-mini" / "2011_09_26"
DRIVE = "2011_09_26_drive_0013_sync"


def replay(n: int, count: int) -> list[int]:
    cycle = list(range(count)) + list(range(count - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(n)]


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)  # a CPU-GPU sync point: without it we would time the kernel launches only


class DvloRunner:
    """One DVLO variant streaming through its own `Odometry` (its own weights, seed 0, and its kept encoding)."""

    def __init__(self, name: str, cfg, calib, device: torch.device, finest_level: int = 0,
                 compile: bool | str = False, static: bool = False) -> None:
        from dvlo.model import DVLO
        from dvlo.odometry import Odometry

        torch.manual_seed(0)
        self.name, self.device = name, device
        self.odo = Odometry(DVLO(cfg).set_static_shapes(static), calib, device, finest_level, compile=compile)
        # (not on a compiled row: the clock's hooks would break its graphs at every Local Fuser)
        timed = hasattr(self.odo.model, "local_fusers") and not compile
        self.fusing = FuserClock(self.odo.model, device) if timed else None

    def step(self, scan: np.ndarray, image: np.ndarray) -> float:
        """One streaming step; the ms spent inside the Local Fusers (NaN: none). The caller times the step."""
        self.odo.step(scan, image)
        sync(self.device)
        return self.fusing.take_ms() if self.fusing else float("nan")  # after the sync: CUDA events are complete


class KissRunner:
    """KISS-ICP 1.3.0 as `dvlo odometry --method kiss-icp` runs it (`dvlo.baselines.KissIcpOdometry`: its default
    config, voxel size from max range 100 m, no de-skew)."""

    def __init__(self, name: str) -> None:
        from dvlo.baselines.kiss_icp import KissIcpOdometry

        self.name, self.device = name, torch.device("cpu")
        self.odo = KissIcpOdometry()

    def step(self, scan: np.ndarray, image: np.ndarray) -> float:
        self.odo.step(scan, image)
        return float("nan")


class FuserClock:
    """The time spent inside a model's Local Fusers. CPU: process CPU time. CUDA: events recorded on the
    stream, read after the caller's synchronisation, so the hooks add no synchronisation of their own."""

    def __init__(self, model, device) -> None:
        self.cuda = device.type == "cuda"
        self.spans: list[list] = []  # [start, end] of each fuser call since the last take_ms (fusers do not nest)
        for fuser in model.local_fusers:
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


class Samples(NamedTuple):
    wall: np.ndarray  # [frames] ms
    cpu: np.ndarray  # [frames] process CPU ms, all threads
    fuse: np.ndarray  # [frames] ms inside the Local Fusers (NaN: none)
    rss: float  # MiB, the process's peak after this runner's warm-up (cumulative)
    gpu: float  # MiB, peak allocated on the device during this runner's warm-up (NaN on CPU)


def time_interleaved(runners, scans, images, order, warmup) -> dict[str, Samples]:
    """Time every runner on the same frames, interleaved frame by frame.

    The warm-up runs runner by runner, so that each one's memory is read after its own first frames. Then each
    timed frame runs all runners back to back, starting one runner later each frame: a drift of the host's speed
    falls on every runner alike. (Timed one after the other in blocks of frames, the cluster network, the first
    row, took 153.0 ms a frame against 120.6 for attention on this project's AMD host; a loop alternating the two
    a minute later gave 118.1 and 124.9.)
    """
    mem = {}
    for r in runners:
        cuda = r.device.type == "cuda"
        if cuda:
            torch.cuda.reset_peak_memory_stats(r.device)
        for i in order[:warmup]:
            r.step(scans[i], images[i])
        mem[r.name] = (rss_mib(), torch.cuda.max_memory_allocated(r.device) / 2**20 if cuda else float("nan"))
    runs = {r.name: ([], [], []) for r in runners}
    for k, i in enumerate(order[warmup:]):
        for j in range(len(runners)):
            r = runners[(k + j) % len(runners)]
            sync(r.device)
            t0, c0 = time.perf_counter(), time.process_time()
            fuse_ms = r.step(scans[i], images[i])
            wall, cpu, fuse = runs[r.name]
            wall.append(1000.0 * (time.perf_counter() - t0))
            cpu.append(1000.0 * (time.process_time() - c0))
            fuse.append(fuse_ms)
    return {name: Samples(*map(np.array, runs[name]), *mem[name]) for name in runs}


def dense_gflop(runner: DvloRunner, scan: np.ndarray, image: np.ndarray) -> float:
    """GFLOP of one streaming step spent in matrix products and convolutions (torch's FlopCounterMode: mm, addmm,
    bmm, convolution, attention), the part of the work that a matmul's rate bounds. Gathers, top-K, softmax and
    the other elementwise ops are not counted, so the floor it gives is a lower bound."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        runner.step(scan, image)
    return counter.get_total_flops() / 1e9


def param_table(model) -> list[tuple[str, int]]:
    return [(name, sum(p.numel() for p in child.parameters())) for name, child in model.named_children()]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--frames", type=int, default=10, help="timed frames per variant (after warm-up)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 timed frames, 1 warm-up")
    ap.add_argument("--compile", action="store_true",
                    help="add rows: the cluster network with static shapes, eager and through torch.compile "
                         "(Odometry(compile=True); on CUDA also with CUDA graphs); each row's first three frames "
                         "(the compile) are reported and kept out of the timed frames")
    ap.add_argument("--json", type=Path, help="also write the rows here (timing.json-style, for scripts)")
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

    runners = [
        DvloRunner(f"DVLO cluster ({args.config})", PRESETS[args.config](local_fusion="cluster"), drive.calib, device),
        DvloRunner("DVLO attention", PRESETS[args.config](local_fusion="attention"), drive.calib, device),
        DvloRunner("DVLO conv", PRESETS[args.config](local_fusion="conv"), drive.calib, device),
        DvloRunner("DVLO lidar-only", PRESETS[args.config](modality="lidar-only"), drive.calib, device),
        DvloRunner("DVLO cluster, exit at l1 (--finest-level 1)", PRESETS[args.config](local_fusion="cluster"),
                   drive.calib, device, finest_level=1),
    ]
    compile_s: dict[str, list[float]] = {}  # row -> seconds of each of its first three frames (the compile)
    if args.compile:
        rows = [("static shapes, eager", False), ("compiled", True)]
        if device.type == "cuda":
            rows.append(("compiled, CUDA graphs", "reduce-overhead"))
        for label, how in rows:
            r = DvloRunner(f"DVLO cluster ({args.config}), {label}", PRESETS[args.config](local_fusion="cluster"),
                           drive.calib, device, compile=how, static=True)
            if how:
                print(f"compiling the row {r.name!r} (minutes on a CPU, less with inductor's cache in "
                      f"{cache_dir()})", file=sys.stderr, flush=True)
            compile_s[r.name] = []
            for i in replay(3, len(scans)):  # compiles both stages (the first frame has no estimate)
                t0 = time.perf_counter()
                r.step(scans[i], images[i])
                compile_s[r.name].append(time.perf_counter() - t0)
            r.odo.reset()
            runners.append(r)
    counters = cpu_counters()
    dvlo = time_interleaved(runners, scans, images, order, args.warmup)
    # KISS-ICP on its own afterwards, as it runs when deployed: between DVLO steps, whose working set is many times
    # the last-level cache, its voxel map would be evicted every frame.
    kiss = time_interleaved([KissRunner("KISS-ICP (default config)")], scans, images, order, args.warmup)
    steal = steal_share(counters, cpu_counters())
    base = dvlo[runners[0].name].wall
    after = replay(len(order) + 1, len(scans))[-1]  # the frame that follows the timed ones in each stream
    gflop = {r.name: dense_gflop(r, scans[after], images[after]) for r in runners}
    # the early exit runs the same model as the first row: no column of its own in the parameter table
    models = {r.name: r.odo.model for r in runners[:4]}

    print(f"machine: {platform.machine()} {cpu_name()}, {torch.get_num_threads()} torch threads "
          f"of {__import__('os').cpu_count()} CPUs, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    print(f"torch {torch.__version__}; {args.frames} timed frames after {args.warmup} warm-up, the rows interleaved "
          f"frame by frame; {len(scans)} real frames of {DRIVE} replayed; scans of {min(len(s) for s in scans)}-"
          f"{max(len(s) for s in scans)} points; process RSS before the models: {base_rss:.0f} MiB; malloc: "
          + ("freed memory kept (keep_freed_memory)" if kept else "glibc's default thresholds")
          + f"; host steal during the timed frames: {format_steal(steal)}")
    if probe:
        print(probe)
    for name, first in compile_s.items():
        print(f"{name}: its first three frames took " + ", ".join(f"{t:.1f}" for t in first) + " s (the compile)")
    print()
    print("| method | median ms/frame | p90 ms/frame | × the first row (median of per-frame ratios) | "
          "median CPU ms/frame | Local Fusers ms/frame (CPU time; CUDA: events) | "
          "peak RSS MiB (after its warm-up, cumulative) | peak GPU MiB (during its warm-up) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m in {**dvlo, **kiss}.items():
        ratio = f"{np.median(m.wall / base):.3f}" if name in dvlo else "-"  # KISS-ICP's frames are not paired
        fuse = np.median(m.fuse)
        print(f"| {name} | {np.median(m.wall):.1f} | {np.percentile(m.wall, 90):.1f} | {ratio} | "
              f"{np.median(m.cpu):.1f} | {'-' if np.isnan(fuse) else f'{fuse:.1f}'} | {m.rss:.0f} | "
              f"{'-' if np.isnan(m.gpu) else f'{m.gpu:.0f}'} |")
    print()
    # The floor: the dense work alone, at the probe's rate for a large square matmul on the benchmark's threads
    # (the network's products are thinner, [13k, 128] x [128, 64] at l0, and ran at 0.6-0.7 of it on one thread).
    print("| method | GFLOP/frame in matrix products and convolutions | that work at the probe's rate, ms "
          "(a floor) | median ms/frame ÷ floor |")
    print("|---|---|---|---|")
    for name, g in gflop.items():
        cells = "- | -"  # CUDA: no probe
        if probe:
            floor = 1000.0 * g / probe.many
            cells = f"{floor:.1f} | {np.median(dvlo[name].wall) / floor:.1f}"
        print(f"| {name} | {g:.2f} | {cells} |")
    print()
    if args.json:
        rows = {name: {"median_ms": float(np.median(m.wall)), "p90_ms": float(np.percentile(m.wall, 90)),
                       "median_cpu_ms": float(np.median(m.cpu)), "peak_rss_mib": m.rss,
                       "peak_gpu_mib": None if np.isnan(m.gpu) else m.gpu,
                       "gflop": gflop.get(name),
                       "floor_ms": 1000.0 * gflop[name] / probe.many if probe and name in gflop else None}
                for name, m in {**dvlo, **kiss}.items()}
        result = {"device": str(device), "device_name": torch.cuda.get_device_name(device) if device.type == "cuda"
                  else cpu_name(), "threads": torch.get_num_threads(), "torch": torch.__version__,
                  "config": args.config, "frames": args.frames, "warmup": args.warmup, "compile_s": compile_s,
                  "rows": rows}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(args.json)
    print("| module | cluster | attention | conv | lidar-only |")
    print("|---|---|---|---|---|")
    tables = [dict(param_table(m)) for m in models.values()]
    names = list(dict.fromkeys(n for t in tables for n in t))
    for n in names + ["total"]:
        vals = [sum(t.values()) if n == "total" else t.get(n) for t in tables]
        print(f"| {n} | " + " | ".join("-" if v is None else f"{v:,}" for v in vals) + " |")


if __name__ == "__main__":
    main()
