"""The prepared GPU check: three measurements in one run, one JSON of results (`benchmarks/gpu_check.sh` runs it).

    .venv/bin/python benchmarks/gpu_check.py --out gpu-check              # on a machine with CUDA: under 5 minutes
    .venv/bin/python benchmarks/gpu_check.py --device cpu --smoke --out X  # the same steps on the CPU, tiny sizes

1. the CPU/CUDA agreement test (`tests/test_model_shapes.py::test_cpu_and_cuda_agree`; it skips without CUDA);
2. `benchmarks/latency.py --device DEVICE --compile`: the streaming step of every variant eagerly, and the cluster
   network with static shapes eagerly, compiled (torch.compile, inductor's Triton kernels on CUDA) and compiled
   with CUDA graphs (mode "reduce-overhead"), with its JSON (`--smoke`: the small preset, 3 frames, no compiled
   row);
3. a timed run of `dvlo train --config paper` (200 steps, batch 8; `--smoke`: 3 steps of the small preset) on a
   sequence simulated first (the GPU machine has no data): pairs/s from its log and the wall time.
Writes OUT/gpu_check.json, plus each step's raw output beside it. A step that fails is recorded with its exit code
and the end of its output, and the others still run; the exit code is 1 if any step failed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from train_throughput import logged_rates  # benchmarks/, this script's folder, is on sys.path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def run(cmd: list[str], log: Path, env: dict | None = None, timeout: float = 600) -> dict:
    """Run one step, its stdout + stderr into `log` -> {"rc", "wall_s", "tail"}."""
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=REPO, env={**os.environ, **(env or {})}, capture_output=True, text=True,
                              timeout=timeout)
        rc, out = done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired as e:
        rc, out = 124, f"{e.stdout or ''}{e.stderr or ''}\ntimed out after {timeout:.0f} s"
    log.write_text(out if isinstance(out, str) else out.decode(errors="replace"))
    return {"rc": rc, "wall_s": round(time.monotonic() - t0, 1), "tail": str(out)[-1500:]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--out", type=Path, default=Path("gpu-check"))
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, to test the script itself on a CPU")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    import torch

    result: dict = {"device": args.device, "torch": torch.__version__, "smoke": args.smoke,
                    "cuda_available": torch.cuda.is_available(),
                    "device_name": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
                    "date": time.strftime("%Y-%m-%d %H:%M:%S")}

    # 1. agreement (pytest's exit 0 also when it skips: the summary line says which)
    step = run([str(BIN / "python"), "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                "tests/test_model_shapes.py::test_cpu_and_cuda_agree"], out / "agreement.txt")
    lines = step["tail"].strip().splitlines()
    step["summary"] = lines[-1] if lines else ""
    result["agreement"] = step

    # 2. latency, eager and compiled
    # (the smoke run leaves the compiled row out: graph capture alone takes minutes on a CPU)
    lat = ["--quick", "--config", "small"] if args.smoke else ["--frames", "20", "--compile"]
    step = run([str(BIN / "python"), "benchmarks/latency.py", "--device", args.device,
                "--json", str(out / "latency.json"), *lat], out / "latency.md")
    if step["rc"] == 0:
        step["result"] = json.loads((out / "latency.json").read_text())
    result["latency"] = step

    # 3. a timed training run on freshly simulated frames
    data = out / "sim"
    frames, config, steps = ("24", "small", "3") if args.smoke else ("120", "paper", "200")
    sim = run([str(BIN / "dvlo"), "simulate", "--out", str(data), "--sequences", "00,01", "--frames", frames,
               "--seed", "7", "--workers", str(max(1, min(8, (os.cpu_count() or 2) - 1)))], out / "simulate.txt")
    train_dir = out / "train"
    step = {"simulate": sim}
    if sim["rc"] == 0:
        step |= run([str(BIN / "dvlo"), "train", "--data", str(data), "--train", "00", "--val", "01", "--config",
                     config, "--device", args.device, "--batch-size", "8", "--max-steps", steps, "--log-every",
                     "1" if args.smoke else "20", "--workers", "2", "--no-augment", "--out", str(train_dir)],
                    out / "train.txt")
        if step["rc"] == 0:
            step["pairs_per_s"], step["pairs_per_s_median"] = logged_rates(train_dir / "log.csv")
    else:
        step["rc"] = sim["rc"]
    result["train"] = step

    failed = [k for k in ("agreement", "latency", "train") if result[k]["rc"] != 0]
    result["failed"] = failed
    tmp = out / ".gpu_check.json.tmp"
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(out / "gpu_check.json")
    print(json.dumps({k: result[k] for k in ("device", "device_name", "failed")}))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
