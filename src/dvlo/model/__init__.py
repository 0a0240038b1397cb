"""The DVLO network (spec architecture.md): one module per box of the paper's figure, wired in `dvlo.py`."""

from dvlo.model.config import PRESETS, DVLOConfig
from dvlo.model.dvlo import DVLO, PoseOutput
from dvlo.model.inputs import FrameBatch, batch_frames

__all__ = ["DVLO", "DVLOConfig", "FrameBatch", "PRESETS", "PoseOutput", "batch_frames"]
