"""`dvlo demo`: what `make demo` runs."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app


@app.command("demo", epilog="Example:  dvlo demo --out out/demo")
def demo_cmd(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder (the simulated data is cached here)."),
    checkpoint: Path = typer.Option(None, "--checkpoint", help="DVLO checkpoint; default: the shipped one."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    workers: int = typer.Option(2, "--workers", help="Simulator processes for the first run."),
) -> None:
    """Simulate a held-out sequence, run the shipped DVLO checkpoint and KISS-ICP on it, evaluate and plot both."""
    from dvlo.demo import format_summary, run_demo

    summary = run_demo(out, checkpoint, device, workers=workers)
    typer.echo(format_summary(summary))
    typer.echo(f"\nfigure:      {summary['figure']}\nmetrics:     {out}/dvlo/metrics.json, {out}/kiss-icp/metrics.json"
               f"\ntrajectories: {out}/dvlo/{summary['sequence']}.txt, {out}/kiss-icp/{summary['sequence']}.txt"
               f"\nsummary:     {out}/summary.json")
