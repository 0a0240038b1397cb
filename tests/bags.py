"""Writing ROS bags for the tests with rosbags' own writers: ROS 1 (.bag), ROS 2 sqlite3 and ROS 2 mcap.

`write_frames_bag` turns any source with `scan(i)`, `image(i)`, `times` and a KITTI `calib` (a simulated or a real
KITTI sequence) into a bag whose camera info and /tf_static carry that calibration: CameraInfo K = P2's 3x3, P = P2,
and base_link -> velodyne, base_link -> camera_optical with T_camera_velodyne = Tr.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

KINDS = ("ros1", "sqlite3", "mcap")
T0_NS = 1_700_000_000_123_456_789  # the bags' clock at the first scan


def typestore(kind: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if kind != "ros1":
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    extra = get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    extra.update(get_types_from_msg("std_msgs/Header header\nstring child_frame_id\n"
                                    "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist",
                                    "nav_msgs/msg/Odometry"))
    ts.register(extra)
    return ts


class Msgs:
    """Message builders for one typestore (ROS 1 and ROS 2 differ in Header.seq and CameraInfo's field case)."""

    def __init__(self, kind: str):
        self.kind = kind
        self.ts = typestore(kind)
        self.T = self.ts.types

    def header(self, stamp_ns: int, frame: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.kind == "ros1":
            return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def cloud(self, stamp_ns: int, frame: str, scan: np.ndarray, layout: str = "f32", times=None):
        """layout f32: x, y, z, intensity float32 (step 16); f64: float64 x, y, z, float32 intensity and time, padded
        to step 40, two rows with row padding; xyz: float32 x, y, z only (no intensity)."""
        PF = self.T["sensor_msgs/msg/PointField"]
        n = len(scan)
        if layout == "f32":
            names, fmts, offs, step = ["x", "y", "z", "intensity"], ["<f4"] * 4, [0, 4, 8, 12], 16
        elif layout == "f64":
            names, fmts, offs, step = ["x", "y", "z", "intensity", "time"], ["<f8"] * 3 + ["<f4", "<f4"], \
                [0, 8, 16, 28, 32], 40
        elif layout == "xyz":
            names, fmts, offs, step = ["x", "y", "z"], ["<f4"] * 3, [0, 4, 8], 12
        elif layout == "z16":  # a layout the reader refuses: z as int16
            names, fmts, offs, step = ["x", "y", "z"], ["<f4", "<f4", "<i2"], [0, 4, 8], 12
        else:
            raise ValueError(layout)
        dt = np.dtype({"names": names, "formats": fmts, "offsets": offs, "itemsize": step})
        rec = np.zeros(n, dtype=dt)
        for k, name in enumerate(("x", "y", "z", "intensity")[: len(names)]):
            if name in names:
                rec[name] = scan[:, k]
        if "time" in names:
            rec["time"] = np.zeros(n) if times is None else times
        height = 2 if layout == "f64" and n % 2 == 0 else 1
        width = n // height
        row = rec.tobytes()
        pad = 8 if height == 2 else 0  # row padding: row_step > width · point_step
        data = b"".join(row[r * width * step:(r + 1) * width * step] + b"\0" * pad for r in range(height))
        types = {"<i2": 3, "<f4": 7, "<f8": 8}
        fields = [PF(name=nm, offset=o, datatype=types[f], count=1) for nm, f, o in zip(names, fmts, offs)]
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame), height=height, width=width, fields=fields, is_bigendian=False,
            point_step=step, row_step=width * step + pad, data=np.frombuffer(data, dtype=np.uint8), is_dense=True)

    def image(self, stamp_ns: int, frame: str, rgb: np.ndarray, encoding: str = "rgb8"):
        order = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2, 3], "bgra8": [2, 1, 0, 3], "mono8": [0]}
        px = rgb
        if encoding in ("rgba8", "bgra8"):
            px = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
        px = np.ascontiguousarray(px[..., order.get(encoding, [0, 1, 2])])
        h, w, c = px.shape
        return self.T["sensor_msgs/msg/Image"](header=self.header(stamp_ns, frame), height=h, width=w,
                                               encoding=encoding, is_bigendian=0, step=w * c,
                                               data=px.reshape(-1).copy())

    def compressed(self, stamp_ns: int, frame: str, rgb: np.ndarray, fmt: str = "png"):
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG" if fmt == "png" else "JPEG", quality=95)
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(stamp_ns, frame), format=fmt,
                                                         data=np.frombuffer(buf.getvalue(), dtype=np.uint8))

    def camera_info(self, stamp_ns: int, frame: str, hw, K, D, R, P, model: str = "plumb_bob"):
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        mats = {"D": np.asarray(D, float).reshape(-1), "K": np.asarray(K, float).reshape(-1),
                "R": np.asarray(R, float).reshape(-1), "P": np.asarray(P, float).reshape(-1)}
        if self.kind != "ros1":
            mats = {k.lower(): v for k, v in mats.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(stamp_ns, frame), height=hw[0], width=hw[1],
                                                    distortion_model=model, binning_x=0, binning_y=0, roi=roi, **mats)

    def _pose(self, T: np.ndarray):
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy's order is ROS's: (x, y, z, w)
        return (self.T["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                self.T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def tf(self, stamp_ns: int, links: list[tuple[str, str, np.ndarray]]):
        """links: (parent, child, T_parent_child)."""
        out = []
        for parent, child, T in links:
            p, q = self._pose(T)
            tr = self.T["geometry_msgs/msg/Transform"](
                translation=self.T["geometry_msgs/msg/Vector3"](x=p.x, y=p.y, z=p.z), rotation=q)
            out.append(self.T["geometry_msgs/msg/TransformStamped"](header=self.header(stamp_ns, parent),
                                                                   child_frame_id=child, transform=tr))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=out)

    def odometry(self, stamp_ns: int, world: str, child: str, T: np.ndarray):
        p, q = self._pose(T)
        pose = self.T["geometry_msgs/msg/PoseWithCovariance"](
            pose=self.T["geometry_msgs/msg/Pose"](position=p, orientation=q), covariance=np.zeros(36))
        v = self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = self.T["geometry_msgs/msg/TwistWithCovariance"](
            twist=self.T["geometry_msgs/msg/Twist"](linear=v, angular=v), covariance=np.zeros(36))
        return self.T["nav_msgs/msg/Odometry"](header=self.header(stamp_ns, world), child_frame_id=child,
                                               pose=pose, twist=twist)


@dataclass
class BagSpec:
    """What to put in a frames bag besides the frames; the defaults make a good bag."""

    layout: str = "f32"
    encoding: str = "rgb8"  # an Image encoding, or "png" / "jpeg" for CompressedImage
    lidar_topic: str = "/velodyne_points"
    image_topic: str = "/camera/color/image_raw"
    info_topic: str = "/camera/color/camera_info"
    lidar_frame: str = "velodyne"
    camera_frame: str = "camera_color_optical_frame"
    tf: str = "tree"  # tree: base_link -> velodyne and base_link -> camera; chain: velodyne -> camera; none
    image_offset_ns: int = 3_000_000  # image stamp - scan stamp
    extra_scan: bool = True  # one more scan, 0.5 s after the last, without an image: skipped
    D: np.ndarray | None = None  # distortion of a raw camera, with `raw_images` the distorted frames
    raw_images: list | None = None
    with_info: bool = True
    poses: np.ndarray | None = None  # cam0 poses: written as nav_msgs/Odometry of base_link on /ground_truth
    overrides: dict = field(default_factory=dict)  # frame -> image message to write instead (bad frames)


T_BASE_VELO = np.array([[0.995, -0.0998, 0, 0.5], [0.0998, 0.995, 0, 0.0], [0, 0, 1, 1.7], [0, 0, 0, 1]])
T_BASE_VELO[:3, :3] = np.linalg.svd(T_BASE_VELO[:3, :3])[0] @ np.linalg.svd(T_BASE_VELO[:3, :3])[2]  # exactly rigid


def stamps_ns(times: np.ndarray) -> np.ndarray:
    return T0_NS + np.round(np.asarray(times) * 1e9).astype(np.int64)


def write_frames_bag(path: Path, kind: str, source, n: int, spec: BagSpec | None = None) -> Path:
    """A bag of the first n frames of `source`; returns the path to pass as --data."""
    spec = spec or BagSpec()
    m = Msgs(kind)
    calib = source.calib
    h, w = source.image(0).shape[:2]
    stamps = stamps_ns(np.asarray(source.times[:n]) - source.times[0])
    msgs = []  # (topic, msgtype, bag time, message)
    Tr = calib.Tr
    if spec.tf == "tree":
        links = [("base_link", spec.lidar_frame, T_BASE_VELO),
                 ("base_link", spec.camera_frame, T_BASE_VELO @ np.linalg.inv(Tr))]
    elif spec.tf == "chain":
        links = [("/" + spec.lidar_frame, spec.camera_frame, np.linalg.inv(Tr))]  # ROS 1 style leading '/'
    else:
        links = [("base_link", "imu", np.eye(4))]
    if spec.tf != "absent":
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", stamps[0] - 1, m.tf(stamps[0] - 1, links)))
    if spec.with_info:
        D = np.zeros(5) if spec.D is None else spec.D
        info = m.camera_info(stamps[0], spec.camera_frame, (h, w), calib.P2[:, :3], D, np.eye(3), calib.P2)
        msgs.append((spec.info_topic, "sensor_msgs/msg/CameraInfo", stamps[0], info))
    compressed = spec.encoding in ("png", "jpeg")
    img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    for i in range(n):
        scan = source.scan(i)
        times = None
        if spec.layout == "f64":
            times = -np.arctan2(scan[:, 1], scan[:, 0]) / (2 * np.pi) * 0.1 + 0.05  # 0..0.1 s, back to back
        msgs.append((spec.lidar_topic, "sensor_msgs/msg/PointCloud2", stamps[i] + 1000,
                     m.cloud(stamps[i], spec.lidar_frame, scan, spec.layout, times)))
        rgb = source.image(i) if spec.raw_images is None else spec.raw_images[i]
        t_img = stamps[i] + spec.image_offset_ns
        if i in spec.overrides:
            img = spec.overrides[i](m, t_img, spec.camera_frame)
        elif compressed:
            img = m.compressed(t_img, spec.camera_frame, rgb, spec.encoding)
        else:
            img = m.image(t_img, spec.camera_frame, rgb, spec.encoding)
        msgs.append((spec.image_topic, img_type, t_img + 2000, img))
        if spec.poses is not None:
            T_w_base = spec.poses[i] @ Tr @ np.linalg.inv(T_BASE_VELO)  # cam0 pose -> base_link pose
            msgs.append(("/ground_truth", "nav_msgs/msg/Odometry", stamps[i], m.odometry(stamps[i], "map",
                                                                                           "base_link", T_w_base)))
    if spec.extra_scan:
        t = stamps[n - 1] + 500_000_000
        msgs.append((spec.lidar_topic, "sensor_msgs/msg/PointCloud2", t, m.cloud(t, spec.lidar_frame,
                                                                                 source.scan(0), spec.layout)))
    return write_bag(path, kind, m, msgs)


def write_bag(path: Path, kind: str, m: Msgs, msgs: list) -> Path:
    """Write (topic, msgtype, bag time ns, message) tuples; returns the bag path (a folder for ROS 2)."""
    msgs = sorted(msgs, key=lambda x: x[2])
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        path = path.with_suffix(".bag")
        with Writer(path) as writer:
            _write_all(writer, m, msgs, m.ts.serialize_ros1)
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        _write_all(writer, m, msgs, m.ts.serialize_cdr)
    return path


def _write_all(writer, m: Msgs, msgs: list, serialize) -> None:
    conns = {}
    for topic, msgtype, t, msg in msgs:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=m.ts)
        writer.write(conns[topic], int(t), serialize(msg, msgtype))
