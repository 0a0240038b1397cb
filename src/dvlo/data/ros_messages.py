"""Decoding of the ROS messages a bag reader needs, from the message objects `rosbags` deserialises.

- `sensor_msgs/PointCloud2` -> [N, 4] float32 x, y, z, intensity (0 without one), and per-point times if the cloud
  has a time field;
- `sensor_msgs/Image` (rgb8, bgr8, rgba8, bgra8, mono8) and `sensor_msgs/CompressedImage` (jpeg, png) -> [H, W, 3]
  uint8 RGB;
- `sensor_msgs/CameraInfo` -> `CameraModel` (K, D, R, P) and its rectification (`Rectifier`): a raw image whose
  model has distortion is resampled onto the rectified grid of P, as ROS's image_proc does;
- `tf2_msgs/TFMessage` -> a tree of static transforms, searched for the LiDAR -> camera chain.

Every function raises `ValueError` with the problem in words; the bag reader turns it into a `DvloInputError` naming
the bag and the topic. ROS 1 and ROS 2 spell CameraInfo's matrices `K` and `k`: both are read.
"""

from __future__ import annotations

import io
from collections import deque
from dataclasses import dataclass

import numpy as np

from dvlo.geometry.numpy_se3 import quat_to_matrix

# ------------------------------------------------------------------------------------------------ PointCloud2

# sensor_msgs/PointField datatypes -> numpy scalar types (little-endian; a big-endian cloud swaps them).
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_FIELDS = ("intensity", "reflectance", "reflectivity", "i")
# Per-point time fields of the common drivers: velodyne `time` (s), ouster `t` (ns), hesai `timestamp` (s), livox
# `offset_time` (ns). The unit is inferred from the spread (`time_field_seconds`).
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time")


@dataclass
class Cloud:
    points: np.ndarray  # [N, 4] float32 x, y, z, intensity (0 where the cloud has none); non-finite points dropped
    times: np.ndarray | None  # [N] float64 per-point time in the field's own unit, None without a time field
    time_field: str | None


def cloud_layout(msg) -> tuple[np.dtype, str | None, str | None]:
    """The structured dtype of one point (`point_step` bytes) and the names of the intensity and time fields.
    Refuses clouds without float x, y, z (e.g. a depth image packed as a cloud)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        have = ", ".join(f"{f.name}:{POINT_FIELD_TYPES.get(f.datatype, f.datatype)}" for f in msg.fields) or "none"
        raise ValueError(f"point layout has no {', '.join(missing)} field (fields: {have})")
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    intensity = next((n for n in INTENSITY_FIELDS if n in fields), None)
    time = next((n for n in TIME_FIELDS if n in fields), None)
    for name in ("x", "y", "z", intensity, time):
        if name is None:
            continue
        f = fields[name]
        if f.datatype not in POINT_FIELD_TYPES:
            raise ValueError(f"point field {name} has unknown datatype {f.datatype}")
        if name in ("x", "y", "z") and f.datatype not in (7, 8):
            raise ValueError(f"point field {name} is {POINT_FIELD_TYPES[f.datatype]}, not float32 or float64")
        if f.count not in (0, 1):  # count 0 appears in some drivers' clouds and means 1
            raise ValueError(f"point field {name} has count {f.count}; only scalar fields are read")
        names.append(name)
        formats.append(endian + POINT_FIELD_TYPES[f.datatype])
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    if max(o + np.dtype(t).itemsize for o, t in zip(offsets, formats)) > msg.point_step:
        raise ValueError(f"point fields reach beyond point_step {msg.point_step}")
    return dtype, intensity, time


def decode_cloud(msg) -> Cloud:
    """A PointCloud2 of any point_step and row padding -> `Cloud`. Points with a NaN or inf coordinate (the
    'no return' cells of organised clouds) are dropped."""
    dtype, intensity, time = cloud_layout(msg)
    h, w = int(msg.height), int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.row_step < w * msg.point_step or data.size < h * msg.row_step:
        raise ValueError(f"cloud data holds {data.size} bytes, less than height {h} x row_step {msg.row_step} "
                         f"for width {w} x point_step {msg.point_step}")
    rows = data[: h * msg.row_step].reshape(h, msg.row_step)[:, : w * msg.point_step]  # [H, W·point_step], no pad
    pts = np.ascontiguousarray(rows).view(dtype).reshape(-1)  # [H·W] structured
    out = np.zeros((len(pts), 4), dtype=np.float32)  # [N, 4]
    for k, name in enumerate(("x", "y", "z")):
        out[:, k] = pts[name]
    if intensity is not None:
        out[:, 3] = pts[intensity]
    keep = np.isfinite(out).all(axis=1)
    times = None if time is None else pts[time].astype(np.float64)[keep]
    return Cloud(out[keep], times, time)


def time_field_seconds(times: np.ndarray) -> np.ndarray:
    """Per-point times in an unknown unit (s, ms, µs or ns, relative or absolute) -> seconds relative to the
    earliest point. The unit is the largest of s, ms, µs, ns whose spread is at most 1 s: a sweep lasts 0.05-0.2 s."""
    t = np.asarray(times, dtype=np.float64)
    t = t - t.min()
    span = float(t.max()) if t.size else 0.0
    for scale in (1.0, 1e-3, 1e-6, 1e-9):
        if span * scale <= 1.0:
            return t * scale
    return t * 1e-9


# ------------------------------------------------------------------------------------------------------ images

_RAW_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0]),
                  "mono8": (1, [0, 0, 0])}  # channels, which of them make R, G, B


def check_image_message(msg, msgtype: str) -> None:
    """Refuse an image message whose encoding (Image) or format (CompressedImage) is not read, before decoding."""
    if msgtype.endswith("CompressedImage"):
        fmt = msg.format.lower()
        if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
            raise ValueError(f"compressed image format {msg.format!r} is not jpeg or png")
    elif msg.encoding.lower() not in _RAW_ENCODINGS:
        raise ValueError(f"image encoding {msg.encoding!r} is not one of {', '.join(_RAW_ENCODINGS)}")


def decode_image(msg) -> np.ndarray:
    """sensor_msgs/Image -> [H, W, 3] uint8 RGB. Rows may be padded (step > width · channels)."""
    check_image_message(msg, "sensor_msgs/msg/Image")
    c, order = _RAW_ENCODINGS[msg.encoding.lower()]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * c or data.size < h * step:
        raise ValueError(f"image data holds {data.size} bytes, less than {h} rows of step {step} for {w}x{c}")
    px = data[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)  # [H, W, C]
    return np.ascontiguousarray(px[..., order])  # [H, W, 3]


def decode_compressed(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (format 'jpeg', 'png', or image_transport's 'bgr8; jpeg compressed bgr8') ->
    [H, W, 3] uint8 RGB. The codec, not the format string's colour order, decides the channels: PIL decodes to RGB."""
    from PIL import Image, UnidentifiedImageError

    check_image_message(msg, "sensor_msgs/msg/CompressedImage")
    try:
        with Image.open(io.BytesIO(np.asarray(msg.data, dtype=np.uint8).tobytes())) as im:
            if im.format not in ("JPEG", "PNG"):
                raise ValueError(f"compressed image holds {im.format}, not jpeg or png")
            return np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError, SyntaxError) as e:
        raise ValueError(f"compressed image does not decode ({e.__class__.__name__})") from None


def decode_any_image(msg, msgtype: str) -> np.ndarray:
    return decode_compressed(msg) if msgtype.endswith("CompressedImage") else decode_image(msg)


# ------------------------------------------------------------------------------------------------ camera model

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")  # radial-tangential with 5 or 8 coefficients


@dataclass(frozen=True)
class CameraModel:
    """A sensor_msgs/CameraInfo: the raw camera (K, D) and its rectified projection (R, P), all float64."""

    height: int
    width: int
    K: np.ndarray  # [3, 3] intrinsics of the raw (distorted) image
    D: np.ndarray  # [n] distortion coefficients k1, k2, p1, p2, k3[, k4, k5, k6]
    R: np.ndarray  # [3, 3] rotation from the camera frame to the rectified frame (identity for one camera)
    P: np.ndarray  # [3, 4] projection of the rectified frame into the rectified image
    distortion_model: str

    @property
    def needs_rectification(self) -> bool:
        """A raw image must be resampled unless it has no distortion and the rectified camera is the raw one."""
        return bool(np.any(self.D != 0) or not np.allclose(self.R, np.eye(3)) or not np.allclose(self.K, self.P[:, :3]))

    def rectified_from_camera(self) -> np.ndarray:
        """[4, 4]: camera-frame points -> the frame in which P is a pure [K' | 0] projection.

        P = K' [I | K'⁻¹ p4] and the rectified frame is R · X, so x_img = P [R X; 1] = K' (R X + K'⁻¹ p4). The
        fourth column p4 is zero for a monocular camera and −fx'·baseline for the right one of a stereo pair."""
        Kp = self.P[:, :3]
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = np.linalg.solve(Kp, self.P[:, 3])
        return T


def camera_model(msg) -> CameraModel:
    """sensor_msgs/CameraInfo -> `CameraModel`; refuses uncalibrated or binned/ROI infos and unknown models."""
    K, D, R, P = (_matrix(msg, name) for name in "KDRP")
    K, D, R, P = K.reshape(3, 3), D.reshape(-1), R.reshape(3, 3), P.reshape(3, 4)
    if not (np.isfinite(K).all() and np.isfinite(D).all() and np.isfinite(R).all() and np.isfinite(P).all()):
        raise ValueError("camera info holds NaN or inf")
    if P[0, 0] == 0 or P[1, 1] == 0 or P[2, 2] == 0:
        raise ValueError("camera info has no projection P (an uncalibrated camera: all zeros)")
    if msg.binning_x > 1 or msg.binning_y > 1 or msg.roi.width or msg.roi.height:
        raise ValueError("camera info uses binning or a region of interest; only full images are read")
    model = msg.distortion_model or ("plumb_bob" if D.size in (0, 5) else "")
    if np.any(D != 0):
        if model not in DISTORTION_MODELS:
            raise ValueError(f"distortion model {msg.distortion_model!r} cannot be rectified (only "
                             f"{', '.join(DISTORTION_MODELS)}); record the image_rect topic instead")
        if K[0, 0] == 0 or K[1, 1] == 0:
            raise ValueError("camera info has distortion D but no intrinsics K")
    D = np.concatenate([D, np.zeros(max(0, 8 - D.size))])[:8]
    return CameraModel(int(msg.height), int(msg.width), K, D, R, P, model)


def _matrix(msg, name: str) -> np.ndarray:
    """A CameraInfo matrix as float64: ROS 1 names them K, D, R, P; ROS 2 k, d, r, p."""
    return np.asarray(getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.lower()), dtype=np.float64)


def distort(model: CameraModel, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates -> distorted ones (ROS/OpenCV radial-tangential, 8 coefficients):
    x_d = x·radial + 2·p1·x·y + p2·(r² + 2x²), y_d = y·radial + p1·(r² + 2y²) + 2·p2·x·y,
    radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = model.D
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


class Rectifier:
    """Resamples raw images onto the rectified grid of a `CameraModel` (image_proc's rectify, in numpy).

    For each rectified pixel (u, v): the ray K'⁻¹ [u, v, 1] in the rectified frame, rotated back into the camera
    frame by Rᵀ, is distorted with D and projected with K: that raw pixel is sampled bilinearly. Rectified pixels
    whose raw pixel falls outside the image are black. The map is computed once."""

    def __init__(self, model: CameraModel):
        self.model = model
        h, w = model.height, model.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)  # [H, W] each
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(model.P[:, :3]).T  # [H, W, 3] rectified
        cam = rays @ model.R  # [H, W, 3] = (Rᵀ · ray) per pixel: back into the camera frame
        x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
        xd, yd = distort(model, x, y)
        K = model.K
        self.map_u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]  # [H, W] raw pixel column
        self.map_v = K[1, 1] * yd + K[1, 2]  # [H, W] raw pixel row

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return bilinear(image, self.map_u, self.map_v)


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample [H, W, C] uint8 at float pixel coordinates [h, w] (pixel centres at integers); outside: 0."""
    H, W = image.shape[:2]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u0 = np.clip(np.floor(u), 0, W - 2).astype(np.int64)
    v0 = np.clip(np.floor(v), 0, H - 2).astype(np.int64)
    fu, fv = (np.clip(u - u0, 0, 1))[..., None], (np.clip(v - v0, 0, 1))[..., None]  # [h, w, 1]
    img = image.astype(np.float32)
    top = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu  # [h, w, C]
    bottom = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    out = top * (1 - fv) + bottom * fv
    out[~inside] = 0
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# -------------------------------------------------------------------------------------------------------- tf


def strip_frame(frame_id: str) -> str:
    """ROS 1 frame ids may carry a leading '/'; tf2 drops it."""
    return frame_id.lstrip("/")


def transform_matrix(tf) -> np.ndarray:
    """geometry_msgs/Transform -> [4, 4]; the quaternion is (x, y, z, w) as ROS stores it."""
    q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(q).all() or n == 0:
        raise ValueError("transform has a zero or non-finite rotation quaternion")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)  # normalises
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


class TransformTree:
    """Static transforms as an undirected graph: each TransformStamped gives parent <- child (T_parent_child maps
    child coordinates into the parent frame) and its inverse."""

    def __init__(self):
        self.edges: dict[str, dict[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        parent, child = strip_frame(parent), strip_frame(child)
        self.edges.setdefault(parent, {})[child] = T_parent_child
        self.edges.setdefault(child, {})[parent] = np.linalg.inv(T_parent_child)

    def add_message(self, msg) -> None:
        for t in msg.transforms:
            self.add(t.header.frame_id, t.child_frame_id, transform_matrix(t.transform))

    @property
    def frames(self) -> list[str]:
        return sorted(self.edges)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source ([4, 4], maps source-frame points into the target frame) through the tree, or None.
        Breadth-first: the chain goes up from one frame to a common ancestor and down to the other."""
        target, source = strip_frame(target), strip_frame(source)
        if target == source:
            return np.eye(4)
        seen = {source: np.eye(4)}  # frame -> T_frame_source
        queue = deque([source])
        while queue:
            frame = queue.popleft()
            for nxt, T_frame_nxt in self.edges.get(frame, {}).items():
                if nxt not in seen:
                    seen[nxt] = np.linalg.inv(T_frame_nxt) @ seen[frame]  # T_nxt_source = T_nxt_frame · T_frame_src
                    if nxt == target:
                        return seen[nxt]
                    queue.append(nxt)
        return None
