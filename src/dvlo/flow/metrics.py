"""Scene-flow metrics, pooled over a split (spec scene-flow.md, Data and metrics).

Pooling: every pixel and every point of the split counts once. The sums and counts are added up and divided once
at the end, never as a mean of per-pair means. Pairs with more valid pixels weigh more, as in the reference
evaluations.

| key | definition |
|---|---|
| epe2d | mean ||pred − gt||₂ (px) over valid pixels (the sample's mask, and ||gt|| < 250 px) |
| acc1px | share of those pixels with EPE < 1 px |
| epe3d | mean ||pred − gt||₂ (m) over all pc1 points, occluded ones included |
| epe3d_noc | the same over non-occluded points only |
| acc05 | share of all pc1 points with EPE3D < 0.05 m (absolute) |

The shares are fractions in [0, 1]; a metric with nothing to average over is None (JSON null).
"""

from __future__ import annotations

import numpy as np

from dvlo.flow.sample import FLOW_MAX_NORM, FlowPrediction, FlowSample

METRIC_KEYS = ("epe2d", "acc1px", "epe3d", "epe3d_noc", "acc05")
COUNT_KEYS = ("n_pairs", "n_pixels", "n_points", "n_points_noc")
ACC2D_PX = 1.0  # ACC1px threshold (px)
ACC3D_M = 0.05  # ACC.05 threshold (m), absolute (spec scene-flow.md table)


def _np(x) -> np.ndarray:
    """numpy view of an array or a (CPU/GPU, grad or not) torch tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _errors(pred2d, gt2d, valid2d, pred3d, gt3d, occ3d):
    """Per-pixel and per-point errors, any leading batch dims flattened: (epe2d [P], epe3d [Q], noc [Q] bool)."""
    pred2d, gt2d, valid2d = _np(pred2d), _np(gt2d), _np(valid2d).astype(bool)
    pred3d, gt3d, occ3d = _np(pred3d), _np(gt3d), _np(occ3d).astype(bool)
    if pred2d.shape != gt2d.shape or gt2d.shape[:-1] != valid2d.shape or gt2d.shape[-1] != 2:
        raise ValueError(f"2D shapes disagree: pred {pred2d.shape}, gt {gt2d.shape}, valid {valid2d.shape}")
    if pred3d.shape != gt3d.shape or gt3d.shape[:-1] != occ3d.shape or gt3d.shape[-1] != 3:
        raise ValueError(f"3D shapes disagree: pred {pred3d.shape}, gt {gt3d.shape}, occ {occ3d.shape}")
    gt2d64 = gt2d.astype(np.float64)
    with np.errstate(invalid="ignore"):
        mask = valid2d & (np.linalg.norm(gt2d64, axis=-1) < FLOW_MAX_NORM)  # [..., H, W]
    epe2d = np.linalg.norm(pred2d.astype(np.float64) - gt2d64, axis=-1)[mask]  # [P]
    epe3d = np.linalg.norm(pred3d.astype(np.float64) - gt3d.astype(np.float64), axis=-1).reshape(-1)  # [Q]
    return epe2d, epe3d, ~occ3d.reshape(-1)


def sample_metrics(sample: FlowSample, pred: FlowPrediction) -> dict[str, float | None]:
    """The five metrics of one pair alone (for diagnostics; a split's numbers come from `FlowMetrics`)."""
    m = FlowMetrics()
    m.update_sample(sample, pred)
    r = m.result()
    return {k: r[k] for k in METRIC_KEYS}


class FlowMetrics:
    """Accumulates sums and counts over a split; `result()` divides once (pooled means)."""

    def __init__(self) -> None:
        self.n_pairs = 0
        self.n_pixels = 0  # valid pixels
        self.n_pixels_1px = 0  # of which EPE2D < 1 px
        self.sum_epe2d = 0.0
        self.n_points = 0  # all pc1 points
        self.n_points_05 = 0  # of which EPE3D < 0.05 m
        self.sum_epe3d = 0.0
        self.n_points_noc = 0  # non-occluded pc1 points
        self.sum_epe3d_noc = 0.0

    def update(self, pred2d, gt2d, valid2d, pred3d, gt3d, occ3d, n_pairs: int | None = None) -> None:
        """Add one pair (`[H, W, 2]`, `[H, W]`, `[N, 3]`, `[N]`) or a batch of them (`[B, ...]` everywhere).

        `n_pairs` defaults to 1 for unbatched input and B for batched input (gt3d of rank 3).
        """
        epe2d, epe3d, noc = _errors(pred2d, gt2d, valid2d, pred3d, gt3d, occ3d)
        shape = tuple(gt3d.shape)  # arrays and tensors both have .shape
        self.n_pairs += n_pairs if n_pairs is not None else (int(shape[0]) if len(shape) == 3 else 1)
        self.n_pixels += int(epe2d.size)
        self.n_pixels_1px += int(np.count_nonzero(epe2d < ACC2D_PX))
        self.sum_epe2d += float(epe2d.sum())
        self.n_points += int(epe3d.size)
        self.n_points_05 += int(np.count_nonzero(epe3d < ACC3D_M))
        self.sum_epe3d += float(epe3d.sum())
        self.n_points_noc += int(np.count_nonzero(noc))
        self.sum_epe3d_noc += float(epe3d[noc].sum())

    def update_sample(self, sample: FlowSample, pred: FlowPrediction) -> None:
        self.update(pred.flow2d, sample.flow2d, sample.flow2d_valid, pred.flow3d, sample.flow3d, sample.occ3d)

    def result(self) -> dict[str, float | int | None]:
        """{epe2d, acc1px, epe3d, epe3d_noc, acc05, n_pairs, n_pixels, n_points, n_points_noc}."""

        def div(a: float, n: int) -> float | None:
            return a / n if n > 0 else None

        return {
            "epe2d": div(self.sum_epe2d, self.n_pixels),
            "acc1px": div(self.n_pixels_1px, self.n_pixels),
            "epe3d": div(self.sum_epe3d, self.n_points),
            "epe3d_noc": div(self.sum_epe3d_noc, self.n_points_noc),
            "acc05": div(self.n_points_05, self.n_points),
            "n_pairs": self.n_pairs,
            "n_pixels": self.n_pixels,
            "n_points": self.n_points,
            "n_points_noc": self.n_points_noc,
        }


def format_metrics(result: dict, title: str = "") -> str:
    """A small table for the terminal: errors in px / m, shares in %."""
    def f(v, scale=1.0, fmt="{:.4f}"):
        return "n/a" if v is None else fmt.format(v * scale)

    rows = [
        ("EPE2D (px)", f(result["epe2d"])),
        ("ACC1px (%)", f(result["acc1px"], 100, "{:.2f}")),
        ("EPE3D (m)", f(result["epe3d"])),
        ("EPE3D noc (m)", f(result["epe3d_noc"])),
        ("ACC.05 (%)", f(result["acc05"], 100, "{:.2f}")),
    ]
    counts = (f"pairs {result['n_pairs']}, valid pixels {result['n_pixels']}, points {result['n_points']} "
              f"({result['n_points_noc']} non-occluded)")
    width = max(len(k) for k, _ in rows)
    lines = ([title] if title else []) + [f"  {k:<{width}}  {v:>10}" for k, v in rows] + [f"  {counts}"]
    return "\n".join(lines)
