"""ROS 1 bags, ROS 2 bags (sqlite3 or mcap) and plain .mcap files as one odometry sequence, read with `rosbags`.

`BagSequence` has the contract of `KittiOdometrySequence` (`name`, `dir`, `calib`, `times`, `poses`, `len`,
`scan(i)`, `image(i)`, `frame(i)`, `image_size`), so `dvlo odometry`, `inspect`, `train` and `convert-bag` read a
recording directly. On construction it checks everything a run needs before the first frame:

1. the topics: a `sensor_msgs/PointCloud2` LiDAR topic, a `sensor_msgs/Image` or `CompressedImage` image topic and
   its `sensor_msgs/CameraInfo` (by default the image topic's sibling `camera_info`, as in ROS);
2. every message's header, point layout and image encoding (one pass over the two streams, nothing kept but the
   stamps);
3. the LiDAR -> camera extrinsics: chained through `/tf_static` from the cloud's frame to the image's frame, or read
   from a file (`read_extrinsics`);
4. the pairing: each scan with the image nearest in header time, within `tolerance_s`; scans without one are
   skipped and counted (`pairing_summary`); streams that never come that close are refused.

A frame is a scan and its image; frame times are the scans' header stamps in seconds from the first paired scan.
The calibration is a one-camera `Calib.single_camera`: the image is the rectified one, P2 = [K' | 0] with K' the
left 3x3 of CameraInfo's P, and Tr = (rectified <- camera) · (camera <- LiDAR). A raw image whose CameraInfo has
distortion D (plumb_bob or rational_polynomial) is rectified onto P's grid (`ros_messages.Rectifier`); an image
topic named image_rect* is taken as rectified already, as image_proc publishes it.

Optional ground truth (`pose_topic`): nav_msgs/Odometry (the pose of its child frame) or geometry_msgs/PoseStamped
(taken as the pose of the LiDAR frame), interpolated at the scan times and carried to the camera through the tf
tree: the cam0 poses of poses/XX.txt, frame 0 = I.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from dvlo.data.calib import Calib
from dvlo.data.kitti import Frame
from dvlo.data.ros_messages import (
    CameraModel,
    Cloud,
    Rectifier,
    TransformTree,
    camera_model,
    check_image_message,
    cloud_layout,
    decode_any_image,
    decode_cloud,
    strip_frame,
    time_field_seconds,
)
from dvlo.errors import DvloInputError, FrameError
from dvlo.fileio import read_lines

POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


@dataclass(frozen=True)
class BagOptions:
    """Which topics of a bag make the sequence (`dvlo ... --lidar-topic ...`); saved in a training run's config."""

    lidar_topic: str | None = None  # sensor_msgs/PointCloud2; None: the bag's only PointCloud2 topic
    image_topic: str | None = None  # sensor_msgs/Image or CompressedImage; None: the bag's only image topic
    camera_info_topic: str | None = None  # None: the image topic's sibling camera_info (/cam/image_raw -> /cam/camera_info)
    extrinsics: str | None = None  # file with the LiDAR -> camera transform (4x4, or a KITTI 'Tr:' line); None: /tf_static
    tolerance_s: float = 0.05  # a scan pairs with the nearest image within this many seconds, else it is skipped
    pose_topic: str | None = None  # optional ground truth (nav_msgs/Odometry, geometry_msgs/PoseStamped)


def is_bag(path: str | Path) -> bool:
    """A ROS 1 .bag, a plain .mcap, a ROS 2 storage file (.db3), or a ROS 2 bag folder (holds metadata.yaml)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.is_file() and path.suffix in BAG_SUFFIXES


def open_sequence(data: str | Path, sequence: str | None, bag: BagOptions | None = None):
    """The sequence at `data`: a bag (`sequence` only names it, default '00'), a bag inside the folder `data`
    (`sequence` is its file or folder name), or a KITTI odometry root's sequence."""
    from dvlo.data.kitti import KittiOdometrySequence

    data = Path(data)
    if is_bag(data):
        return BagSequence(data, sequence or "00", bag or BagOptions())
    if sequence is not None and is_bag(data / sequence):
        return BagSequence(data / sequence, Path(sequence).stem, bag or BagOptions())
    if sequence is None:
        raise DvloInputError(data, "not a bag (.bag, .mcap, or a ROS 2 folder with metadata.yaml): a KITTI root "
                                   "needs --sequence")
    return KittiOdometrySequence(data, sequence)


def read_extrinsics(path: str | Path) -> np.ndarray:
    """The LiDAR -> camera transform from a text file: 16 numbers (4x4), 12 (3x4), or a KITTI calib 'Tr:' line."""
    path = Path(path)
    text = read_lines(path, "extrinsics")
    lines = [line.split(":", 1)[1] for line in text if line.strip().startswith("Tr:")]
    body = lines[0] if lines else " ".join(text)
    try:
        nums = np.array([float(v) for v in body.replace(",", " ").replace("[", " ").replace("]", " ").split()])
    except ValueError:
        raise DvloInputError(path, "extrinsics hold a value that is not a number (want 16 numbers of a 4x4, 12 of "
                                   "a 3x4, or a KITTI 'Tr:' line)") from None
    if nums.size not in (12, 16) or not np.isfinite(nums).all():
        raise DvloInputError(path, f"extrinsics need 12 or 16 finite numbers (a 3x4 or 4x4 LiDAR -> camera), "
                                   f"found {nums.size}")
    T = np.eye(4)
    T[:3] = nums.reshape(-1, 4)[:3]
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise DvloInputError(path, "extrinsics rotation is not a rotation (R·Rᵀ ≠ I)")
    return T


def sibling_camera_info(image_topic: str) -> str:
    """/camera/color/image_raw -> /camera/color/camera_info (ROS's camera namespace convention)."""
    head, _, _ = image_topic.rpartition("/")
    return f"{head}/camera_info"


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass
class _Stream:
    """One topic's messages in header-time order: the stamps, and where each message is in the bag."""

    topic: str
    msgtype: str
    stamps: np.ndarray  # [n] int64 header stamps, ns
    bag_times: np.ndarray  # [n] int64 bag (receive) times, ns: where to find the message again
    rank: np.ndarray  # [n] which of the messages with that bag time it is
    frame_id: str


class BagSequence:
    """One recording as an odometry sequence (see the module docstring). Frames decode lazily; the bag is reopened
    in each process that reads it (a DataLoader worker gets its own reader)."""

    missing_poses = "training needs ground-truth poses: a bag has them from --pose-topic (nav_msgs/Odometry or " \
                    "geometry_msgs/PoseStamped)"

    def __init__(self, path: str | Path, name: str = "00", options: BagOptions | None = None):
        from rosbags.highlevel import AnyReaderError

        self.path = Path(path)
        self.name = name
        self.dir = self.path  # where messages and notes point: the recording
        self.options = options or BagOptions()
        if not self.path.exists():
            raise DvloInputError(self.path, "bag not found")
        try:
            with self._reader() as reader:
                self._load(reader)
        except AnyReaderError as e:
            raise DvloInputError(self.path, f"unreadable bag ({' '.join(map(str, e.args)) or 'AnyReaderError'})") \
                from None
        self._open: tuple[int, object] | None = None  # (pid, open AnyReader)
        self._cloud: tuple[int, Cloud] | None = None  # the last decoded cloud: point_times after scan

    # ------------------------------------------------------------------------------------------- construction

    def _reader(self):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        # Bags without embedded definitions (old ROS 2 sqlite3) fall back on ROS 2 Humble's types.
        return AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    def _fail(self, problem: str) -> DvloInputError:
        return DvloInputError(self.path, problem)

    def _topic(self, topics: dict, wanted: str | None, types: tuple[str, ...], option: str) -> str:
        listing = "; ".join(f"{t} ({info.msgtype})" for t, info in sorted(topics.items())) or "none"
        if wanted is None:
            found = [t for t, info in topics.items() if info.msgtype in types]
            if len(found) == 1:
                return found[0]
            raise self._fail(f"{'no' if not found else 'more than one'} {' or '.join(types)} topic: pass {option} "
                             f"(the bag's topics: {listing})")
        if wanted not in topics:
            raise self._fail(f"no topic {wanted} ({option}); the bag's topics: {listing}")
        if topics[wanted].msgtype not in types:
            raise self._fail(f"topic {wanted} ({option}) is {topics[wanted].msgtype}, not {' or '.join(types)}")
        return wanted

    def _load(self, reader) -> None:
        opts = self.options
        topics = reader.topics
        lidar = self._topic(topics, opts.lidar_topic, (POINT_CLOUD,), "--lidar-topic")
        image = self._topic(topics, opts.image_topic, IMAGE_TYPES, "--image-topic")
        info_topic = opts.camera_info_topic or sibling_camera_info(image)
        if info_topic not in topics:
            infos = sorted(t for t, i in topics.items() if i.msgtype == CAMERA_INFO)
            raise self._fail(f"no camera info: topic {info_topic} is not in the bag (CameraInfo topics: "
                             f"{', '.join(infos) or 'none'}); pass --camera-info-topic")
        self._topic(topics, info_topic, (CAMERA_INFO,), "--camera-info-topic")
        self.camera: CameraModel = self._camera_info(reader, topics, info_topic)
        self.lidar = self._index(reader, topics, lidar)
        self.image_stream = self._index(reader, topics, image)
        self.rectifier = None
        rectified = image.rpartition("/")[2].startswith("image_rect")
        if self.camera.needs_rectification and not rectified:
            self.rectifier = Rectifier(self.camera)  # raw image: rectify with D (and R, P)
        T_cam_lidar = self._extrinsics(reader, topics)
        Kp = self.camera.P[:, :3]
        self.calib = Calib.single_camera(Kp, self.camera.rectified_from_camera() @ T_cam_lidar)
        self._pair()
        self.times = (self.lidar.stamps[self.scan_index] - self.lidar.stamps[self.scan_index[0]]) / 1e9  # [n] s
        self.poses = None if opts.pose_topic is None else self._poses(reader, topics, T_cam_lidar)
        self.poses_path = self.path  # where training looks for ground truth (the pose topic of this bag)
        self.scan_paths = [self.path] * len(self)  # where frame i comes from, for error messages
        self.image_paths = self.scan_paths

    def _camera_info(self, reader, topics: dict, topic: str) -> CameraModel:
        for conn, _, raw in reader.messages(connections=topics[topic].connections):
            try:
                return camera_model(reader.deserialize(raw, conn.msgtype))
            except ValueError as e:
                raise self._fail(f"{topic}: {e}") from None
        raise self._fail(f"no camera info: topic {topic} holds no message")

    def _index(self, reader, topics: dict, topic: str) -> _Stream:
        """One pass over a topic: header stamps, where each message is, and a check of each message's layout."""
        msgtype = topics[topic].msgtype
        stamps, bag_times, ranks, frame_id = [], [], [], None
        last_time, rank = None, 0
        for conn, bag_time, raw in reader.messages(connections=topics[topic].connections):
            msg = reader.deserialize(raw, conn.msgtype)
            rank = rank + 1 if bag_time == last_time else 0
            last_time = bag_time
            k = len(stamps)
            try:
                if msgtype == POINT_CLOUD:
                    cloud_layout(msg)  # an unknown point layout is refused here, before any frame is read
                else:
                    check_image_message(msg, msgtype)
            except ValueError as e:
                raise self._fail(f"{topic} message {k}: {e}") from None
            stamps.append(_stamp_ns(msg))
            bag_times.append(bag_time)
            ranks.append(rank)
            frame_id = frame_id if frame_id is not None else strip_frame(msg.header.frame_id)
        if not stamps:
            raise self._fail(f"topic {topic} holds no message")
        order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
        return _Stream(topic, msgtype, np.asarray(stamps, dtype=np.int64)[order],
                       np.asarray(bag_times, dtype=np.int64)[order], np.asarray(ranks)[order], frame_id)

    def _tf_tree(self, reader, topics: dict) -> TransformTree:
        tree = TransformTree()
        for topic, info in topics.items():
            if info.msgtype == TF_MESSAGE and topic.lstrip("/") == "tf_static":
                for conn, _, raw in reader.messages(connections=info.connections):
                    tree.add_message(reader.deserialize(raw, conn.msgtype))
        return tree

    def _extrinsics(self, reader, topics: dict) -> np.ndarray:
        """T_camera_lidar [4, 4]: from --extrinsics, else chained through /tf_static."""
        if self.options.extrinsics is not None:
            return read_extrinsics(self.options.extrinsics)
        self.tf = self._tf_tree(reader, topics)
        src, dst = self.lidar.frame_id, self.image_stream.frame_id
        T = self.tf.lookup(dst, src)
        if T is None:
            frames = ", ".join(self.tf.frames) or "none: the bag has no /tf_static"
            raise self._fail(f"no transform between the LiDAR frame {src!r} and the camera frame {dst!r} in "
                             f"/tf_static (frames: {frames}); pass --extrinsics FILE")
        return T

    def _pair(self) -> None:
        """Each scan with the image nearest in time, within the tolerance."""
        scans, images = self.lidar.stamps, self.image_stream.stamps
        j = np.clip(np.searchsorted(images, scans), 1, len(images) - 1) if len(images) > 1 else np.zeros_like(scans)
        prev = np.maximum(j - 1, 0)
        nearest = np.where(np.abs(images[prev] - scans) <= np.abs(images[j] - scans), prev, j)  # [n_scans]
        gap = np.abs(images[nearest] - scans)
        keep = gap <= round(self.options.tolerance_s * 1e9)
        if not keep.any():
            span = lambda s: f"{(s[0] - scans[0]) / 1e9:.3f}..{(s[-1] - scans[0]) / 1e9:.3f} s"  # noqa: E731
            raise self._fail(f"the streams never overlap in time: {self.lidar.topic} spans {span(scans)} and "
                             f"{self.image_stream.topic} {span(images)} (from the first scan); the nearest pair is "
                             f"{gap.min() / 1e9:.3f} s apart, more than the tolerance {self.options.tolerance_s} s")
        self.scan_index = np.flatnonzero(keep)  # [n] which scans are frames
        self.image_index = nearest[keep]  # [n] their images
        self.unpaired = int((~keep).sum())

    def _poses(self, reader, topics: dict, T_cam_lidar: np.ndarray) -> np.ndarray:
        from dvlo.data.ros_messages import transform_matrix
        from scipy.spatial.transform import Rotation, Slerp

        topic = self._topic(topics, self.options.pose_topic, POSE_TYPES, "--pose-topic")
        stamps, poses, body = [], [], None
        for conn, _, raw in reader.messages(connections=topics[topic].connections):
            msg = reader.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose  # Odometry / WithCovariance / Stamped
            body = body or (strip_frame(msg.child_frame_id) if hasattr(msg, "child_frame_id") else self.lidar.frame_id)
            T = transform_matrix(_PoseAsTransform(pose))
            stamps.append(_stamp_ns(msg))
            poses.append(T)
        order = np.argsort(stamps)
        stamps, poses = np.asarray(stamps, dtype=np.int64)[order], np.stack(poses)[order]
        t = self.lidar.stamps[self.scan_index]
        if len(stamps) < 2 or t[0] < stamps[0] or t[-1] > stamps[-1]:
            raise self._fail(f"ground truth {topic} does not cover the paired scans' times")
        if body == self.lidar.frame_id:
            T_body_cam = np.linalg.inv(T_cam_lidar)
        else:
            if not hasattr(self, "tf"):  # the extrinsics came from a file
                self.tf = self._tf_tree(reader, topics)
            T_cam_body = self.tf.lookup(self.image_stream.frame_id, body)
            if T_cam_body is None:
                raise self._fail(f"no transform from the pose frame {body!r} to the camera frame in /tf_static")
            T_body_cam = np.linalg.inv(T_cam_body)
        rel = (stamps - stamps[0]) / 1e9
        tq = (t - stamps[0]) / 1e9
        R = Slerp(rel, Rotation.from_matrix(poses[:, :3, :3]))(tq).as_matrix()  # [n, 3, 3]
        W = np.tile(np.eye(4), (len(t), 1, 1))
        W[:, :3, :3] = R
        W[:, :3, 3] = np.stack([np.interp(tq, rel, poses[:, k, 3]) for k in range(3)], axis=-1)
        T_w_cam = W @ T_body_cam  # [n, 4, 4]
        # Into the rectified camera frame of the calibration, relative to frame 0: cam0 poses of poses/XX.txt.
        T_rect_cam = self.camera.rectified_from_camera()
        T_w_rect = T_w_cam @ np.linalg.inv(T_rect_cam)
        out = np.linalg.inv(T_w_rect[0]) @ T_w_rect
        out[0] = np.eye(4)
        return out

    # ----------------------------------------------------------------------------------------------- frames

    def pairing_summary(self) -> str | None:
        """One line on the scans left out, None when every scan has an image."""
        if not self.unpaired:
            return None
        total = len(self.lidar.stamps)
        return (f"{self.unpaired} of {total} scans of {self.lidar.topic} have no image on {self.image_stream.topic} "
                f"within {1000 * self.options.tolerance_s:g} ms: skipped")

    def __len__(self) -> int:
        return len(self.scan_index)

    def _live_reader(self):
        if self._open is None or self._open[0] != os.getpid():  # a forked worker opens its own
            reader = self._reader()
            reader.open()
            self._open = (os.getpid(), reader)
        return self._open[1]

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"], state["_cloud"] = None, None
        return state

    def _message(self, stream: _Stream, k: int, frame: int):
        reader = self._live_reader()
        conns = [c for c in reader.connections if c.topic == stream.topic]
        t, rank = int(stream.bag_times[k]), int(stream.rank[k])
        try:
            for m, (conn, _, raw) in enumerate(reader.messages(connections=conns, start=t, stop=t + 1)):
                if m == rank:
                    return reader.deserialize(raw, conn.msgtype)
        except Exception as e:  # a corrupt chunk or message: rosbags, its decompressors and struct raise many types
            raise FrameError(self.path, frame, f"{stream.topic}: unreadable message at bag time {t} ns "
                                               f"({type(e).__name__})") from None
        raise FrameError(self.path, frame, f"{stream.topic} message at bag time {t} ns is gone")

    def cloud(self, i: int) -> Cloud:
        if self._cloud is not None and self._cloud[0] == i:
            return self._cloud[1]
        msg = self._message(self.lidar, int(self.scan_index[i]), i)
        try:
            cloud = decode_cloud(msg)
        except ValueError as e:
            raise FrameError(self.path, i, f"{self.lidar.topic}: {e}") from None
        if len(cloud.points) == 0:
            raise FrameError(self.path, i, f"{self.lidar.topic}: empty scan (0 finite points)")
        self._cloud = (i, cloud)
        return cloud

    def scan(self, i: int) -> np.ndarray:
        """[N, 4] float32 x, y, z, intensity (0 where the cloud has none) of frame i, as recorded."""
        return self.cloud(i).points

    def point_times(self, i: int) -> np.ndarray | None:
        """[N] seconds of each point of scan i from the cloud's time field, relative to the earliest point; None
        when the cloud has no time field (then the de-skewing takes them from the azimuth)."""
        cloud = self.cloud(i)
        return None if cloud.times is None else time_field_seconds(cloud.times)

    def image(self, i: int) -> np.ndarray:
        """[H, W, 3] uint8 rectified RGB image paired with scan i."""
        msg = self._message(self.image_stream, int(self.image_index[i]), i)
        try:
            image = decode_any_image(msg, self.image_stream.msgtype)
        except ValueError as e:
            raise FrameError(self.path, i, f"{self.image_stream.topic}: {e}") from None
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise FrameError(self.path, i, f"{self.image_stream.topic}: image is {image.shape[0]}x{image.shape[1]}, "
                                           f"the camera info says {self.camera.height}x{self.camera.width}")
        return image if self.rectifier is None else self.rectifier(image)

    @cached_property
    def image_size(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    def frame(self, i: int) -> Frame:
        pose = None if self.poses is None else self.poses[i]
        return Frame(i, self.scan(i), self.image(i), float(self.times[i]), pose)

    def __getitem__(self, i: int) -> Frame:
        return self.frame(i)


@dataclass
class _PoseAsTransform:
    """geometry_msgs/Pose read as a Transform (position -> translation, orientation -> rotation)."""

    pose: object

    @property
    def translation(self):
        return self.pose.position

    @property
    def rotation(self):
        return self.pose.orientation
