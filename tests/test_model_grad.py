"""One check over every config variant (local × global × placement for fused, plus lidar-only): the loss reaches
every parameter, and it reaches each frame's own inputs (the source and the target image and points, checked one by
one), and nothing is NaN (spec §5, §8: the public code detaches F_L at the Global Fuser)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from torch import Tensor

from dvlo.data.calib import Calib
from dvlo.geometry.numpy_se3 import rot_z, se3
from dvlo.model import DVLO, DVLOConfig, batch_frames
from dvlo.model.inputs import FrameBatch


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_config(**changes) -> DVLOConfig:
    """The small preset on a 32×360 grid and a 96×324 image: levels 8×45, 4×23, 2×12, 2×6."""
    return DVLOConfig.small(grid_hw=(32, 360), image_hw=(96, 324), **changes)


def tiny_calib(scale: float = 0.25) -> Calib:
    """KITTI-like calibration (velodyne x forward -> camera z forward), P2 scaled to a smaller image."""
    P = np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])
    P[:2] *= scale
    Tr = se3(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.array([0.0, -0.08, -0.27]))
    return Calib(P, P, P, P, Tr)


def room_scan(sensor: np.ndarray, n_az: int = 720, n_el: int = 32, seed: int = 0) -> np.ndarray:
    """Ray-cast a sensor at world pose `sensor` [4,4] in a box room with a ground plane: [N, 3] sensor-frame xyz."""
    rng = np.random.default_rng(seed)
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False) + rng.uniform(0, 2 * np.pi / n_az)
    el = np.radians(np.linspace(-24.5, 1.8, n_el))
    A, E = np.meshgrid(az, el)
    d = np.stack((np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)), -1).reshape(-1, 3)  # sensor frame
    dw = d @ sensor[:3, :3].T
    o = sensor[:3, 3]
    lo, hi, ground = np.array([-14.0, -9.0]), np.array([18.0, 11.0]), -1.73
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.min(np.where(dw[:, :2] > 0, (hi - o[:2]) / dw[:, :2], (lo - o[:2]) / dw[:, :2]), axis=1)
        t_ground = np.where(dw[:, 2] < 0, (ground - o[2]) / dw[:, 2], np.inf)
    t = np.minimum(t_wall, t_ground)
    return (d * t[:, None]).astype(np.float32)


def textured_image(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack((np.sin(x / 7.0), np.cos(y / 5.0), np.sin((x + y) / 11.0)), -1) * 100 + 128
    return np.clip(base + rng.normal(0, 10, base.shape), 0, 255).astype(np.uint8)


def synthetic_pair(cfg: DVLOConfig, T: np.ndarray, seed: int = 0):
    """(source f1, target f2, T_gt) with T_gt mapping f1 points into f2 (the network's convention)."""
    S2 = se3(rot_z(0.1 * seed), np.array([0.5 * seed, -0.3, 0.0]))
    S1 = S2 @ T
    calib = tiny_calib(cfg.image_hw[1] / 1296)
    h, w = cfg.image_hw
    src = batch_frames([room_scan(S1, seed=seed)], [textured_image(h, w, seed)], calib, cfg)
    tgt = batch_frames([room_scan(S2, seed=seed + 1)], [textured_image(h, w, seed + 1)], calib, cfg)
    return src, tgt, torch.from_numpy(T).float()[None]


FUSED = [
    dict(modality="fused", local_fusion=lf, global_fusion=gf, placement=pl)
    for lf, gf, pl in itertools.product(("cluster", "attention", "conv", "none"), ("adaptive", "gated", "none"),
                                        ("zeros", "point"))
]
VARIANTS = FUSED + [dict(modality="lidar-only")]
PAIR_MOTION = se3(rot_z(0.05), np.array([0.8, 0.1, 0.02]))


def fresh_leaves(src: FrameBatch, tgt: FrameBatch, fused: bool) -> dict[str, Tensor]:
    """Mark each frame's inputs as gradient leaves, per frame, so a cut of either frame's path shows on its own."""
    leaves = {"source points": src.points, "target points": tgt.points}
    if fused:
        leaves |= {"source image": src.image, "target image": tgt.image}
    for x in leaves.values():
        assert x.is_leaf and x.grad is None  # fresh tensors: nothing accumulated from another case
        x.requires_grad_(True)
    return leaves


def top_level_modules_with_parameters(model: DVLO) -> set[str]:
    return {n.split(".")[0] for n, _ in model.named_parameters()}


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(v.values()))
def test_every_parameter_and_each_frames_inputs_get_a_finite_gradient(variant):
    torch.manual_seed(0)
    cfg = tiny_config(**variant)
    model = DVLO(cfg).train()
    fused = cfg.modality == "fused"
    # Fresh inputs per case: a shared pair's .grad would accumulate and let every case after the first pass.
    src, tgt, T = synthetic_pair(cfg, PAIR_MOTION, seed=1)
    leaves = fresh_leaves(src, tgt, fused)
    out = model(src, tgt)
    for q, t in zip(out.quats, out.trans):
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
    loss, _ = model.compute_loss(out, T)
    assert torch.isfinite(loss)
    loss.backward()

    # Every registered parameter is trained...
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"no gradient: {missing[:8]}"
    nonfinite = [n for n, p in model.named_parameters() if not torch.isfinite(p.grad).all()]
    assert not nonfinite, nonfinite
    zero = [n for n, p in model.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero, f"zero gradient: {zero[:8]}"
    # ...and the parameters checked above are the fusion modules this variant must have (an image branch kept
    # outside the registered modules would escape the check above, and lidar-only must carry no image weights).
    modules = top_level_modules_with_parameters(model)
    image_side = {"image_branch", "local_fusers", "global_fusers"}
    if fused:
        must = {"image_branch", "local_fusers"} | ({"global_fusers"} if cfg.global_fusion != "none" else set())
        assert must <= modules, (must - modules, modules)
    else:
        assert not modules & image_side, modules & image_side

    # Each frame's own inputs reach the loss. The shared weights cannot show a cut of one frame's path (the other
    # frame still feeds every parameter); the gradient on that frame's image and points does.
    for name, x in leaves.items():
        assert x.grad is not None, f"{name}: no gradient reaches it"
        assert torch.isfinite(x.grad).all(), f"{name}: non-finite gradient"
        assert x.grad.abs().sum() > 0, f"{name}: zero gradient"


def test_image_gradient_through_global_fuser_path_alone():
    """Gradient of the coarse (l3) pose alone w.r.t. the target image: only the fused-feature path carries it."""
    torch.manual_seed(0)
    cfg = tiny_config()
    model = DVLO(cfg).train()
    src, tgt, _ = synthetic_pair(cfg, se3(rot_z(0.02), np.array([0.5, 0.0, 0.0])), seed=2)
    tgt.image.requires_grad_(True)
    out = model(src, tgt)
    (out.quats[3].sum() + out.trans[3].sum()).backward()
    assert tgt.image.grad.abs().sum() > 0
    for name, p in model.local_fusers.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
