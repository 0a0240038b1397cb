"""`dvlo demo`: what `make demo` runs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.options import check_device


@app.command("demo", epilog="Examples:\n\n  dvlo demo --out out/demo\n\n  dvlo demo --out out/quick --frames 5")
def demo_cmd(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder (the simulated data is cached here)."),
    checkpoint: Path = typer.Option(None, "--checkpoint", help="DVLO checkpoint; default: the shipped one."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
    workers: int = typer.Option(2, "--workers", help="Simulator processes for the first run."),
    frames: int = typer.Option(
        None, "--frames", min=2,
        help="Simulate and run only N frames, a quick check end to end (default: the whole demo sequence). Under "
        "100 m of driving there is no t_rel or r_rel, only the ATE.",
    ),
) -> None:
    """Simulate a held-out sequence, run the shipped DVLO checkpoint (alone and with direct alignment) and KISS-ICP on
    it, evaluate and plot them."""
    from dvlo.demo import DemoData, format_summary, run_demo  # here, not at the top: dvlo.data imports torch

    spec = DemoData() if frames is None else replace(DemoData(), frames=frames)
    summary = run_demo(out, checkpoint, device, spec=spec, workers=workers)
    typer.echo(format_summary(summary))
    methods, seq = list(summary["methods"]), summary["sequence"]
    typer.echo(f"\nfigure:      {summary['figure']}"
               f"\nmetrics:     {', '.join(f'{out}/{m}/metrics.json' for m in methods)}"
               f"\ntrajectories: {', '.join(f'{out}/{m}/{seq}.txt' for m in methods)}"
               f"\nsummary:     {out}/summary.json")
