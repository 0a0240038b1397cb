"""Network inputs: images resized by `image_scale` keep their calibration exact (pixel-centre convention)."""

from __future__ import annotations

import numpy as np
import torch

from dvlo.model import DVLOConfig
from dvlo.model.inputs import batch_frames, crop_note, range_image_inputs, resize_image, scaled_projection
from test_kitti_io import CALIB


def test_scaled_projection_lands_on_the_resized_pixel():
    # A ramp image whose value is the original column (row) coordinate of each pixel centre.
    H, W, s = 40, 120, 0.5
    ramp_u = torch.arange(W, dtype=torch.float64).expand(H, W)
    ramp_v = torch.arange(H, dtype=torch.float64)[:, None].expand(H, W)
    img = torch.stack((ramp_u, ramp_v, ramp_u))  # [3, H, W]
    small = resize_image(img, s)  # [3, 20, 60]
    assert small.shape == (3, 20, 60)
    P = np.array([[50.0, 0, 60, 3], [0, 50, 20, 1], [0, 0, 1, 0.01]])
    Ps = scaled_projection(P, s)
    for X in ([0.3, -0.1, 2.0], [-0.5, 0.2, 3.0], [0.1, 0.1, 1.5]):
        x = P @ np.r_[X, 1.0]
        u, v = x[0] / x[2], x[1] / x[2]  # original pixel coordinates
        xs = Ps @ np.r_[X, 1.0]
        us, vs = xs[0] / xs[2], xs[1] / xs[2]  # coordinates in the resized image
        # Bilinear read of the resized ramp at (us, vs) gives back the original coordinate.
        grid = torch.tensor([[[[2 * (us + 0.5) / 60 - 1, 2 * (vs + 0.5) / 20 - 1]]]], dtype=torch.float64)
        val = torch.nn.functional.grid_sample(small[None], grid, align_corners=False)[0, :, 0, 0]
        assert abs(val[0] - u) < 1e-6 and abs(val[1] - v) < 1e-6, (u, v, val)


def test_small_config_sees_the_whole_image():
    cfg = DVLOConfig.small()
    rng = np.random.default_rng(0)
    # Points ahead in a wide fan: some project into the right half of a 376x1241 image.
    n = 20000
    az = rng.uniform(-0.7, 0.7, n)
    r = rng.uniform(5, 25, n)
    scan = np.stack((r * np.cos(az), r * np.sin(az), rng.uniform(-1.5, 1.0, n)), 1).astype(np.float32)
    image = np.zeros((376, 1241, 3), np.uint8)
    batch = batch_frames([scan], [image], CALIB, cfg)
    assert batch.image_hw[0].tolist() == [188, 620]  # resized whole, not cropped to 192x648
    grid = range_image_inputs(batch, cfg)
    u = grid.uv[..., 0][grid.fusable]
    assert grid.fusable.sum() > 100
    assert u.max() > 550 and u.min() < 60  # both image edges have fusable points (in resized pixels)
    # The paper config keeps the full resolution.
    full = batch_frames([scan], [image], CALIB, DVLOConfig.paper())
    assert full.image_hw[0].tolist() == [376, 1241]
    torch.testing.assert_close(full.P2[0].double(), torch.as_tensor(CALIB.P2), rtol=1e-6, atol=1e-4)


def test_crop_note_says_when_and_how_much_of_a_larger_image_the_model_sees():
    small = DVLOConfig.small()  # image_scale 0.5, image_hw 192×648
    assert crop_note((376, 1241), small) is None and crop_note((375, 1242), small) is None  # KITTI fits whole
    assert crop_note((720, 1280), DVLOConfig.paper()) is not None  # 720 rows > 384
    note = crop_note((720, 1280), small)  # 360×640: 192 of its 360 rows
    assert "360×640" in note and "top-left 192×640 (53 %)" in note, note
    batch = batch_frames([np.ones((10, 3), np.float32)], [np.zeros((720, 1280, 3), np.uint8)], CALIB, small)
    assert batch.image_hw[0].tolist() == [192, 640]  # what the note says the model sees


def test_normalisation_table_gives_the_formula_exactly():
    from dvlo.model.inputs import IMAGENET_MEAN, IMAGENET_STD, normalise_image

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (7, 11, 3), dtype=np.uint8)
    image[0, :3] = [[0, 0, 0], [255, 255, 255], [1, 128, 254]]  # both ends of the table
    x = torch.as_tensor(image).permute(2, 0, 1).float() / 255.0
    want = (x - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)
    got = normalise_image(image)
    assert got.shape == (3, 7, 11) and got.dtype == torch.float32
    assert torch.equal(got, want)
    image.flags.writeable = False  # read-only input (numpy views of decoded PNGs) works too
    assert torch.equal(normalise_image(image), want)
