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
    """Simulate a held-out sequence, run the shipped DVLO checkpoint (alone and with direct alignment) and KISS-ICP on
    it, evaluate and plot them."""
    from dvlo.demo import format_summary, run_demo

    summary = run_demo(out, checkpoint, device, workers=workers)
    typer.echo(format_summary(summary))
    methods, seq = list(summary["methods"]), summary["sequence"]
    typer.echo(f"\nfigure:      {summary['figure']}"
               f"\nmetrics:     {', '.join(f'{out}/{m}/metrics.json' for m in methods)}"
               f"\ntrajectories: {', '.join(f'{out}/{m}/{seq}.txt' for m in methods)}"
               f"\nsummary:     {out}/summary.json")
