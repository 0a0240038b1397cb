"""`dvlo benchmark`: the paper's tables (1, 5, 6), sensor degradation and runtime, on any set of checkpoints."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.options import check_device, writable_dir
from dvlo.errors import DvloInputError


@app.command(
    "benchmark",
    epilog=(
        "Example:  dvlo benchmark --data data/simtest --sequences 21-24 "
        "--variant fused=runs/ablations/fused/best.pt --variant lidar-only=runs/ablations/lidar-only/best.pt "
        "--variant kiss-icp --degrade none,camera-black,lidar-16 --out runs/benchmark"
    ),
)
def benchmark_cmd(
    data: Path = typer.Option(..., "--data", metavar="ROOT", help="KITTI odometry root with poses/ (ground truth)."),
    sequences: str = typer.Option(..., "--sequences", help="Sequences to run, e.g. 21,22 or 21-24."),
    variant: list[str] = typer.Option(
        ..., "--variant", metavar="NAME=CKPT.pt|kiss-icp",
        help="A DVLO checkpoint (its config labels the row) or kiss-icp. Repeat; rows keep this order.",
    ),
    out: Path = typer.Option(..., "--out", metavar="DIR", help="Output folder: tables, PNGs, results.json, poses."),
    degrade: str = typer.Option(
        "none", "--degrade",
        help="Comma list of none, camera-black, camera-overexposed (middle third of the frames, or NAME@A-B), "
             "lidar-32, lidar-16. The first is the one tables 1, 5, 6 and runtime use.",
    ),
    frames: int = typer.Option(None, "--frames", min=2, help="Only the first N frames of each sequence."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
    threads: int = typer.Option(None, "--threads", min=1, help="torch threads (recorded in the runtime table)."),
    plot_3d: bool = typer.Option(True, "--plot-3d/--no-plot-3d", help="Also draw 3D trajectories (fig. 5-6)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="tqdm progress bars."),
) -> None:
    """Run every variant over every sequence (under every degradation), evaluate with the KITTI metric, and write
    DIR/tables.md (table 1: accuracy per sequence; table 5: LoF/GoF ablation; table 6: local fusion strategy with
    ms/frame; degradation; runtime with machine and threads), one DIR/NAME.md per table, DIR/results.json with every
    number, DIR/poses/DEG/VARIANT/SEQ.txt, and the figures DIR/trajectories[_3d]/DEG_SEQ.png and
    DIR/errors_by_length_DEG.png. Every input is checked before anything runs.
    """
    import torch

    from dvlo.cli.train import parse_sequences
    from dvlo.experiments.benchmark import load_variants, parse_variant, run_benchmark, write_outputs
    from dvlo.experiments.degrade import parse_degradation

    if threads is not None:
        torch.set_num_threads(threads)
    if not data.is_dir():
        raise DvloInputError(data, "--data folder not found")
    specs: dict[str, str] = {}
    for text in variant:
        name, spec = parse_variant(text)
        if name in specs:
            raise DvloInputError(None, f"variant name {name!r} given twice: name them NAME=CKPT.pt")
        specs[name] = spec
    degs = [parse_degradation(d) for d in degrade.split(",") if d.strip()]
    if not degs:
        raise DvloInputError(None, "--degrade is empty: use e.g. none,lidar-16")
    variants = load_variants(specs)
    writable_dir(out)
    result = run_benchmark(data, parse_sequences(sequences), variants, degs, frames, device, progress)
    write_outputs(result, out, plot_3d=plot_3d)
    typer.echo((out / "tables.md").read_text())
