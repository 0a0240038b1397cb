"""Evaluate one or several sequences: per-sequence metrics, "mean" and "pooled", metrics.json and the table.

spec/evaluation.md "Over several sequences": "mean" is the plain mean of the per-sequence values (the papers'
"Mean (07-10)" column), "pooled" the mean over all segments of all sequences (the KITTI leaderboard). Sequences
without segments (path < 100 m) have t_rel = r_rel = None and are left out of both; the dicts say how many were used.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic
from dvlo.metrics import kitti
from dvlo.metrics import trajectory as traj

# Per-sequence keys of metrics.json, in order; units: t_rel %, r_rel deg/100 m, ATE and RPE translation m, RPE
# rotation degrees, path_length m.
SEQUENCE_KEYS = (
    "t_rel", "r_rel", "segments", "ate_rmse", "ate_rmse_unaligned", "rpe_trans_mean", "rpe_trans_median",
    "rpe_rot_mean", "rpe_rot_median", "rpe_axes", "frames", "path_length",
)  # fmt: skip
# The per-sequence values that "mean" averages (plain mean over sequences).
MEAN_KEYS = (
    "t_rel", "r_rel", "ate_rmse", "ate_rmse_unaligned", "rpe_trans_mean", "rpe_trans_median", "rpe_rot_mean",
    "rpe_rot_median",
)  # fmt: skip


@dataclass
class SequenceMetrics:
    """Everything evaluated for one sequence. `to_dict()` is its entry in metrics.json."""

    t_rel: float | None  # KITTI t_rel, %, mean over segments; None without segments
    r_rel: float | None  # KITTI r_rel, deg/100 m, mean over segments; None without segments
    segments: int  # number of (first frame, length) segments
    ate_rmse: float  # ATE RMSE after SE(3) Umeyama alignment (no scale), m
    ate_rmse_unaligned: float  # ATE RMSE without alignment, m
    rpe_trans_mean: float  # per-frame relative translation error, mean, m
    rpe_trans_median: float  # per-frame relative translation error, median, m
    rpe_rot_mean: float  # per-frame relative rotation error, mean, degrees
    rpe_rot_median: float  # per-frame relative rotation error, median, degrees
    rpe_axes: dict[str, list[float | None]]  # per-axis bias, spread and gain per frame (`trajectory.rpe_axes`)
    frames: int  # number of poses
    path_length: float  # ground-truth path length, m
    # Raw errors, kept for pooling and plots; not written to JSON.
    errors: np.ndarray = field(repr=False)  # [S, 4] (first_frame, L, t_err, r_err rad/m)
    ate_sq_aligned: np.ndarray = field(repr=False)  # [n] squared aligned position errors, m^2
    ate_sq_unaligned: np.ndarray = field(repr=False)  # [n] squared unaligned position errors, m^2
    rpe_t: np.ndarray = field(repr=False)  # [n-1] per-frame translation errors, m
    rpe_r: np.ndarray = field(repr=False)  # [n-1] per-frame rotation errors, degrees

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in SEQUENCE_KEYS}
        # Mean errors per segment length (the devkit's "*_tl" plots); keys are the lengths in m as strings.
        d["by_length"] = {f"{L:g}": v for L, v in kitti.errors_by_length(self.errors).items()}
        return d


def evaluate_sequence(gt: np.ndarray, est: np.ndarray, est_path: str | Path | None = None) -> SequenceMetrics:
    """All metrics of one sequence; gt and est are camera-0 poses [n, 4, 4] of the same length, n >= 2."""
    gt, est = kitti.check_pair(gt, est, est_path)
    if len(gt) < 2:
        raise DvloInputError(est_path, f"needs at least 2 poses to evaluate, found {len(gt)}")
    errors = kitti.kitti_segment_errors(gt, est)  # [S, 4]
    e_al = traj.position_errors(gt, est, align=True) ** 2  # [n]
    e_un = traj.position_errors(gt, est, align=False) ** 2  # [n]
    frame_err = traj.frame_errors(gt, est)  # [n-1, 4, 4], shared by both RPE forms
    rpe_t, rpe_r = traj.rpe_errors(gt, est, frame_err)  # [n-1], [n-1]
    return SequenceMetrics(
        t_rel=kitti.t_rel_percent(errors),
        r_rel=kitti.r_rel_deg_per_100m(errors),
        segments=int(len(errors)),
        ate_rmse=float(np.sqrt(e_al.mean())),
        ate_rmse_unaligned=float(np.sqrt(e_un.mean())),
        rpe_trans_mean=float(np.mean(rpe_t)),
        rpe_trans_median=float(np.median(rpe_t)),
        rpe_rot_mean=float(np.mean(rpe_r)),
        rpe_rot_median=float(np.median(rpe_r)),
        rpe_axes=traj.rpe_axes(gt, est, frame_err),
        frames=int(len(gt)),
        path_length=float(kitti.path_distances(gt)[-1]),
        errors=errors,
        ate_sq_aligned=e_al,
        ate_sq_unaligned=e_un,
        rpe_t=rpe_t,
        rpe_r=rpe_r,
    )


def mean_over_sequences(seqs: dict[str, SequenceMetrics]) -> dict:
    """"mean": the plain mean of the per-sequence values; t_rel/r_rel only over sequences with segments."""
    with_segments = [m for m in seqs.values() if m.segments > 0]
    out: dict = {}
    for k in MEAN_KEYS:
        pool = with_segments if k in ("t_rel", "r_rel") else list(seqs.values())
        out[k] = float(np.mean([getattr(m, k) for m in pool])) if pool else None
    out["sequences_used"] = len(with_segments)  # sequences that entered t_rel / r_rel
    out["sequences_total"] = len(seqs)  # sequences that entered the other values
    return out


def pooled_over_sequences(seqs: dict[str, SequenceMetrics]) -> dict:
    """"pooled": every segment of every sequence weighted equally (the KITTI leaderboard).

    The other values pool likewise: ATE is the RMSE over all frames (each sequence aligned on its own), RPE the
    mean / median over all frame pairs.
    """
    ms = list(seqs.values())
    errors = np.concatenate([m.errors for m in ms])  # [S_all, 4]
    rpe_t = np.concatenate([m.rpe_t for m in ms])
    rpe_r = np.concatenate([m.rpe_r for m in ms])
    return {
        "t_rel": kitti.t_rel_percent(errors),
        "r_rel": kitti.r_rel_deg_per_100m(errors),
        "segments": int(len(errors)),
        "ate_rmse": float(np.sqrt(np.concatenate([m.ate_sq_aligned for m in ms]).mean())),
        "ate_rmse_unaligned": float(np.sqrt(np.concatenate([m.ate_sq_unaligned for m in ms]).mean())),
        "rpe_trans_mean": float(np.mean(rpe_t)),
        "rpe_trans_median": float(np.median(rpe_t)),
        "rpe_rot_mean": float(np.mean(rpe_r)),
        "rpe_rot_median": float(np.median(rpe_r)),
        "frames": int(sum(m.frames for m in ms)),
        "path_length": float(sum(m.path_length for m in ms)),
        "sequences_used": sum(m.segments > 0 for m in ms),
        "sequences_total": len(ms),
    }


def metrics_dict(seqs: dict[str, SequenceMetrics]) -> dict:
    """The metrics.json content: {"sequences": {NAME: {...}}, "mean": {...}, "pooled": {...}}."""
    return {
        "sequences": {name: m.to_dict() for name, m in seqs.items()},
        "mean": mean_over_sequences(seqs),
        "pooled": pooled_over_sequences(seqs),
    }


def metrics_json(metrics: dict) -> str:
    # allow_nan=False: a NaN reaching the file is a bug, not a value (spec: "say so rather than print NaN").
    return json.dumps(metrics, indent=2, allow_nan=False) + "\n"


def _cell(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_table(metrics: dict) -> str:
    """A plain-text table of metrics.json: t_rel and r_rel with 2 decimals (as the papers), ATE and RPE with 3."""
    header = ["sequence", "frames", "path [m]", "segments", "t_rel [%]", "r_rel [deg/100m]", "ATE [m]",
              "ATE unaligned [m]", "RPE t [m]", "RPE r [deg]"]  # fmt: skip
    rows = []

    def row(name: str, d: dict) -> list[str]:
        # "mean" has no frames / path / segments of its own: those cells stay empty.
        path = f"{d['path_length']:.1f}" if "path_length" in d else ""
        counts = [str(d.get("frames", "")), path, str(d.get("segments", ""))]
        values = [_cell(d[k], 2) for k in ("t_rel", "r_rel")]
        values += [_cell(d[k], 3) for k in ("ate_rmse", "ate_rmse_unaligned", "rpe_trans_mean", "rpe_rot_mean")]
        return [name, *counts, *values]

    notes, row_notes = [], []
    for name, d in metrics["sequences"].items():
        rows.append(row(name, d))
        # spec: a sequence under 100 m has no segments: say so in its row rather than print NaN.
        row_notes.append(f"  {kitti.no_segments_note(d['path_length'])}" if d["segments"] == 0 else "")
    mean, pooled = metrics["mean"], metrics["pooled"]
    if len(metrics["sequences"]) > 1:
        rows.append(row(f"mean ({mean['sequences_used']}/{mean['sequences_total']})", mean))
        rows.append(row(f"pooled ({pooled['sequences_used']}/{pooled['sequences_total']})", pooled))
        row_notes += ["", ""]
        used, total = mean["sequences_used"], mean["sequences_total"]
        if used < total:
            notes.append(f"mean and pooled t_rel / r_rel use the {used} of {total} sequences that have segments")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in [header, *rows]]  # fmt: skip
    lines = [lines[0]] + [line + note for line, note in zip(lines[1:], row_notes)]
    rule = "-" * len(lines[0])
    lines.insert(1, rule)
    if len(metrics["sequences"]) > 1:
        lines.insert(len(lines) - 2, rule)
    lines.append("RPE: per-frame mean; mean = plain mean over sequences, pooled = over all segments / frames")
    return "\n".join(lines + notes)


def evaluate_trajectories(
    pairs: dict[str, tuple[np.ndarray, np.ndarray]],
    out_dir: str | Path | None = None,
    sources: dict[str, Path] | None = None,
) -> dict:
    """Evaluate {NAME: (gt [n,4,4], est [n,4,4])}; return the metrics.json dict.

    With `out_dir`, also writes out_dir/metrics.json atomically, after every pair was evaluated (bad input raises
    DvloInputError before anything is written). `sources` maps a name to its estimate file, for error messages.
    The plots of the same pairs are `dvlo.viz.trajectory_plots.plot_pairs` (metrics never import plotting).
    """
    if not pairs:
        raise DvloInputError(None, "nothing to evaluate: no (ground truth, estimate) pairs given")
    sources = sources or {}
    seqs = {name: evaluate_sequence(gt, est, sources.get(name)) for name, (gt, est) in pairs.items()}
    metrics = metrics_dict(seqs)
    if out_dir is not None:
        write_text_atomic(Path(out_dir) / "metrics.json", metrics_json(metrics))
    return metrics


def load_pairs(
    gt_paths: list[Path], est_paths: list[Path]
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, Path]]:
    """Read and check every (k-th gt, k-th est) KITTI poses pair before anything is written.

    Names: the estimate file's stem; where two estimates share a stem, the ground truth's stem; refuse names that
    still collide. Returns ({NAME: (gt, est)}, {NAME: est_path}).
    """
    from dvlo.trajectory import read_kitti_poses

    if len(gt_paths) != len(est_paths):
        raise DvloInputError(
            None,
            f"{len(gt_paths)} --gt file(s) but {len(est_paths)} --est file(s): give them in pairs, "
            "the k-th --gt is the ground truth of the k-th --est",
        )
    if not gt_paths:
        raise DvloInputError(None, "nothing to evaluate: give at least one --gt GT.txt --est EST.txt pair")
    est_stems = [Path(p).stem for p in est_paths]
    names = [
        Path(g).stem if est_stems.count(Path(e).stem) > 1 else Path(e).stem for g, e in zip(gt_paths, est_paths)
    ]
    for k, name in enumerate(names):
        if names.index(name) != k:
            j = names.index(name)
            raise DvloInputError(
                est_paths[k],
                f"sequence name {name!r} is also that of pair {j + 1} ({gt_paths[j]}, {est_paths[j]}): "
                "rename one of the files (names come from the estimate's stem, or the ground truth's where "
                "estimates share one)",
            )
    pairs, sources = {}, {}
    for name, g, e in zip(names, map(Path, gt_paths), map(Path, est_paths)):
        for p in (g, e):
            if not p.is_file():
                raise DvloInputError(p, "no such file" if not p.exists() else "not a file")
        gt, est = read_kitti_poses(g), read_kitti_poses(e)
        kitti.check_pair(gt, est, e, g)
        if len(gt) < 2:
            raise DvloInputError(e, f"needs at least 2 poses to evaluate, found {len(gt)}")
        pairs[name], sources[name] = (gt, est), e
    return pairs, sources
