"""Odometry metrics: the KITTI segment metric (t_rel, r_rel), ATE, RPE, and the multi-sequence report.

spec/evaluation.md. float64 numpy, no matplotlib (plots are in `dvlo.viz`).
"""

from dvlo.metrics.kitti import kitti_segment_errors, path_distances
from dvlo.metrics.report import (
    SequenceMetrics,
    evaluate_sequence,
    evaluate_trajectories,
    format_table,
    load_pairs,
    metrics_dict,
)
from dvlo.metrics.trajectory import ate_rmse, rpe_errors, rpe_stats, umeyama_se3

__all__ = [
    "SequenceMetrics",
    "ate_rmse",
    "evaluate_sequence",
    "evaluate_trajectories",
    "format_table",
    "kitti_segment_errors",
    "load_pairs",
    "metrics_dict",
    "path_distances",
    "rpe_errors",
    "rpe_stats",
    "umeyama_se3",
]
