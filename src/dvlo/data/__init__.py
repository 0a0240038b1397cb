"""Datasets. Every odometry loader yields `Frame`s (dvlo.data.kitti.Frame) and exposes a `Calib`."""

from dvlo.data.calib import Calib, read_calib, write_calib
from dvlo.data.kitti import Frame, KittiOdometrySequence, KittiOdometryWriter, list_sequences

__all__ = ["Calib", "Frame", "KittiOdometrySequence", "KittiOdometryWriter", "list_sequences", "read_calib", "write_calib"]
