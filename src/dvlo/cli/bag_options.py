"""The options that read a ROS bag, in one place for every command that takes `--data` (odometry, inspect, train,
convert-bag): `@with_bag_options` adds them to a command and hands it one `bag: BagOptions`."""

from __future__ import annotations

import functools
import inspect
from pathlib import Path

import typer

from dvlo.data.bag import BagOptions

_OPTIONS = {  # parameter name -> (annotation, typer option)
    "lidar_topic": (str | None, typer.Option(
        None, "--lidar-topic", help="Bag: the sensor_msgs/PointCloud2 topic, e.g. /velodyne_points (default: the "
        "bag's only one).")),
    "image_topic": (str | None, typer.Option(
        None, "--image-topic", help="Bag: the sensor_msgs/Image or CompressedImage topic, e.g. "
        "/camera/color/image_raw (default: the bag's only one).")),
    "camera_info_topic": (str | None, typer.Option(
        None, "--camera-info-topic", help="Bag: the sensor_msgs/CameraInfo topic (default: the image topic's "
        "sibling camera_info, e.g. /camera/color/camera_info).")),
    "extrinsics": (Path | None, typer.Option(
        None, "--extrinsics", help="Bag: a file with the LiDAR -> camera transform (16 numbers of a 4x4, or a KITTI "
        "'Tr:' line) instead of /tf_static.")),
    "pair_tolerance_ms": (float, typer.Option(
        50.0, "--pair-tolerance-ms", min=0.0, help="Bag: a scan pairs with the nearest image within this many ms; "
        "scans without one are skipped.")),
    "pose_topic": (str | None, typer.Option(
        None, "--pose-topic", help="Bag: ground truth, a nav_msgs/Odometry or geometry_msgs/PoseStamped topic "
        "(needed to train or evaluate on a bag).")),
}


def bag_options_from(values: dict) -> BagOptions:
    return BagOptions(
        lidar_topic=values["lidar_topic"], image_topic=values["image_topic"],
        camera_info_topic=values["camera_info_topic"],
        extrinsics=None if values["extrinsics"] is None else str(values["extrinsics"]),
        tolerance_s=values["pair_tolerance_ms"] / 1000.0, pose_topic=values["pose_topic"])


def with_bag_options(command):
    """Add the bag options to a typer command that takes a `bag: BagOptions` parameter (which they replace)."""
    sig = inspect.signature(command)
    params = [p for p in sig.parameters.values() if p.name != "bag"]
    params += [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)
               for name, (annotation, option) in _OPTIONS.items()]

    @functools.wraps(command)
    def wrapper(**kwargs):
        values = {name: kwargs.pop(name) for name in _OPTIONS}
        return command(bag=bag_options_from(values), **kwargs)

    wrapper.__signature__ = sig.replace(parameters=params)
    # typer reads the annotations as type hints: the command's own (strings under `from __future__ import
    # annotations`, resolved in its module) and the bag options' (types already).
    wrapper.__annotations__ = {k: v for k, v in command.__annotations__.items() if k != "bag"}
    wrapper.__annotations__.update({name: annotation for name, (annotation, _) in _OPTIONS.items()})
    del wrapper.__wrapped__  # typer must see the new signature, not the command's
    return wrapper


def open_data(data: Path, sequence: str | None, bag: BagOptions):
    """The sequence at --data (a KITTI root's sequence or a bag, `dvlo.data.bag.open_sequence`); a bag's skipped
    scans are reported in one line on stderr."""
    from dvlo.data.bag import open_sequence

    seq = open_sequence(data, sequence, bag)
    summary = getattr(seq, "pairing_summary", lambda: None)()
    if summary is not None:
        typer.echo(f"note: {seq.path}: {summary}", err=True)
    return seq
