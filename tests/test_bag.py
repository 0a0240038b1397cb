"""ROS bags in (dvlo.data.bag, `dvlo convert-bag`, `--data BAG`): bags written here with rosbags' own writers
(ROS 1, ROS 2 sqlite3, ROS 2 mcap) from the real KITTI frames of drive 0013 and from simulated frames, read back.

What a bag reader must keep: the points and images bit for bit, the calibration (a point projects to the same
pixel within 1e-3 px), the times; what it must refuse, with one line and exit 2 and nothing written: a missing
topic, an unknown encoding or point layout, no camera info, no transform, streams that never overlap.
"""

from __future__ import annotations

import numpy as np
import pytest
from bags import KINDS, BagSpec, write_frames_bag
from conftest import RAW_DATE, RAW_DRIVE, assert_clean_error

from dvlo.data.bag import BagOptions, BagSequence, open_sequence, read_extrinsics
from dvlo.data.kitti import KittiOdometrySequence
from dvlo.data.kitti_raw import KittiRawDrive
from dvlo.data.ros_messages import CameraModel, Rectifier, TransformTree, distort, time_field_seconds
from dvlo.errors import DvloInputError, FrameError

N = 4  # frames per bag: enough for times and pairing, quick to write

# One bag of each storage, each with another point layout, image encoding and tf shape.
VARIANTS = {
    "ros1": BagSpec(layout="f32", encoding="rgb8", tf="chain"),
    "sqlite3": BagSpec(layout="f64", encoding="bgr8", tf="tree"),
    "mcap": BagSpec(layout="xyz", encoding="png", tf="tree"),
}


@pytest.fixture(scope="module")
def raw(real_data) -> KittiRawDrive:
    return KittiRawDrive(RAW_DATE, RAW_DRIVE)


@pytest.fixture(scope="module")
def real_bags(raw, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("bags")
    return {kind: write_frames_bag(root / kind, kind, raw, N, VARIANTS[kind]) for kind in KINDS}


def _projection(calib, xyz: np.ndarray) -> np.ndarray:
    X = np.c_[xyz, np.ones(len(xyz))].T  # [4, N]
    x = calib.P2 @ calib.Tr @ X  # [3, N]
    return x[:2] / x[2]


def _assert_same_frames(seq, source, n: int, intensity: bool) -> None:
    assert len(seq) == n
    for i in range(n):
        scan, ref = seq.scan(i), source.scan(i)
        assert scan.dtype == np.float32 and scan.shape == ref.shape
        np.testing.assert_array_equal(scan[:, :3], ref[:, :3])
        np.testing.assert_array_equal(scan[:, 3], ref[:, 3] if intensity else 0.0)
        np.testing.assert_array_equal(seq.image(i), source.image(i))
    np.testing.assert_allclose(seq.times, np.asarray(source.times[:n]) - source.times[0], atol=1e-9, rtol=0)


def _assert_same_projection(calib, source_calib, xyz: np.ndarray, hw) -> None:
    ref = _projection(source_calib, xyz)
    depth = (source_calib.P2 @ source_calib.Tr @ np.c_[xyz, np.ones(len(xyz))].T)[2]
    inside = (depth > 0.5) & (ref[0] >= 0) & (ref[0] < hw[1]) & (ref[1] >= 0) & (ref[1] < hw[0])
    assert inside.sum() > 1000
    err = np.abs(_projection(calib, xyz[inside]) - ref[:, inside]).max()
    assert err < 1e-3, err


# ------------------------------------------------------------------------------------------- reading a bag


@pytest.mark.parametrize("kind", KINDS)
def test_real_frames_round_trip_through_each_storage(real_bags, raw, kind):
    seq = BagSequence(real_bags[kind], "13", BagOptions())  # the topics are the bag's only ones: found alone
    _assert_same_frames(seq, raw, N, intensity=VARIANTS[kind].layout != "xyz")
    _assert_same_projection(seq.calib, raw.calib, raw.scan(0)[:, :3].astype(np.float64), seq.image_size)
    assert seq.image_size == raw.image(0).shape[:2] and seq.poses is None
    assert seq.rectifier is None  # KITTI's image_02 is rectified: D = 0, P = K
    # The scan 0.5 s after the last has no image: skipped, and said in one line.
    assert seq.pairing_summary() == ("1 of 5 scans of /velodyne_points have no image on /camera/color/image_raw "
                                     "within 50 ms: skipped")


def test_time_field_is_read_in_seconds(real_bags):
    seq = BagSequence(real_bags["sqlite3"], "13", BagOptions())  # the f64 layout carries a time field
    t = seq.point_times(0)
    scan = seq.scan(0)
    expected = -np.arctan2(scan[:, 1], scan[:, 0]) / (2 * np.pi) * 0.1  # as written, minus its minimum
    np.testing.assert_allclose(t - t.min(), expected - expected.min(), atol=1e-6)
    assert BagSequence(real_bags["ros1"], "13", BagOptions()).point_times(0) is None
    ns = time_field_seconds(np.array([0, 50_000_000, 100_000_000], dtype=np.uint32))  # ouster: ns
    np.testing.assert_allclose(ns, [0, 0.05, 0.1])


def test_simulated_frames_round_trip(tmp_path, run_cli):
    r = run_cli("simulate", "--out", tmp_path / "sim", "--sequences", "00", "--frames", "2", "--seed", "3")
    assert r.code == 0, r.err
    sim = KittiOdometrySequence(tmp_path / "sim", "00")
    bag = write_frames_bag(tmp_path / "sim.mcap.d", "mcap", sim, 2, BagSpec(encoding="rgba8", extra_scan=False))
    seq = BagSequence(bag, "00", BagOptions(lidar_topic="/velodyne_points", image_topic="/camera/color/image_raw"))
    _assert_same_frames(seq, sim, 2, intensity=True)
    _assert_same_projection(seq.calib, sim.calib, sim.scan(0)[:, :3].astype(np.float64), seq.image_size)
    assert seq.pairing_summary() is None


def test_ground_truth_from_an_odometry_topic(tmp_path, raw):
    poses = raw.poses_for(0, N)
    bag = write_frames_bag(tmp_path / "gt", "sqlite3", raw, N, BagSpec(poses=poses))
    seq = BagSequence(bag, "13", BagOptions(pose_topic="/ground_truth"))
    # The bag's cam0 is the rectified image_02 camera (P2 = [K | 0]), 6 cm beside KITTI's cam0: the poses differ by
    # that offset, the LiDAR motions they give through each calibration must not.
    np.testing.assert_allclose(seq.calib.cam_to_lidar(seq.poses), raw.calib.cam_to_lidar(poses), atol=1e-6)
    np.testing.assert_array_equal(seq.poses[0], np.eye(4))


def test_rectifies_a_distorted_image(tmp_path, raw):
    """A raw image made by distorting the rectified one with D is brought back onto the rectified grid."""
    rect = raw.image(0)
    h, w = rect.shape[:2]
    K = raw.calib.P2[:, :3]
    D = np.array([-0.28, 0.07, 0.0004, -0.0006, 0.0])
    model = CameraModel(h, w, K, np.r_[D, 0, 0, 0], np.eye(3), np.c_[K, np.zeros(3)], "plumb_bob")
    raw_img = _distorted(rect, model)
    bag = write_frames_bag(tmp_path / "dist", "ros1", raw, 1, BagSpec(D=D, raw_images=[raw_img], extra_scan=False))
    seq = BagSequence(bag, "13", BagOptions())
    assert seq.rectifier is not None
    back = seq.image(0).astype(float)
    inner = (slice(40, h - 40), slice(120, w - 120))  # the border of the rectified grid has no raw pixels
    err = np.abs(back[inner] - rect[inner].astype(float)).mean()
    assert err < 4.0, err  # two bilinear resamplings of a sharp real image
    assert np.abs(raw_img[inner].astype(float) - rect[inner].astype(float)).mean() > 3 * err  # the distortion shows


def _distorted(rect: np.ndarray, model: CameraModel) -> np.ndarray:
    """What a camera with distortion D would have recorded: for each raw pixel, undistort (fixed-point iteration)
    and sample the rectified image there."""
    from dvlo.data.ros_messages import bilinear

    v, u = np.mgrid[0 : model.height, 0 : model.width].astype(float)
    K = model.K
    xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(20):
        ex, ey = distort(model, x, y)
        x, y = x + (xd - ex), y + (yd - ey)
    return bilinear(rect, K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2])


def test_rectifier_inverts_the_distortion_exactly():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    model = CameraModel(480, 640, K, np.array([-0.3, 0.1, 0.001, -0.002, 0.01, 0, 0, 0]), np.eye(3),
                        np.c_[K, np.zeros(3)], "plumb_bob")
    r = Rectifier(model)
    # A rectified pixel's raw pixel, undistorted again by iteration, is the rectified pixel.
    u, v = r.map_u[100, 200], r.map_v[100, 200]
    xd, yd = (u - 320) / 500, (v - 240) / 500
    x, y = xd, yd
    for _ in range(50):
        ex, ey = distort(model, x, y)
        x, y = x + (xd - ex), y + (yd - ey)
    np.testing.assert_allclose([500 * x + 320, 500 * y + 240], [200, 100], atol=1e-6)


def test_tf_tree_chains_through_a_common_ancestor():
    rng = np.random.default_rng(0)

    def rigid():
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        return T

    T_b_v, T_b_m, T_m_c = rigid(), rigid(), rigid()
    tree = TransformTree()
    tree.add("base_link", "velodyne", T_b_v)
    tree.add("/base_link", "mount", T_b_m)  # ROS 1's leading '/' names the same frame
    tree.add("mount", "camera_optical", T_m_c)
    tree.add("odom", "elsewhere", rigid())
    T_c_v = np.linalg.inv(T_b_m @ T_m_c) @ T_b_v
    np.testing.assert_allclose(tree.lookup("camera_optical", "velodyne"), T_c_v, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("velodyne", "camera_optical"), np.linalg.inv(T_c_v), atol=1e-12)
    assert tree.lookup("camera_optical", "elsewhere") is None


def test_extrinsics_file(tmp_path, real_bags, raw):
    Tr = raw.calib.Tr
    four = tmp_path / "T.txt"
    four.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in Tr) + "\n")
    kitti = tmp_path / "calib.txt"
    kitti.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: " + " ".join(f"{v:.17g}" for v in Tr[:3].ravel()) + "\n")
    for path in (four, kitti):
        np.testing.assert_array_equal(read_extrinsics(path), Tr)
    seq = BagSequence(real_bags["mcap"], "13", BagOptions(extrinsics=str(kitti)))
    np.testing.assert_allclose(seq.calib.Tr[:3, :3], Tr[:3, :3])  # P_rect_02's baseline goes into Tr's translation
    _assert_same_projection(seq.calib, raw.calib, raw.scan(0)[:, :3].astype(np.float64), seq.image_size)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DvloInputError, match="12 or 16"):
        read_extrinsics(bad)


def test_open_sequence_picks_folder_or_bag(real_bags, tmp_path, raw):
    assert isinstance(open_sequence(real_bags["ros1"], None), BagSequence)
    seq = open_sequence(real_bags["sqlite3"].parent, real_bags["sqlite3"].name)  # a ROS 2 folder inside --data
    assert isinstance(seq, BagSequence) and seq.name == "sqlite3"
    with pytest.raises(DvloInputError, match="needs --sequence"):
        open_sequence(tmp_path, None)


def test_a_bad_frame_says_which(tmp_path, raw):
    broken = lambda m, t, frame: m.T["sensor_msgs/msg/CompressedImage"](  # noqa: E731
        header=m.header(t, frame), format="png", data=np.frombuffer(b"\x89PNG\r\n\x1a\nbroken", dtype=np.uint8))
    bag = write_frames_bag(tmp_path / "b", "mcap", raw, 3, BagSpec(encoding="png", overrides={2: broken}))
    seq = BagSequence(bag, "13", BagOptions())
    seq.image(1)
    with pytest.raises(FrameError, match="frame 2: /camera/color/image_raw: compressed image does not decode"):
        seq.image(2)


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_a_truncated_bag_fails_as_bad_input_only(tmp_path, raw, kind):
    """A recording cut short (the recorder killed): whatever rosbags then raises, the reader says which file (and
    frame), as bad input; it never lets another error type out."""
    bag = write_frames_bag(tmp_path / "b", kind, raw, 3, BagSpec())
    path = bag if bag.is_file() else next(bag.glob("*.mcap"))
    path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    try:
        seq = BagSequence(bag, "13", BagOptions())
        for i in range(len(seq)):
            seq.scan(i), seq.image(i)
    except DvloInputError as e:
        assert e.path == bag
    else:
        pytest.fail("a corrupt bag read without an error")


def test_a_read_error_mid_run_names_the_frame(real_bags, monkeypatch):
    """A chunk that fails to read after the bag was indexed (a disk error, a bad block): a FrameError, not a crash."""
    import struct

    seq = BagSequence(real_bags["mcap"], "13", BagOptions())
    reader = seq._live_reader()

    def broken(*args, **kwargs):
        raise struct.error("unpack requires a buffer of 8 bytes")
        yield

    monkeypatch.setattr(reader, "messages", broken)
    with pytest.raises(FrameError, match="frame 1: /velodyne_points: unreadable message .* \\(error\\)"):
        seq.scan(1)


# --------------------------------------------------------------------------------------------- the commands


def test_convert_bag_writes_the_odometry_layout(real_bags, raw, tmp_path, run_cli):
    out = tmp_path / "odom"
    r = run_cli("convert-bag", real_bags["ros1"], out, "--sequence", "13", "--lidar-topic", "/velodyne_points",
                "--image-topic", "/camera/color/image_raw")
    assert r.code == 0, r.err
    assert f"wrote {N} frames" in r.out
    assert "1 of 5 scans" in r.err and len(r.err.strip().splitlines()) == 1  # the skipped scan, one line
    seq = KittiOdometrySequence(out, "13")
    _assert_same_frames(seq, raw, N, intensity=True)
    _assert_same_projection(seq.calib, raw.calib, raw.scan(0)[:, :3].astype(np.float64), seq.image_size)
    assert not list(tmp_path.glob(".odom.*"))  # no temporary folder left behind


def test_odometry_on_the_bag_equals_on_its_conversion(real_bags, tmp_path, run_cli):
    bag = real_bags["mcap"]
    r = run_cli("convert-bag", bag, tmp_path / "odom", "--sequence", "00")
    assert r.code == 0, r.err
    runs = {"bag": ("--data", bag), "folder": ("--data", tmp_path / "odom", "--sequence", "00")}
    poses = {}
    for name, data in runs.items():
        r = run_cli("odometry", *data, "--out", tmp_path / name, "--frames", "3", "--finest-level", "1")
        assert r.code == 0, r.err
        poses[name] = np.loadtxt(tmp_path / name / "00.txt")
    assert poses["bag"].shape == (3, 12)
    # The same network inputs; calib.txt prints Tr to 13 digits, so the frame conversions may differ at 1e-14.
    np.testing.assert_allclose(poses["bag"], poses["folder"], atol=1e-9, rtol=0)
    assert np.abs(poses["bag"][-1, [3, 7, 11]]).max() > 0.1  # it moved: not two identity trajectories


def test_odometry_deskews_a_bag_with_its_time_field(real_bags, tmp_path, run_cli):
    poses = {}
    for name, extra in (("plain", ()), ("deskew", ("--deskew",))):
        r = run_cli("odometry", "--data", real_bags["sqlite3"], "--out", tmp_path / name, "--method", "kiss-icp",
                    *extra)
        assert r.code == 0, r.err
        poses[name] = np.loadtxt(tmp_path / name / "00.txt")
    # No motion is known before frame 2: frames 0 and 1 as recorded (KISS-ICP's threads may differ at 1e-14).
    np.testing.assert_allclose(poses["plain"][:2], poses["deskew"][:2], atol=1e-9, rtol=0)
    assert np.abs(poses["plain"][2:] - poses["deskew"][2:]).max() > 1e-4  # then the sweeps are moved


def test_inspect_reads_a_bag(real_bags, run_cli):
    r = run_cli("inspect", "--data", real_bags["sqlite3"], "--sequence", "13")
    assert r.code == 0, r.err
    assert f"frames           {N}" in r.out and "375x1242" in r.out


# ------------------------------------------------------------------------------------------------ bad bags


def _convert_fails(run_cli, tmp_path, bag, *fragments, extra=()):
    out = tmp_path / "out"
    r = run_cli("convert-bag", bag, out, *extra)
    assert_clean_error(r, str(bag), *fragments)
    assert not out.exists() and not list(tmp_path.glob(".out.*"))  # nothing half-written


def test_missing_topic_lists_the_bags_topics(real_bags, tmp_path, run_cli):
    _convert_fails(run_cli, tmp_path, real_bags["ros1"], "no topic /points (--lidar-topic)",
                   "/velodyne_points (sensor_msgs/msg/PointCloud2)", "/camera/color/image_raw (sensor_msgs/msg/Image)",
                   extra=("--lidar-topic", "/points"))


def test_unknown_image_encoding(raw, tmp_path, run_cli):
    bag = write_frames_bag(tmp_path / "b", "sqlite3", raw, 2, BagSpec(encoding="yuv422"))
    _convert_fails(run_cli, tmp_path, bag, "image encoding 'yuv422' is not one of")


def test_unknown_point_layout(raw, tmp_path, run_cli):
    bag = write_frames_bag(tmp_path / "b", "mcap", raw, 2, BagSpec(layout="z16"))
    _convert_fails(run_cli, tmp_path, bag, "/velodyne_points message 0: point field z is i2, not float32 or float64")


def test_no_camera_info(raw, tmp_path, run_cli):
    bag = write_frames_bag(tmp_path / "b", "ros1", raw, 2, BagSpec(with_info=False))
    _convert_fails(run_cli, tmp_path, bag, "no camera info: topic /camera/color/camera_info is not in the bag")


def test_no_transform_between_the_frames(raw, tmp_path, run_cli):
    bag = write_frames_bag(tmp_path / "b", "sqlite3", raw, 2, BagSpec(tf="none"))
    _convert_fails(run_cli, tmp_path, bag, "no transform between the LiDAR frame 'velodyne' and the camera frame "
                   "'camera_color_optical_frame'", "--extrinsics")


def test_streams_that_never_overlap(raw, tmp_path, run_cli):
    bag = write_frames_bag(tmp_path / "b", "mcap", raw, 2, BagSpec(image_offset_ns=10_000_000_000))
    _convert_fails(run_cli, tmp_path, bag, "the streams never overlap in time", "tolerance 0.05 s")


def test_a_bad_frame_leaves_nothing_written(raw, tmp_path, run_cli):
    broken = lambda m, t, frame: m.T["sensor_msgs/msg/CompressedImage"](  # noqa: E731
        header=m.header(t, frame), format="jpeg", data=np.frombuffer(b"\xff\xd8 not a jpeg", dtype=np.uint8))
    spec = BagSpec(encoding="png", overrides={2: broken}, extra_scan=False)
    bag = write_frames_bag(tmp_path / "b", "ros1", raw, 3, spec)
    _convert_fails(run_cli, tmp_path, bag, "frame 2: /camera/color/image_raw: compressed image does not decode")


def test_not_a_bag(tmp_path, run_cli):
    (tmp_path / "x.bag").write_bytes(b"not a bag at all")
    _convert_fails(run_cli, tmp_path, tmp_path / "x.bag", "unreadable bag")


def test_train_on_a_folder_of_bags(raw, tmp_path, run_cli, one_thread):
    folder = tmp_path / "recordings"
    folder.mkdir()
    poses = raw.poses_for(0, N)
    write_frames_bag(folder / "drive-1", "ros1", raw, N, BagSpec(poses=poses))
    write_frames_bag(folder / "drive-2", "mcap", raw, N, BagSpec(poses=poses))
    args = ("train", "--data", folder, "--train", "drive-1.bag", "--val", "drive-2", "--config", "small",
            "--batch-size", "2", "--workers", "0", "--epochs", "1", "--max-steps", "1")
    assert_clean_error(run_cli(*args, "--out", tmp_path / "no-gt"), "training needs ground-truth poses",
                       "--pose-topic")
    r = run_cli(*args, "--out", tmp_path / "run", "--pose-topic", "/ground_truth")
    assert r.code == 0, r.err
    assert (tmp_path / "run" / "last.pt").is_file()
    saved = (tmp_path / "run" / "config.json").read_text()
    assert '"pose_topic": "/ground_truth"' in saved  # a resumed run reads its bags the same way
    assert_clean_error(run_cli("train", "--data", folder / "drive-1.bag", "--train", "00", "--val", "01",
                               "--out", tmp_path / "one"), "a bag is one sequence")
