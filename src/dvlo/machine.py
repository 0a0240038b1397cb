"""What machine a measurement ran on, for every benchmark table and timing.json."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
KEEP_FREED_BYTES = 1 << 30  # both thresholds of keep_freed_memory


def cpu_name() -> str:
    """The CPU model: platform.processor() is often empty on Linux, so /proc/cpuinfo's model name comes first."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_description() -> str:
    return f"{platform.machine()} {cpu_name()}"


def keep_freed_memory() -> bool:
    """Make glibc's malloc serve large blocks from its heap and keep freed memory for reuse; True if it took effect.

    PyTorch's CPU tensors come straight from malloc. By default glibc maps every block above its adaptive mmap
    threshold (at most 32 MB, which the image branch's maps at the paper size exceed) with mmap and unmaps it on
    free, so such a tensor costs a page fault per 4 KiB page each time it is allocated. On the streaming step that
    was 1000-7000 faults a frame, depending on the heap's history, and `benchmarks/latency.py` ran the paper network
    at 111-138 ms a frame where the same code ran 91-98 ms with this setting (docs/performance-log.md). With both
    thresholds at 1 GiB the freed blocks stay in the heap and the next frame reuses most of their pages. The RSS
    stays at its peak instead of falling between frames. A process-wide setting: the `dvlo` command applies it unless
    DVLO_KEEP_FREED_MEMORY=0; library users call it once. No effect (False) off glibc.
    """
    if os.environ.get("DVLO_KEEP_FREED_MEMORY", "1") == "0":
        return False
    try:  # confstr answers at once (platform.libc_ver reads the interpreter's binary: 4 ms at every start)
        if not (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc"):
            return False
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (ValueError, OSError, AttributeError):  # no such confstr name off glibc; no libc or no mallopt
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, KEEP_FREED_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, KEEP_FREED_BYTES))


_flush_depth = 0  # nesting of denormals_flushed()


@contextmanager
def denormals_flushed():
    """Within the block the CPU treats denormal floats (|x| < 1.2e-38) as zero; after it, as IEEE says again.

    A trained network makes denormals, and the CPU computes them on a slow path tens of times slower: a step of
    `dvlo train` from the shipped checkpoint ran at 2.9 pairs/s, and at 8.8 with them flushed; streaming it took
    105 ms a frame against 70-79, the poses bit-identical (small preset, one thread, 2026-12-18,
    docs/performance-log.md). `Odometry.step` and the training step run in this block. Only there: flushing for the
    whole process made scipy's cKDTree crash (a segmentation fault building the simulator's road for one seed).
    The mode is per thread; torch's intra-op threads keep the one they started with, so a pool first started in
    the block flushes for good (its threads run torch's kernels only). DVLO_FLUSH_DENORMALS=0 turns it off.
    """
    global _flush_depth
    if os.environ.get("DVLO_FLUSH_DENORMALS", "1") == "0":
        yield
        return
    import torch

    if _flush_depth == 0:
        torch.set_flush_denormal(True)
    _flush_depth += 1
    try:
        yield
    finally:
        _flush_depth -= 1
        if _flush_depth == 0:
            torch.set_flush_denormal(False)


def matmul_gflops(threads: int, n: int = 1024, repeats: int = 10) -> float:
    """GFLOP/s of an n×n float32 matmul on `threads` torch threads, the best of `repeats`: what the host's cores
    deliver to dense work right now. Restores torch's thread count.

    A benchmark prints it for 1 thread and for its own count beside its timings. On this project's 2-CPU cloud
    machine the second thread was worth anywhere from 1.06× to 1.98× to a plain matmul within one hour of
    2026-12-17, where the network had once run 1.7× faster on 2 threads: without the probe, a slow 2-thread table
    reads as slow code.
    """
    import time

    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b  # warm-up: the thread pool and the library's first-call setup
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    return 2.0 * n**3 / best / 1e9


class ThreadProbe(NamedTuple):
    """The matmul probe's GFLOP/s on 1 thread and on `threads` threads; str() is a benchmark header's line."""

    one: float
    many: float  # on `threads` threads (the same as `one` for 1 thread)
    threads: int

    def __str__(self) -> str:
        if self.threads <= 1:
            return f"host probe: a 1024² float32 matmul runs at {self.one:.0f} GFLOP/s on 1 thread"
        return (f"host probe: a 1024² float32 matmul runs at {self.one:.0f} GFLOP/s on 1 thread and {self.many:.0f} "
                f"on {self.threads} (×{self.many / self.one:.2f})")


def thread_scaling(threads: int) -> ThreadProbe:
    """The matmul probe on 1 and on `threads` threads: what a second thread is worth on the host at that moment."""
    one = matmul_gflops(1)
    return ThreadProbe(one, matmul_gflops(threads) if threads > 1 else one, max(threads, 1))


def cpu_counters(stat: str | Path = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) CPU time of the whole machine since boot, in clock ticks; None where /proc/stat is missing.

    Steal is time the hypervisor ran other guests while this VM's CPUs had work: on an oversubscribed cloud host it
    slows every measurement (by 2× on this project's machine on 2026-12-14) without showing as a busy process.
    """
    try:
        fields = Path(stat).read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal; guest time is already inside user and nice.
    ticks = [int(v) for v in fields[1:9]]
    return ticks[7], sum(ticks)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share (0..1) of the machine's CPU time stolen between two `cpu_counters()` readings; None if unknown."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def format_steal(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f} %"
