"""`dvlo demo`: the main job end to end on the embedded default data.

Named steps: simulate a held-out sequence (cached), run the shipped DVLO checkpoint (alone, and refined by direct
alignment) and KISS-ICP over it, evaluate each against the ground truth, draw the trajectories in one figure, print
the table and where the files are.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from dvlo.data.kitti import KittiOdometrySequence
from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic


@dataclass(frozen=True)
class DemoData:
    """The demo's sequence. Its seed and sequence number are used by no training run (see MODEL_CARD.md)."""

    sequence: str = "20"
    seed: int = 2026
    frames: int = 200
    preset: str = "mixed"


def demo_sequence(root: Path, spec: DemoData, workers: int = 2) -> KittiOdometrySequence:
    """Simulate the sequence unless this exact spec is already on disk (a stamp records the arguments)."""
    stamp = root / f"demo-{spec.sequence}.json"
    wanted = json.dumps(asdict(spec), sort_keys=True)
    if stamp.is_file() and stamp.read_text() == wanted:
        try:
            return KittiOdometrySequence(root, spec.sequence)
        except DvloInputError:
            pass  # damaged cache: simulate again
    from dvlo.sim.config import SimConfig
    from dvlo.sim.pipeline import simulate

    cfg = SimConfig.for_preset(spec.preset, seed=spec.seed, frames=spec.frames)
    simulate(root, [spec.sequence], cfg, workers=workers)
    write_text_atomic(stamp, wanted)
    return KittiOdometrySequence(root, spec.sequence)


def run_demo(out: Path, checkpoint: Path | None, device: str = "cpu", spec: DemoData = DemoData(),
             workers: int = 2) -> dict:
    from dvlo.checkpoint import shipped_checkpoint
    from dvlo.metrics.report import evaluate_trajectories
    from dvlo.pipeline import COMPARED, LABELS, make_odometry, run_sequence, write_run
    from dvlo.viz.trajectory_plots import plot_pairs, plot_trajectories

    checkpoint = checkpoint or shipped_checkpoint()
    seq = demo_sequence(out / "data", spec, workers)  # load (simulated once, then cached)
    estimates, timings = {}, {}
    for name, method, align in COMPARED:  # run, write poses
        odo = make_odometry(method, seq.calib, checkpoint, device, align=align)
        run = run_sequence(seq, odo, name, device)
        write_run(run, out / name)
        estimates[name], timings[name] = run.poses_cam0, run.timing()
    metrics = {}
    for m, est in estimates.items():  # evaluate
        metrics[m] = evaluate_trajectories({seq.name: (seq.poses, est)}, out / m)
        plot_pairs(out / m, {seq.name: (seq.poses, est)}, label=m)
    figure = out / "demo.png"  # write results
    plot_trajectories(figure, seq.poses, {LABELS[m]: est for m, est in estimates.items()},
                      title=f"Simulated sequence {seq.name} ({spec.preset}, seed {spec.seed}, {len(seq)} frames)")
    summary = {
        "sequence": seq.name,
        "data": str(out / "data"),
        "checkpoint": str(checkpoint),
        "figure": str(figure),
        "methods": {m: {**metrics[m]["sequences"][seq.name], **timings[m]} for m in estimates},
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def format_summary(summary: dict) -> str:
    def cell(v, fmt):
        return "-" if v is None else format(v, fmt)

    rows = [f"{'method':10} {'t_rel %':>8} {'r_rel °/100m':>13} {'ATE m':>8} {'ms/frame':>9} {'device':>7} {'threads':>8}"]
    for m, s in summary["methods"].items():
        rows.append(f"{m:10} {cell(s.get('t_rel'), '.2f'):>8} {cell(s.get('r_rel'), '.2f'):>13} "
                    f"{cell(s.get('ate_rmse'), '.3f'):>8} {s['ms_per_frame_median']:>9.1f} {s['device']:>7} "
                    f"{s['threads']:>8}")
    return "\n".join(rows)
