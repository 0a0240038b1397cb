"""`dvlo flow ...`: scene flow on the FlyingThings3D subset and on the simulator's extras (spec scene-flow.md).

For now `dvlo flow evaluate` scores a baseline predictor. `--checkpoint` is reserved for the flow network, which is
not built yet: giving it stops with a clear error, never with made-up numbers.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.errors import DvloInputError

flow_app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode=None)
app.add_typer(
    flow_app,
    name="flow",
    help="Scene flow (camera + LiDAR) on the FlyingThings3D subset or the simulator's flow extras.",
)


class FlowFormat(str, Enum):
    things = "things"  # FlyingThings3D subset: ROOT/{train,val}/image_clean/left/...
    sim = "sim"  # `dvlo simulate --with-flow` output: ROOT/sequences/XX + ROOT/extras/XX


class Baseline(str, Enum):
    zero = "zero"  # predicts no motion


_EPILOG = """\b
Examples:
  dvlo flow evaluate --data data/flyingthings3d_subset --format things --split val --baseline zero --out runs/ft3d-zero
  dvlo flow evaluate --data data/sim --format sim --split all --baseline zero --out runs/sim-zero

\b
Layouts:
  things: ROOT/SPLIT/image_clean/left/NNNNNNN.png, disparity/left/NNNNNNN.pfm,
          disparity_change/left/into_future/NNNNNNN.pfm, flow/left/into_future/NNNNNNN.flo (or .pfm),
          flow_occlusions/left/into_future/NNNNNNN.png; one pair per forward-flow file.
  sim:    ROOT/sequences/XX/{velodyne,image_2,calib.txt} and ROOT/extras/XX/{depth_2,flow_2,flow_occ_2,
          scene_flow,moving}/NNNNNN.*; pairs i -> i+1.
"""


@flow_app.command("evaluate", epilog=_EPILOG)
def evaluate_cmd(
    data: Path = typer.Option(..., "--data", help="Dataset root."),
    fmt: FlowFormat = typer.Option(FlowFormat.things, "--format", help="Dataset layout."),
    split: str = typer.Option(
        None, "--split", help="things: the split folder, train or val (default val). sim: 'all' (default) or "
        "sequences like 00,03."
    ),
    baseline: Baseline = typer.Option(None, "--baseline", help="Evaluate a baseline predictor."),
    checkpoint: Path = typer.Option(None, "--checkpoint", help="Evaluate a trained flow network (not built yet)."),
    out: Path = typer.Option(..., "--out", help="Folder for metrics.json."),
    limit: int = typer.Option(None, "--limit", min=1, help="Evaluate only the first N pairs."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Score a predictor on a split: EPE2D, ACC1px, EPE3D (all and non-occluded), ACC.05, pooled over all pairs.

    Points are a fixed 8192 per cloud (seed 0), so the numbers repeat exactly. Writes OUT/metrics.json.
    """
    from dvlo.flow.evaluate import BASELINES, check_out_dir, evaluate_flow, open_flow_dataset, write_metrics_json
    from dvlo.flow.metrics import format_metrics

    if baseline is not None and checkpoint is not None:
        raise DvloInputError(checkpoint, "give either --baseline or --checkpoint, not both")
    if checkpoint is not None:
        # Issue 7: the network comes after the DVLO fusion modules land. No fake numbers meanwhile.
        raise DvloInputError(checkpoint, "the flow network is not built yet: only --baseline zero can be evaluated")
    if baseline is None:
        raise DvloInputError(None, "nothing to evaluate: give --baseline zero (or, later, --checkpoint CK)")
    predictor = BASELINES[baseline.value]()

    out = check_out_dir(out)
    split = split or ("val" if fmt is FlowFormat.things else "all")
    dataset = open_flow_dataset(data, fmt.value, split)
    result = evaluate_flow(dataset, predictor, limit=limit, progress=progress, desc=f"flow eval {fmt.value}/{split}")
    typer.echo(format_metrics(result, f"{predictor.name} baseline on {data} ({fmt.value}, split {split})"))
    write_metrics_json(out / "metrics.json", result)
    typer.echo(f"wrote {out / 'metrics.json'}")
