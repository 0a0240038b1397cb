"""The benchmark behind the paper's tables, on any set of checkpoints: every variant over every sequence (and every
sensor degradation asked for), evaluated as the KITTI devkit does, written as markdown tables, PNGs and one JSON.

    variants = load_variants({"fused": "runs/ablations/fused/best.pt", "kiss-icp": "kiss-icp"})
    result = run_benchmark("data/simtest", ["21", "22"], variants, degradations=["none", "lidar-16"])
    write_outputs(result, "runs/benchmark")

Tables (docs/experiments.md): table 1 (accuracy per sequence), table 5 (Local/Global Fuser ablation; rows are the
fused variants whose Local Fuser is the paper's clustering or none), table 6 (local fusion strategy with per-frame
time; rows are the fused variants with a Local Fuser), the degradation table and the runtime table. Rows are
labelled from each checkpoint's own config, so a mislabelled `--variant` name cannot put a row in the wrong table.
Degradations are applied to the frames before `odometry.step` is timed, so ms/frame is the odometry's alone.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvlo.machine import machine_description

from dvlo.errors import DvloInputError
from dvlo.experiments.degrade import Degradation, DegradedSequence, parse_degradation

KISS = "kiss-icp"


@dataclass
class Variant:
    """One row of the tables: a DVLO checkpoint or KISS-ICP."""

    name: str  # the row label given by the user
    method: str  # "dvlo" or "kiss-icp"
    checkpoint: Path | None = None  # DVLO only
    config: object | None = None  # DVLOConfig read from the checkpoint (DVLO only)

    def describe(self) -> str:
        """What the checkpoint's config says the variant is (labels every row)."""
        if self.method == KISS:
            return "KISS-ICP (LiDAR, classical)"
        c = self.config
        if c.modality == "lidar-only":
            return "DVLO LiDAR-only"
        return f"DVLO fused, LoF {c.local_fusion}, GoF {c.global_fusion}"

    def to_dict(self) -> dict:
        return {"name": self.name, "method": self.method, "describe": self.describe(),
                "checkpoint": None if self.checkpoint is None else str(self.checkpoint),
                "config": None if self.config is None else self.config.to_dict()}


def parse_variant(text: str) -> tuple[str, str]:
    """'NAME=PATH' -> (NAME, PATH); 'kiss-icp' -> ('kiss-icp', 'kiss-icp'); a bare PATH -> (its stem, PATH)."""
    name, sep, spec = text.partition("=")
    if not sep:
        return (KISS, KISS) if text == KISS else (Path(text).stem, text)
    if not name or not spec:
        raise DvloInputError(None, f"bad --variant {text!r}: use NAME=CHECKPOINT.pt or kiss-icp")
    return name, spec


def load_variants(specs: dict[str, str | Path]) -> list[Variant]:
    """{NAME: checkpoint path or "kiss-icp"} -> variants, every checkpoint read and validated up front."""
    from dvlo.checkpoint import read_checkpoint
    from dvlo.model.config import DVLOConfig

    if not specs:
        raise DvloInputError(None, "no variants: give at least one --variant NAME=CHECKPOINT.pt or --variant kiss-icp")
    out = []
    for name, spec in specs.items():
        if str(spec) == KISS:
            out.append(Variant(name, KISS))
            continue
        path = Path(spec)
        payload = read_checkpoint(path)  # DvloInputError for a missing or foreign file
        try:
            config = DVLOConfig.from_dict(payload["config"])
        except ValueError as e:
            raise DvloInputError(path, f"checkpoint config is invalid ({str(e).splitlines()[0]})") from None
        out.append(Variant(name, "dvlo", path, config))
    return out


@dataclass
class Cell:
    """One (degradation, variant) pass over every sequence."""

    metrics: dict  # dvlo.metrics.report.metrics_dict: {"sequences", "mean", "pooled"}
    timing: dict  # ms/frame median and p90 over every step of every sequence (first frames excluded)
    poses: dict[str, np.ndarray]  # sequence -> estimated cam0 poses [n, 4, 4]
    errors: dict[str, np.ndarray] = field(repr=False, default_factory=dict)  # sequence -> segment errors [S, 4]


@dataclass
class BenchmarkResult:
    variants: list[Variant]
    sequences: list[str]
    degradations: list[Degradation]
    gt: dict[str, np.ndarray]  # sequence -> ground-truth cam0 poses [n, 4, 4]
    cells: dict[tuple[str, str], Cell]  # (degradation name, variant name) -> Cell
    machine: dict


def machine_info(device: str) -> dict:
    import torch

    return {"machine": machine_description(),
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "device": device,
            "torch": torch.__version__, "python": platform.python_version()}


def open_sequences(root: str | Path, names: list[str], frames: int | None):
    """Open and check every sequence (ground truth present, at least 2 frames) before anything runs."""
    from dvlo.data.kitti import KittiOdometrySequence

    if not names:
        raise DvloInputError(None, "no sequences given (e.g. --sequences 21,22)")
    seqs = {}
    for name in names:
        seq = KittiOdometrySequence(root, name)
        if seq.poses is None:
            raise DvloInputError(seq.poses_path, "no ground-truth poses: the benchmark evaluates against them")
        n = len(seq) if frames is None else min(frames, len(seq))
        if n < 2:
            raise DvloInputError(seq.dir, f"needs at least 2 frames to evaluate, has {n}")
        seqs[name] = seq
    return seqs


def run_benchmark(root: str | Path, sequences: list[str], variants: list[Variant],
                  degradations: list[str | Degradation] = ("none",), frames: int | None = None,
                  device: str = "cpu", progress: bool = True) -> BenchmarkResult:
    """Run every variant over every sequence under every degradation and evaluate each pass."""
    from dvlo.baselines.kiss_icp import KissIcpOdometry
    from dvlo.checkpoint import load_checkpoint
    from dvlo.metrics.report import evaluate_sequence, metrics_dict
    from dvlo.odometry import Odometry
    from dvlo.pipeline import run_sequence

    degs = [d if isinstance(d, Degradation) else parse_degradation(d) for d in degradations]
    if len({d.name for d in degs}) != len(degs):
        raise DvloInputError(None, "a degradation is listed twice")
    if len({v.name for v in variants}) != len(variants):
        raise DvloInputError(None, "two variants share a name")
    seqs = open_sequences(root, list(sequences), frames)
    models = {v.name: load_checkpoint(v.checkpoint, device=device)[0] for v in variants if v.method == "dvlo"}
    gt = {name: seq.poses[: (len(seq) if frames is None else min(frames, len(seq)))] for name, seq in seqs.items()}
    cells: dict[tuple[str, str], Cell] = {}
    for deg in degs:
        for v in variants:
            poses, seq_metrics, ms = {}, {}, []
            for name, seq in seqs.items():
                view = DegradedSequence(seq, deg, frames)
                odo = KissIcpOdometry() if v.method == KISS else Odometry(models[v.name], seq.calib, device)
                run = run_sequence(view, odo, f"{v.name} [{deg.name}]", device, frames, progress)
                poses[name] = run.poses_cam0
                seq_metrics[name] = evaluate_sequence(gt[name], run.poses_cam0)
                ms.append(run.ms_per_frame[1:])  # frame 0 only primes the state
            all_ms = np.concatenate(ms)
            timing = {"ms_per_frame_median": float(np.median(all_ms)),
                      "ms_per_frame_p90": float(np.percentile(all_ms, 90)), "steps_timed": int(len(all_ms))}
            cells[(deg.name, v.name)] = Cell(metrics_dict(seq_metrics), timing, poses,
                                             {k: m.errors for k, m in seq_metrics.items()})
    return BenchmarkResult(list(variants), list(seqs), degs, gt, cells, machine_info(device))


# ------------------------------------------------------------------------------------------------------ tables
def _f(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


NO_SEGMENTS = "`-`: no t_rel / r_rel, every path of the sequence(s) is shorter than 100 m (no KITTI segment)."


def _note(rows: list[list[str]]) -> str:
    """The no-segments note, only where a table shows a '-'."""
    return NO_SEGMENTS if any(c == "-" for r in rows for c in r) else ""


def _mean_cells(m: dict) -> list[str]:
    return [_f(m["t_rel"], 2), _f(m["r_rel"], 2), _f(m["ate_rmse"], 3)]


def table1(r: BenchmarkResult) -> str:
    """Accuracy per sequence without degradation (paper table 1)."""
    header = ["Variant", "Config"]
    for s in r.sequences:
        header += [f"{s} t_rel [%]", f"{s} r_rel [°/100m]", f"{s} ATE [m]"]
    header += ["Mean t_rel [%]", "Mean r_rel [°/100m]", "Mean ATE [m]"]
    rows = []
    for v in r.variants:
        m = r.cells[(r.degradations[0].name, v.name)].metrics
        row = [v.name, v.describe()]
        for s in r.sequences:
            row += _mean_cells(m["sequences"][s])
        rows.append(row + _mean_cells(m["mean"]))
    title = f"### Table 1: accuracy per sequence ({r.degradations[0].name})"
    return f"{title}\n\n{_md(header, rows)}\n\n{_note(rows)}\n"


def _fused(r: BenchmarkResult, local: tuple[str, ...]) -> list[Variant]:
    return [v for v in r.variants if v.method == "dvlo" and v.config.modality == "fused"
            and v.config.local_fusion in local]


def table5(r: BenchmarkResult) -> str:
    """Local / Global Fuser ablation (paper table 5): fused variants with the clustering Local Fuser or none."""
    rows = []
    deg = r.degradations[0].name
    for v in _fused(r, ("cluster", "none")):
        c = v.config
        lof = "✗" if c.local_fusion == "none" else f"✓ ({c.local_fusion})"
        gof = "✗" if c.global_fusion == "none" else f"✓ ({c.global_fusion})"
        rows.append([v.name, lof, gof, *_mean_cells(r.cells[(deg, v.name)].metrics["mean"])])
    title = f"### Table 5: Local / Global Fuser ablation (mean over {', '.join(r.sequences)}; {deg})"
    if not rows:
        return f"{title}\n\nNo fused variant with the cluster Local Fuser or none was given.\n"
    header = ["Variant", "LoF", "GoF", "Mean t_rel [%]", "Mean r_rel [°/100m]", "Mean ATE [m]"]
    return f"{title}\n\n{_md(header, rows)}\n\n{_note(rows)}\n"


def table6(r: BenchmarkResult) -> str:
    """Local fusion strategy (paper table 6): accuracy and per-frame time of cluster / attention / conv."""
    rows = []
    deg = r.degradations[0].name
    for v in _fused(r, ("cluster", "attention", "conv")):
        cell = r.cells[(deg, v.name)]
        rows.append([v.name, v.config.local_fusion, v.config.global_fusion, *_mean_cells(cell.metrics["mean"]),
                     f"{cell.timing['ms_per_frame_median']:.1f}"])
    title = f"### Table 6: local fusion strategy (mean over {', '.join(r.sequences)}; {deg})"
    if not rows:
        return f"{title}\n\nNo fused variant with a Local Fuser (cluster, attention, conv) was given.\n"
    header = ["Variant", "Local fusion", "Global fusion", "Mean t_rel [%]", "Mean r_rel [°/100m]", "Mean ATE [m]",
              "ms/frame (median)"]
    return f"{title}\n\n{_md(header, rows)}\n\n{_note(rows)} {_machine_line(r)}\n"


def degradation_table(r: BenchmarkResult) -> str:
    """Mean t_rel and ATE of every variant under every degradation."""
    header = ["Variant", "Config"]
    for d in r.degradations:
        header += [f"{d.name} t_rel [%]", f"{d.name} ATE [m]"]
    rows = []
    for v in r.variants:
        row = [v.name, v.describe()]
        for d in r.degradations:
            m = r.cells[(d.name, v.name)].metrics["mean"]
            row += [_f(m["t_rel"], 2), _f(m["ate_rmse"], 3)]
        rows.append(row)
    notes = [_note(rows)]
    for d in r.degradations:
        if d.camera is not None:
            a, b = zip(*(d.camera_frames(len(g)) for g in r.gt.values()))
            notes.append(f"{d.name}: camera {d.camera} on frames "
                         + ", ".join(f"{s} {x}..{y}" for s, x, y in zip(r.sequences, a, b)) + ".")
        elif d.keep_every > 1:
            notes.append(f"{d.name}: rings 0, {d.keep_every}, {2 * d.keep_every}, ... of the 64 kept "
                         f"({64 // d.keep_every} beams).")
    title = f"### Sensor degradation (mean over {', '.join(r.sequences)})"
    return f"{title}\n\n{_md(header, rows)}\n\n" + "\n".join(notes) + "\n"


def _machine_line(r: BenchmarkResult) -> str:
    m = r.machine
    return (f"Measured on {m['machine']}, {m['cpu_count']} CPUs, torch {m['torch']} with {m['torch_threads']} "
            f"thread(s), device {m['device']}.")


def runtime_table(r: BenchmarkResult) -> str:
    """ms per frame of every variant, from the same run (first degradation)."""
    deg = r.degradations[0].name
    rows = []
    for v in r.variants:
        t = r.cells[(deg, v.name)].timing
        rows.append([v.name, v.describe(), str(t["steps_timed"]), f"{t['ms_per_frame_median']:.1f}",
                     f"{t['ms_per_frame_p90']:.1f}"])
    header = ["Variant", "Config", "Steps timed", "ms/frame median", "ms/frame p90"]
    note = (f"{_machine_line(r)} One `.step(scan, image)` per frame (frame loading and degradation not timed; "
            "first frame of each sequence excluded). KISS-ICP runs its own thread pool.")
    return f"### Runtime ({deg})\n\n{_md(header, rows)}\n\n{note}\n"


def all_tables(r: BenchmarkResult) -> dict[str, str]:
    return {"table1": table1(r), "table5": table5(r), "table6": table6(r), "degradation": degradation_table(r),
            "runtime": runtime_table(r)}


def result_json(r: BenchmarkResult) -> dict:
    return {
        "machine": r.machine,
        "sequences": r.sequences,
        "degradations": [d.name for d in r.degradations],
        "variants": [v.to_dict() for v in r.variants],
        "results": {d.name: {v.name: {"metrics": r.cells[(d.name, v.name)].metrics,
                                      "timing": r.cells[(d.name, v.name)].timing} for v in r.variants}
                    for d in r.degradations},
    }


def write_outputs(r: BenchmarkResult, out_dir: str | Path, plot_3d: bool = True) -> Path:
    """OUT/tables.md (+ one .md per table), results.json, poses/DEG/VARIANT/SEQ.txt, trajectories/DEG_SEQ.png
    (devkit figure: top view and errors against segment length), trajectories_3d/DEG_SEQ.png, and
    errors_by_length_DEG.png (pooled over sequences). Built in a temporary folder and moved in at the end."""
    from dvlo.experiments.figures import plot_errors_by_length, plot_trajectories_3d
    from dvlo.fileio import atomic_dir, write_text_atomic
    from dvlo.metrics.report import metrics_json
    from dvlo.trajectory import write_kitti_poses
    from dvlo.viz.trajectory_plots import plot_trajectories

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DvloInputError(out_dir, "--out exists and is not a folder")
    tables = all_tables(r)
    with atomic_dir(out_dir) as tmp:
        for name, text in tables.items():
            write_text_atomic(tmp / f"{name}.md", text)
        write_text_atomic(tmp / "tables.md", "# DVLO benchmark\n\n" + "\n".join(tables.values()))
        write_text_atomic(tmp / "results.json", metrics_json(result_json(r)))
        for d in r.degradations:
            for s in r.sequences:
                ests = {v.name: r.cells[(d.name, v.name)].poses[s] for v in r.variants}
                for v in r.variants:
                    write_kitti_poses(tmp / "poses" / d.name / v.name / f"{s}.txt", ests[v.name])
                (tmp / "trajectories").mkdir(exist_ok=True)
                title = f"Sequence {s} ({d.name})"
                plot_trajectories(tmp / "trajectories" / f"{d.name}_{s}.png", r.gt[s], ests, title=title)
                if plot_3d:
                    plot_trajectories_3d(tmp / "trajectories_3d" / f"{d.name}_{s}.png", r.gt[s], ests, title)
            pooled = {v.name: np.concatenate(list(r.cells[(d.name, v.name)].errors.values())) for v in r.variants}
            plot_errors_by_length(tmp / f"errors_by_length_{d.name}.png", pooled,
                                  f"Errors against path length, pooled over {', '.join(r.sequences)} ({d.name})")
    return out_dir


__all__ = ["BenchmarkResult", "Cell", "Variant", "all_tables", "degradation_table", "load_variants",
           "parse_variant", "result_json", "run_benchmark", "runtime_table", "table1", "table5", "table6",
           "write_outputs"]
