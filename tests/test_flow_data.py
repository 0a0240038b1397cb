"""Scene-flow data: PFM / .flo / occlusion readers, FlyingThings3D ground truth, masks, sampling, sim extras.

The writers at the top build tiny datasets in the real layouts; test_flow_metrics.py imports them too.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dvlo.data.calib import Calib, write_calib
from dvlo.data.kitti import write_image, write_scan
from dvlo.errors import DvloInputError
from dvlo.flow.io import (
    FLO_MAGIC,
    read_flo,
    read_flow,
    read_occlusion_png,
    read_pfm,
    write_flo,
    write_occlusion_png,
    write_pfm,
)
from dvlo.flow.sample import SamplingConfig
from dvlo.flow.sim import SimFlowConfig, SimFlowDataset
from dvlo.flow.things import FlyingThings3DSubset, ThingsConfig, build_clouds

F, CX, CY = 1050.0, 479.5, 269.5  # the spec's FlyingThings3D camera, baseline 1


# ------------------------------------------------------------------------------------------- test-data writers


def write_things_split(root: Path, split: str = "val", n_frames: int = 3, h: int = 6, w: int = 8, seed: int = 0):
    """A tiny FlyingThings3D-subset split: frames 0..n_frames-1, forward flow for pairs 0..n_frames-2.

    Returns the arrays as written (disparities positive, as meant; the files hold them negated), with special
    pixels in pair 0: (0, 0) far (52.5 m), (0, 1) NaN disparity, (1, 0) flow u = 600 (invalid), (1, 1) flow
    (200, 200) (norm 283, masked), (2, 0) NaN flow.
    """
    rng = np.random.default_rng(seed)
    d = root / split
    disp = rng.uniform(40.0, 120.0, (n_frames, h, w)).astype(np.float32)  # depth 8.75 .. 26 m
    change = rng.uniform(-2.0, 2.0, (n_frames - 1, h, w)).astype(np.float32)
    flow = rng.uniform(-3.0, 3.0, (n_frames - 1, h, w, 2)).astype(np.float32)
    occ = rng.random((n_frames - 1, h, w)) < 0.3
    disp[0, 0, 0] = 20.0
    disp[0, 0, 1] = np.nan
    flow[0, 1, 0] = (600.0, 0.0)
    flow[0, 1, 1] = (200.0, 200.0)
    flow[0, 2, 0] = (np.nan, 0.0)
    for k in range(n_frames):
        write_image(d / "image_clean/left" / f"{k:07d}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        write_pfm(d / "disparity/left" / f"{k:07d}.pfm", -disp[k], little_endian=k % 2 == 0)  # stored negated
    for k in range(n_frames - 1):
        write_pfm(d / "disparity_change/left/into_future" / f"{k:07d}.pfm", -change[k], little_endian=k % 2 == 1)
        write_flo(d / "flow/left/into_future" / f"{k:07d}.flo", flow[k])
        write_occlusion_png(d / "flow_occlusions/left/into_future" / f"{k:07d}.png", occ[k])
    return {"disp": disp, "change": change, "flow": flow, "occ": occ}


SIM_K = np.array([[50.0, 0.0, 15.0], [0.0, 50.0, 10.0], [0.0, 0.0, 1.0]])
SIM_T2 = np.array([0.06, -0.01, 0.003])  # cam0 -> cam2 offset, like KITTI's P2 column
SIM_TR = np.array(
    [[0.0, -1.0, 0.0, -0.004], [0.0, 0.0, -1.0, -0.076], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]]
)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def write_sim_root(root: Path, seq: str = "00", n_frames: int = 3, n_points: int = 400, h: int = 20, w: int = 30,
                   seed: int = 0) -> dict:
    """A tiny `dvlo simulate --with-flow` root: a static world seen by a LiDAR that turns and drives forward.

    Returns {"scans": [n_frames x [N, 3]] velodyne points, "flow": [n_frames-1 x [N, 3]], "depth", "flow2d", "occ"}.
    Point k of every scan is the same world point, so flow_velo = scan[i+1] − scan[i] exactly.
    """
    rng = np.random.default_rng(seed)
    world = np.column_stack(
        [rng.uniform(-8, 50, n_points), rng.uniform(-12, 12, n_points), rng.uniform(-2, 1, n_points)]
    )
    scans = []
    for i in range(n_frames):
        R, t = rot_z(0.03 * i), np.array([1.0 * i, 0.1 * i, 0.0])  # LiDAR pose i in the world
        scans.append(((world - t) @ R).astype(np.float32))  # world -> LiDAR frame i
    P = np.zeros((3, 4))
    P[:, :3] = SIM_K
    P2 = P.copy()
    P2[:, 3] = SIM_K @ SIM_T2
    write_calib(root / "sequences" / seq / "calib.txt", Calib(P, P, P2, P2, SIM_TR))
    ex = root / "extras" / seq
    out = {"scans": scans, "flow": [], "depth": [], "flow2d": [], "occ": []}
    for i in range(n_frames):
        refl = rng.random((n_points, 1)).astype(np.float32)
        write_scan(root / "sequences" / seq / "velodyne" / f"{i:06d}.bin", np.hstack([scans[i], refl]))
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        write_image(root / "sequences" / seq / "image_2" / f"{i:06d}.png", image)
    for i in range(n_frames - 1):
        flow = (scans[i + 1] - scans[i]).astype(np.float32)
        depth = rng.uniform(2.0, 60.0, (h, w)).astype(np.float32)
        depth[:3] = 0.0  # sky rows
        flow2d = rng.uniform(-4, 4, (h, w, 2)).astype(np.float32)
        occ = rng.random((h, w)) < 0.25
        occ[:3] = True
        for sub in ("depth_2", "flow_2", "flow_occ_2", "scene_flow", "moving"):
            ex.joinpath(sub).mkdir(parents=True, exist_ok=True)
        np.save(ex / "depth_2" / f"{i:06d}.npy", depth)
        np.save(ex / "flow_2" / f"{i:06d}.npy", flow2d)
        np.save(ex / "scene_flow" / f"{i:06d}.npy", flow)
        np.save(ex / "moving" / f"{i:06d}.npy", np.zeros(n_points, dtype=bool))
        Image.fromarray(np.where(occ, 255, 0).astype(np.uint8)).save(ex / "flow_occ_2" / f"{i:06d}.png")
        for k, v in (("flow", flow), ("depth", depth), ("flow2d", flow2d), ("occ", occ)):
            out[k].append(v)
    return out


def pixels_of(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FlyingThings3D points back to their integer pixels (v, u) through the spec camera."""
    u = np.rint(points[:, 0] * F / points[:, 2] + CX).astype(int)
    v = np.rint(points[:, 1] * F / points[:, 2] + CY).astype(int)
    return v, u


# ------------------------------------------------------------------------------------------- PFM


def test_pfm_handmade_bytes_little_endian_single_channel(tmp_path):
    # Top-down the image is [[1, 2, 3], [4, 5, 6]]; the file stores the bottom row first.
    raw = b"Pf\n3 2\n-1.0\n" + struct.pack("<6f", 4, 5, 6, 1, 2, 3)
    (tmp_path / "a.pfm").write_bytes(raw)
    a = read_pfm(tmp_path / "a.pfm")
    assert a.dtype == np.float32 and a.shape == (2, 3)
    np.testing.assert_array_equal(a, [[1, 2, 3], [4, 5, 6]])


def test_pfm_handmade_bytes_big_endian_three_channels(tmp_path):
    # 2 wide, 2 high, RGB triplets; positive scale = big-endian. Bottom row: pixels (10,11,12), (13,14,15).
    vals = [10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5]
    raw = b"PF\n2 2\n1.000000\n" + struct.pack(">12f", *vals)
    (tmp_path / "b.pfm").write_bytes(raw)
    a = read_pfm(tmp_path / "b.pfm")
    assert a.shape == (2, 2, 3)
    np.testing.assert_array_equal(a[0], [[0, 1, 2], [3, 4, 5]])  # top row is the file's last row
    np.testing.assert_array_equal(a[1], [[10, 11, 12], [13, 14, 15]])
    # The same numbers little-endian would be garbage: the byte order really comes from the scale's sign.
    (tmp_path / "c.pfm").write_bytes(b"PF\n2 2\n-1.0\n" + struct.pack(">12f", *vals))
    assert not np.array_equal(read_pfm(tmp_path / "c.pfm"), a)


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 3)])
def test_pfm_round_trip(tmp_path, little, shape):
    a = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    a.flat[3] = np.nan
    write_pfm(tmp_path / "x.pfm", a, little_endian=little)
    raw = (tmp_path / "x.pfm").read_bytes()
    scale = float(raw.split(b"\n")[2])
    assert (scale < 0) == little
    np.testing.assert_array_equal(read_pfm(tmp_path / "x.pfm"), a)


@pytest.mark.parametrize(
    "raw, fragment",
    [
        (b"P6\n3 2\n-1.0\n" + bytes(24), "not a PFM"),
        (b"Pf\n3 2\n-1.0\n" + bytes(20), "expected 24"),
        (b"Pf\n3 x\n-1.0\n" + bytes(24), "not a number"),
        (b"Pf\n3 2\n0\n" + bytes(24), "non-zero"),
        (b"Pf\n3", "header"),
    ],
)
def test_pfm_corrupt_names_file(tmp_path, raw, fragment):
    p = tmp_path / "bad.pfm"
    p.write_bytes(raw)
    with pytest.raises(DvloInputError) as e:
        read_pfm(p)
    assert "bad.pfm" in str(e.value) and fragment in str(e.value)


# ------------------------------------------------------------------------------------------- .flo


def test_flo_handmade_bytes_and_round_trip(tmp_path):
    # 3 wide, 2 high; (u, v) interleaved row-major top-down: pixel (row r, col c) = (10r + c, -(10r + c)).
    vals = [x for r in range(2) for c in range(3) for x in (10 * r + c, -(10 * r + c))]
    (tmp_path / "h.flo").write_bytes(b"PIEH" + struct.pack("<ii", 3, 2) + struct.pack("<12f", *vals))
    f = read_flo(tmp_path / "h.flo")
    assert f.shape == (2, 3, 2) and f.dtype == np.float32
    assert tuple(f[1, 2]) == (12.0, -12.0) and tuple(f[0, 1]) == (1.0, -1.0)
    assert struct.unpack("<f", b"PIEH")[0] == FLO_MAGIC
    g = np.random.default_rng(2).normal(size=(4, 5, 2)).astype(np.float32)
    write_flo(tmp_path / "r.flo", g)
    np.testing.assert_array_equal(read_flo(tmp_path / "r.flo"), g)
    np.testing.assert_array_equal(read_flow(tmp_path / "r.flo"), g)


def test_flo_wrong_magic_and_truncation(tmp_path):
    bad = tmp_path / "wrong.flo"
    bad.write_bytes(struct.pack("<fii", 202021.0, 1, 1) + struct.pack("<2f", 0, 0))
    with pytest.raises(DvloInputError, match="magic") as e:
        read_flo(bad)
    assert "wrong.flo" in str(e.value)
    short = tmp_path / "short.flo"
    short.write_bytes(struct.pack("<fii", FLO_MAGIC, 2, 2) + struct.pack("<2f", 0, 0))
    with pytest.raises(DvloInputError, match="short.flo"):
        read_flo(short)


def test_flow_from_pfm_uses_first_two_channels(tmp_path):
    a = np.random.default_rng(3).normal(size=(3, 4, 3)).astype(np.float32)
    write_pfm(tmp_path / "f.pfm", a)
    np.testing.assert_array_equal(read_flow(tmp_path / "f.pfm"), a[..., :2])


# ------------------------------------------------------------------------------------------- occlusion PNG


def test_occlusion_is_channel0_greater_than_1(tmp_path):
    rgb = np.zeros((1, 4, 3), dtype=np.uint8)
    rgb[0, :, 0] = [0, 1, 2, 255]
    rgb[0, :, 1] = [255, 255, 0, 0]  # other channels must not matter
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    np.testing.assert_array_equal(read_occlusion_png(tmp_path / "rgb.png"), [[False, False, True, True]])
    Image.fromarray(rgb[..., 0]).save(tmp_path / "grey.png")
    np.testing.assert_array_equal(read_occlusion_png(tmp_path / "grey.png"), [[False, False, True, True]])
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(DvloInputError, match="junk.png"):
        read_occlusion_png(tmp_path / "junk.png")


# ------------------------------------------------------------------------------------------- FlyingThings3D


def hand_flow(disp: float, change: float, u: int, v: int, du: float, dv: float) -> tuple[np.ndarray, np.ndarray]:
    """The spec's recipe for one pixel, written out: (pc1 point, scene flow)."""
    depth = F * 1.0 / (disp + 1e-5)
    p1 = np.array([(u - CX) * depth / F, (v - CY) * depth / F, depth])
    depth_t = F * 1.0 / (disp + change + 1e-5)  # target disparity = disp1 + disparity change
    target = np.array([(u + du - CX) * depth_t / F, (v + dv - CY) * depth_t / F, depth_t])  # moved pixel
    return p1, target - p1


def test_ground_truth_matches_hand_computation(tmp_path):
    arr = write_things_split(tmp_path)
    cfg = ThingsConfig(sampling=SamplingConfig(n_points=4096))  # 48 pixels: every one is drawn
    s = FlyingThings3DSubset(tmp_path, "val", cfg)[0]
    assert s.name == "val/0000000" and s.pc1.shape == (4096, 3) and s.flow3d.shape == (4096, 3)
    np.testing.assert_array_equal(s.K, [[F, 0, CX], [0, F, CY], [0, 0, 1]])
    v, u = pixels_of(s.pc1)
    checked = 0
    for vv, uu in [(3, 2), (5, 7), (0, 4), (4, 0)]:
        rows = np.flatnonzero((v == vv) & (u == uu))
        assert len(rows) > 0, (vv, uu)
        d, c = float(arr["disp"][0, vv, uu]), float(arr["change"][0, vv, uu])
        du, dv = map(float, arr["flow"][0, vv, uu])
        p1, fl = hand_flow(d, c, uu, vv, du, dv)
        np.testing.assert_allclose(s.pc1[rows], np.broadcast_to(p1, (len(rows), 3)), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(s.flow3d[rows], np.broadcast_to(fl, (len(rows), 3)), rtol=1e-4, atol=1e-5)
        assert s.occ3d[rows].tolist() == [bool(arr["occ"][0, vv, uu])] * len(rows)
        checked += 1
    assert checked == 4
    # The full-resolution builder, straight from arrays, agrees at a pixel.
    cl = build_clouds(arr["disp"][0], arr["disp"][1], arr["change"][0], arr["flow"][0], ThingsConfig())
    du, dv = map(float, arr["flow"][0, 3, 2])
    p1, fl = hand_flow(float(arr["disp"][0, 3, 2]), float(arr["change"][0, 3, 2]), 2, 3, du, dv)
    np.testing.assert_allclose(cl.pc1.reshape(6, 8, 3)[3, 2], p1, rtol=1e-5)
    np.testing.assert_allclose(cl.flow3d.reshape(6, 8, 3)[3, 2], fl, rtol=1e-4, atol=1e-6)


def test_masks(tmp_path):
    arr = write_things_split(tmp_path)
    ds = FlyingThings3DSubset(tmp_path, "val", ThingsConfig(sampling=SamplingConfig(n_points=4096)))
    s = ds[0]
    v, u = pixels_of(s.pc1)
    seen = set(zip(v.tolist(), u.tolist()))
    assert (0, 0) not in seen  # depth 52.5 m >= 35 m: dropped
    assert (0, 1) not in seen  # NaN disparity: dropped
    assert (2, 0) not in seen  # NaN flow makes pc1 + flow NaN: dropped
    assert len(seen) == 6 * 8 - 3  # every other pixel is kept (and drawn)
    assert (s.pc1[:, 2] < 35.0).all() and np.isfinite(s.pc1).all() and np.isfinite(s.flow3d).all()
    # pc2 has its own masks: frame 1 has no special pixels, so all 48 appear.
    assert len(set(zip(*(a.tolist() for a in pixels_of(s.pc2))))) == 48
    # 2D validity: |u| >= 500 invalid, ||flow|| >= 250 masked, NaN invalid; everything else valid.
    assert not s.flow2d_valid[1, 0] and not s.flow2d_valid[1, 1] and not s.flow2d_valid[2, 0]
    assert s.flow2d_valid.sum() == 48 - 3
    assert np.isfinite(s.flow2d).all() and s.flow2d[2, 0, 0] == 0.0  # NaN flow zeroed so masked losses stay finite
    np.testing.assert_array_equal(s.occ2d, arr["occ"][0])
    np.testing.assert_allclose(s.flow2d[s.flow2d_valid], arr["flow"][0][s.flow2d_valid])


def test_depth_cut_boundary(tmp_path):
    arr = write_things_split(tmp_path, n_frames=2)
    d = -read_pfm(tmp_path / "val/disparity/left/0000000.pfm")
    d[2, 2], d[2, 3] = 29.9, 30.1  # depth 35.1 m (dropped) and 34.9 m (kept)
    write_pfm(tmp_path / "val/disparity/left/0000000.pfm", -d)
    s = FlyingThings3DSubset(tmp_path, "val", ThingsConfig(sampling=SamplingConfig(n_points=4096)))[0]
    seen = set(zip(*(a.tolist() for a in pixels_of(s.pc1))))
    assert (2, 2) not in seen and (2, 3) in seen
    assert arr["disp"].shape[0] == 2


def test_val_sampling_is_fixed_with_seed_0_and_train_draws_differ(tmp_path):
    write_things_split(tmp_path, split="val")
    write_things_split(tmp_path, split="train")
    cfg = ThingsConfig(sampling=SamplingConfig(n_points=16, n_stored=24))
    a, b = FlyingThings3DSubset(tmp_path, "val", cfg), FlyingThings3DSubset(tmp_path, "val", cfg)
    np.testing.assert_array_equal(a[0].pc1, b[0].pc1)
    np.testing.assert_array_equal(a[0].pc1, a[0].pc1)
    np.testing.assert_array_equal(a[1].pc2, b[1].pc2)
    # Seed 0: the first 16 valid pixels drawn by default_rng(0) are pc1's, in that order.
    valid = build_clouds(*_pair_arrays(tmp_path / "val", 0), ThingsConfig()).valid1
    expected = np.random.default_rng(0).choice(valid, size=16, replace=False)
    v, u = pixels_of(a[0].pc1)
    np.testing.assert_array_equal(v * 8 + u, expected)

    train = FlyingThings3DSubset(tmp_path, "train", cfg)
    assert train.sampler.mode == "train"
    draws = [train[0] for _ in range(4)]
    assert not all(np.array_equal(draws[0].pc1, d.pc1) for d in draws[1:])
    # Every draw comes from the pair's fixed pool of n_stored pixels (what CamLiFlow's preprocessing stores).
    pools = set()
    for d in draws:
        v, u = pixels_of(d.pc1)
        pools |= set((v * 8 + u).tolist())
    assert len(pools) <= 24
    # A seeded train set draws from (seed, epoch, pair) only: the same draw in the same epoch (so a resumed run
    # repeats the uninterrupted one), another draw in the next epoch.
    s1 = FlyingThings3DSubset(tmp_path, "train", cfg, seed=7)
    s2 = FlyingThings3DSubset(tmp_path, "train", cfg, seed=7)
    first = s1[0].pc1
    np.testing.assert_array_equal(first, s2[0].pc1)
    np.testing.assert_array_equal(first, s1[0].pc1)
    s1.sampler.epoch = 1
    assert not np.array_equal(first, s1[0].pc1)


def _pair_arrays(split_dir: Path, k: int):
    disp1 = -read_pfm(split_dir / "disparity/left" / f"{k:07d}.pfm")
    disp2 = -read_pfm(split_dir / "disparity/left" / f"{k + 1:07d}.pfm")
    change = -read_pfm(split_dir / "disparity_change/left/into_future" / f"{k:07d}.pfm")
    return disp1, disp2, change, read_flo(split_dir / "flow/left/into_future" / f"{k:07d}.flo")


def test_pc2_comes_from_disparity_2_not_pc1_plus_flow(tmp_path):
    # A moving case: everything moves 2 px right and its disparity grows by 5; frame 2's disparity is its own map.
    arr = write_things_split(tmp_path, n_frames=2)
    d = tmp_path / "val"
    write_flo(d / "flow/left/into_future/0000000.flo", np.full((6, 8, 2), (2.0, 0.0), np.float32))
    write_pfm(d / "disparity_change/left/into_future/0000000.pfm", np.full((6, 8), -5.0, np.float32))
    disp2 = np.random.default_rng(9).uniform(50, 90, (6, 8)).astype(np.float32)
    write_pfm(d / "disparity/left/0000001.pfm", -disp2)
    cfg = ThingsConfig(sampling=SamplingConfig(n_points=4096))
    s = FlyingThings3DSubset(tmp_path, "val", cfg)[0]
    cl = build_clouds(arr["disp"][0], disp2, np.full((6, 8), 5.0, np.float32), np.zeros((6, 8, 2), np.float32), cfg)
    # Every pc2 point is a back-projection of disparity 2 at its own pixel ...
    v, u = pixels_of(s.pc2)
    np.testing.assert_allclose(s.pc2, cl.pc2.reshape(6, 8, 3)[v, u], rtol=1e-6)
    # ... and pc1 + flow lands elsewhere: the warped cloud is not the input pc2.
    warped = s.pc1 + s.flow3d
    dist = np.linalg.norm(warped[:, None, :] - cl.pc2[None, :, :], axis=-1).min(axis=1)
    assert (dist > 1e-3).mean() > 0.9


def test_bad_layouts(tmp_path):
    with pytest.raises(DvloInputError, match="split folder not found"):
        FlyingThings3DSubset(tmp_path, "val")
    write_things_split(tmp_path)
    (tmp_path / "val/disparity/left/0000002.pfm").unlink()
    with pytest.raises(DvloInputError, match="0000002.pfm") as e:
        FlyingThings3DSubset(tmp_path, "val")
    assert "pair 0000001 -> 0000002" in str(e.value)
    import shutil

    shutil.rmtree(tmp_path / "val/flow_occlusions")
    with pytest.raises(DvloInputError, match="flow_occlusions"):
        FlyingThings3DSubset(tmp_path, "val")


def test_size_mismatch_is_refused(tmp_path):
    write_things_split(tmp_path)
    write_occlusion_png(tmp_path / "val/flow_occlusions/left/into_future/0000001.png", np.zeros((5, 8), bool))
    ds = FlyingThings3DSubset(tmp_path, "val")
    ds[0]
    with pytest.raises(DvloInputError, match="0000001.png"):
        ds[1]


def test_pairs_come_from_forward_flow_files(tmp_path):
    write_things_split(tmp_path, n_frames=4)
    (tmp_path / "val/flow/left/into_future/0000001.flo").unlink()  # e.g. the last frame of a scene
    ds = FlyingThings3DSubset(tmp_path, "val")
    assert len(ds) == 2 and [ds.pair_name(i) for i in range(2)] == ["val/0000000", "val/0000002"]


# ------------------------------------------------------------------------------------------- simulator extras


def test_sim_points_in_camera_frame_with_ego_motion_flow(tmp_path):
    truth = write_sim_root(tmp_path)
    ds = SimFlowDataset(tmp_path, config=SimFlowConfig(sampling=SamplingConfig(n_points=256)))
    assert len(ds) == 2 and ds.pair_name(1) == "00/000001"
    s = ds[0]
    P2 = np.zeros((3, 4))
    P2[:, :3], P2[:, 3] = SIM_K, SIM_K @ SIM_T2
    # Map each pc1 point back to its scan row (world points are distinct).
    Rt, t = SIM_TR[:3, :3], SIM_TR[:3, 3] + SIM_T2
    cam1 = truth["scans"][0].astype(np.float64) @ Rt.T + t
    rows = np.argmin(np.linalg.norm(s.pc1[:, None, :] - cam1[None], axis=-1), axis=1)
    np.testing.assert_allclose(s.pc1, cam1[rows], atol=1e-4)
    # Projection through the contract's K equals KITTI's P2·Tr·X on the raw scan (the spec's projection).
    hom = np.hstack([truth["scans"][0][rows].astype(np.float64), np.ones((len(rows), 1))])
    img = (P2 @ SIM_TR @ hom.T).T
    np.testing.assert_allclose((s.pc1 @ s.K.T)[:, :2] / s.pc1[:, 2:], img[:, :2] / img[:, 2:], atol=1e-3)
    # Only points the camera sees, nearer than 35 m.
    uv = img[:, :2] / img[:, 2:]
    assert (s.pc1[:, 2] > 0).all() and (s.pc1[:, 2] < 35).all()
    assert (uv > -0.5).all() and (uv[:, 0] < 29.5).all() and (uv[:, 1] < 19.5).all()
    # Scene flow: pc1 + flow3d is the same world point in camera frame i+1 (a static world moves by ego-motion).
    cam2 = truth["scans"][1].astype(np.float64) @ Rt.T + t
    np.testing.assert_allclose(s.pc1 + s.flow3d, cam2[rows], atol=1e-4)
    assert np.linalg.norm(s.flow3d, axis=1).min() > 0.5  # the ego-motion is not zero
    # pc2 is scan i+1's own sample, in its own frame.
    d2 = np.linalg.norm(s.pc2[:, None, :] - cam2[None], axis=-1).min(axis=1)
    assert d2.max() < 1e-4
    assert s.moving is not None and s.moving.shape == (256,) and not s.moving.any()


def test_sim_2d_flow_masks_and_occlusion(tmp_path):
    truth = write_sim_root(tmp_path)
    s = SimFlowDataset(tmp_path)[0]
    assert s.image1.shape == (20, 30, 3) and s.flow2d.shape == (20, 30, 2)
    np.testing.assert_array_equal(s.flow2d, truth["flow2d"][0])
    np.testing.assert_array_equal(s.flow2d_valid, truth["depth"][0] > 0)  # sky invalid, occluded pixels valid
    np.testing.assert_array_equal(s.occ2d, truth["occ"][0])
    # Per point: the occlusion PNG at the point's pixel (or the target leaving the view).
    uv = np.floor(s.pc1 @ s.K.T / s.pc1[:, 2:3] + 0.5).astype(int)
    from_png = truth["occ"][0][uv[:, 1], uv[:, 0]]
    target = s.pc1 + s.flow3d  # in camera frame i+1
    tuv = np.floor(target @ s.K.T / target[:, 2:3] + 0.5)
    gone = (target[:, 2] <= 0) | (tuv[:, 0] < 0) | (tuv[:, 0] > 29) | (tuv[:, 1] < 0) | (tuv[:, 1] > 19)
    np.testing.assert_array_equal(s.occ3d, from_png | gone)
    assert from_png.any() and (~from_png).any()
    np.testing.assert_array_equal(SimFlowDataset(tmp_path)[0].pc1, s.pc1)  # val: fixed, seed 0


def test_sim_bad_extras(tmp_path):
    with pytest.raises(DvloInputError, match="extras"):
        SimFlowDataset(tmp_path)
    write_sim_root(tmp_path)
    np.save(tmp_path / "extras/00/scene_flow/000001.npy", np.zeros((7, 3), np.float32))
    ds = SimFlowDataset(tmp_path)
    with pytest.raises(DvloInputError, match=r"scene_flow/000001.npy.*shape \[7, 3\]"):
        ds[1]
    (tmp_path / "extras/00/flow_2/000001.npy").unlink()
    with pytest.raises(DvloInputError, match="flow_2/000001.npy"):
        SimFlowDataset(tmp_path)
    with pytest.raises(DvloInputError, match="'07'"):
        SimFlowDataset(tmp_path, ["07"])


def test_collate_stacks_the_contract(tmp_path):
    from dvlo.flow.sample import collate_flow

    write_things_split(tmp_path)
    ds = FlyingThings3DSubset(tmp_path, "val", ThingsConfig(sampling=SamplingConfig(n_points=32)))
    b = collate_flow([ds[0], ds[1]])
    assert b["name"] == ["val/0000000", "val/0000001"]
    assert tuple(b["pc1"].shape) == (2, 32, 3) and tuple(b["flow2d"].shape) == (2, 6, 8, 2)
    assert tuple(b["image1"].shape) == (2, 6, 8, 3) and tuple(b["K"].shape) == (2, 3, 3)
    assert "moving" not in b  # FlyingThings3D has no moving mask
