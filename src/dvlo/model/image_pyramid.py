"""Image branch: a small four-level convolutional pyramid (spec §3).

Each level is one block:

    conv3x3(stride s) + BN + ReLU, then conv3x3(stride 3 if s == 2 else 2s) + BN + ReLU

The public code's block (and the spec's) stops after the second conv, so its features are signed; ours ends in
BN + ReLU, so every image feature is ≥ 0. `DVLOConfig.image_block_second = "conv"` gives the public code's form.

With s = (2, 1, 1, 1) the per-level strides are 2·3 = 6, then 1·2 = 2 three times, so a 384×1296 input gives

    l0: 64×216 (/6), l1: 32×108 (/12), l2: 16×54 (/24), l3: 8×27 (/48)

which fold evenly into the Local Fuser's 8×8 / 4×4 / 2×2 / 1×1 regions (8×27 feature pixels per region, spec §4).
Every conv uses padding 1, so any input size works: each conv maps n -> floor((n - 1) / stride) + 1, e.g.
376×1241 gives 63×207, 32×104, 16×52, 8×26 (the Local Fuser pads to the fold itself).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# The first-conv stride of each block (spec §3). With s = 2 the second conv has stride 3 (total 6), with s = 1 it
# has stride 2s = 2: these are the strides that turn 384×1296 into 64×216, 32×108, 16×54, 8×27.
DEFAULT_STRIDES = (2, 1, 1, 1)


class ConvBNReLU(nn.Sequential):
    """conv3x3 + BN + ReLU. In eval the BN is folded into the conv (W' = γ/σ · W, b' = β − γμ/σ), which also lets
    oneDNN run conv, bias and ReLU as one kernel: with channels-last input (see `ImagePyramid.forward`) the paper-size
    image branch went from 25.0 to 17.9 ms on one CPU thread (alternated calls, docs/performance-log.md). A
    Sequential, so the checkpoint keys stay `conv1.0.weight`, `conv1.1.running_mean`, ...
    """

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        # bias=False: BatchNorm's shift makes a conv bias redundant.
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor) -> Tensor:
        if self.training:
            return super().forward(x)
        conv, bn = self[0], self[1]
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # [C_out]
        w = conv.weight * scale[:, None, None, None]
        return F.conv2d(x, w, bn.bias - bn.running_mean * scale, conv.stride, conv.padding).relu_()


class ImageBlock(nn.Module):
    """One pyramid level: conv3x3(s)+BN+ReLU, then conv3x3(3 if s == 2 else 2s), followed by BN+ReLU
    (`second="bn_relu"`, ours) or by nothing (`second="conv"`, the spec's and the public code's block)."""

    def __init__(self, c_in: int, c_out: int, stride: int, second_form: str = "bn_relu") -> None:
        super().__init__()
        second = 3 if stride == 2 else 2 * stride
        self.stride = stride * second  # total downsampling of this block
        self.conv1 = ConvBNReLU(c_in, c_out, stride)
        if second_form == "bn_relu":
            self.conv2: nn.Module = ConvBNReLU(c_out, c_out, second)
        elif second_form == "conv":
            self.conv2 = nn.Conv2d(c_out, c_out, kernel_size=3, stride=second, padding=1)
        else:
            raise ValueError(f"unknown image block form {second_form!r}; expected 'bn_relu' or 'conv'")

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.conv1(x))  # [B, C_out, H / stride, W / stride] (rounded up)


class ImagePyramid(nn.Module):
    """Four-level image encoder; forward(image [B, 3, Hp, Wp] normalised) -> 4 maps [B, C_l, H_l, W_l]."""

    def __init__(
        self,
        channels: tuple[int, ...] = (16, 32, 64, 128),  # output channels per level (spec §3)
        strides: tuple[int, ...] = DEFAULT_STRIDES,  # first-conv stride of each block (see module docstring)
        in_channels: int = 3,  # RGB, ImageNet-normalised (spec §1)
        second_form: str = "bn_relu",  # what follows each block's second conv (DVLOConfig.image_block_second)
    ) -> None:
        super().__init__()
        if len(channels) != len(strides):
            raise ValueError(f"channels {channels} and strides {strides} must have the same length")
        c_ins = (in_channels, *channels[:-1])
        self.blocks = nn.ModuleList(
            ImageBlock(ci, co, s, second_form) for ci, co, s in zip(c_ins, channels, strides))
        self.channels = tuple(channels)

    @property
    def total_strides(self) -> tuple[int, ...]:
        """Cumulative downsampling per level (6, 12, 24, 48 by default)."""
        out, acc = [], 1
        for b in self.blocks:
            acc *= b.stride
            out.append(acc)
        return tuple(out)

    def forward(self, image: Tensor) -> list[Tensor]:
        feats: list[Tensor] = []
        x = image  # [B, 3, Hp, Wp]
        # oneDNN's 3×3 convs run faster on channels-last (NHWC) memory (measured on CPU, see ConvBNReLU; CUDA's cuDNN
        # supports the layout too, unmeasured here). `batch_frames` already allocates the image so: then a no-op.
        x = x.contiguous(memory_format=torch.channels_last)
        for block in self.blocks:
            x = block(x)  # [B, C_l, H_l, W_l]
            feats.append(x.contiguous())  # the fusers index [B, C, H, W] memory; the maps are small from l0 on
        return feats


def pyramid_shapes(hw: tuple[int, int], strides: tuple[int, ...] = DEFAULT_STRIDES) -> list[tuple[int, int]]:
    """The (H_l, W_l) of each level for an input of size hw, without running the network."""

    def down(n: int, s: int) -> int:
        return (n - 1) // s + 1  # conv3x3, padding 1, stride s

    h, w = hw
    out = []
    for s in strides:
        second = 3 if s == 2 else 2 * s
        h, w = down(down(h, s), second), down(down(w, s), second)
        out.append((h, w))
    return out


__all__ = ["ConvBNReLU", "ImagePyramid", "ImageBlock", "pyramid_shapes", "DEFAULT_STRIDES"]
