"""File formats of the scene-flow data: PFM, Middlebury .flo and the occlusion PNG (spec data-formats.md).

- **PFM** (disparity, disparity change, sometimes flow): an ASCII header, then raw float32 rows.
  - Header: ``PF`` (3 channels) or ``Pf`` (1 channel), then ``W H``, then the scale.
  - The scale's sign gives the byte order: negative = little-endian, positive = big-endian.
  - Rows are stored bottom-up; `read_pfm` returns them top-down (row 0 = image top).
- **.flo**: float32 magic 202021.25 ("PIEH"), int32 width, int32 height, then W·H·2 float32 (u, v) interleaved,
  rows top-down, all little-endian.
- **Occlusion PNG**: occluded where channel 0 of the file > 1 (spec data-formats.md, Masks). The FlyingThings3D
  files are single-channel 0/255; for a single-channel file channel 0 is that channel.

Every reader raises `DvloInputError` naming the file for anything malformed; every writer is atomic.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from dvlo.errors import DvloInputError
from dvlo.fileio import write_bytes_atomic

FLO_MAGIC = 202021.25  # "PIEH" read as a little-endian float32
_MAX_DIM = 1 << 16  # a header claiming more pixels a side than this is corrupt, not a real image


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise DvloInputError(path, f"cannot read {what} ({e.strerror or e.__class__.__name__})") from None


# ---------------------------------------------------------------------------------------------------- PFM


def _pfm_header(raw: bytes, path: Path) -> tuple[int, int, int, str, int]:
    """Parse the ASCII header -> (channels, width, height, byte order '<' or '>', offset of the first data byte)."""
    # Header = magic line, then three whitespace-separated tokens W, H, scale, then ONE whitespace byte.
    if raw[:2] not in (b"PF", b"Pf") or len(raw) < 3 or raw[2:3] not in b" \t\r\n":
        raise DvloInputError(path, "not a PFM file (header must start with 'PF' or 'Pf')")
    channels = 3 if raw[:2] == b"PF" else 1
    pos, tokens = 3, []
    while len(tokens) < 3:
        while pos < len(raw) and raw[pos : pos + 1] in b" \t\r\n":
            pos += 1
        start = pos
        while pos < len(raw) and raw[pos : pos + 1] not in b" \t\r\n":
            pos += 1
        if start == pos or pos - start > 32:
            raise DvloInputError(path, "truncated or malformed PFM header (needs width, height and scale)")
        tokens.append(raw[start:pos])
    if pos >= len(raw):
        raise DvloInputError(path, "PFM header ends without data")
    pos += 1  # the single whitespace byte that ends the scale line
    try:
        width, height, scale = int(tokens[0]), int(tokens[1]), float(tokens[2])
    except ValueError:
        raise DvloInputError(path, f"PFM header holds a value that is not a number: {b' '.join(tokens)!r}") from None
    if not (0 < width <= _MAX_DIM and 0 < height <= _MAX_DIM):
        raise DvloInputError(path, f"PFM size {width}x{height} is not a valid image size")
    if scale == 0 or not np.isfinite(scale):
        raise DvloInputError(path, f"PFM scale {scale} must be a non-zero number (its sign gives the byte order)")
    return channels, width, height, ("<" if scale < 0 else ">"), pos


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM as float32 top-down: `[H, W]` for 'Pf', `[H, W, 3]` for 'PF'."""
    path = Path(path)
    raw = _read_bytes(path, "PFM file")
    channels, width, height, order, offset = _pfm_header(raw, path)
    expected = width * height * channels * 4
    found = len(raw) - offset
    if found != expected:
        raise DvloInputError(
            path, f"PFM data is {found} bytes, expected {expected} for {width}x{height}x{channels} float32"
        )
    data = np.frombuffer(raw, dtype=f"{order}f4", count=width * height * channels, offset=offset)
    shape = (height, width, 3) if channels == 3 else (height, width)
    # Stored bottom-up: flip so that row 0 is the top of the image.
    return np.flipud(data.reshape(shape)).astype(np.float32)  # native byte order, a fresh writable copy


def encode_pfm(array: np.ndarray, little_endian: bool = True) -> bytes:
    """The bytes of a PFM holding `array` ([H, W] or [H, W, 3], top-down), scale ±1."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 3:
        magic = b"PF"
    elif a.ndim == 2:
        magic = b"Pf"
    else:
        raise ValueError(f"PFM holds [H, W] or [H, W, 3] arrays, got {a.shape}")
    h, w = a.shape[:2]
    header = magic + f"\n{w} {h}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    return header + np.ascontiguousarray(np.flipud(a), dtype="<f4" if little_endian else ">f4").tobytes()


def write_pfm(path: str | Path, array: np.ndarray, little_endian: bool = True) -> None:
    write_bytes_atomic(path, encode_pfm(array, little_endian))


# ---------------------------------------------------------------------------------------------------- .flo


def read_flo(path: str | Path) -> np.ndarray:
    """Read a Middlebury .flo as `[H, W, 2]` float32 (du, dv) in pixels."""
    path = Path(path)
    raw = _read_bytes(path, "flow file")
    if len(raw) < 12:
        raise DvloInputError(path, f"flow file is {len(raw)} bytes, too short for the .flo header")
    magic = struct.unpack("<f", raw[:4])[0]
    if magic != FLO_MAGIC:
        raise DvloInputError(path, f"not a .flo file: magic number {magic!r}, expected {FLO_MAGIC}")
    width, height = struct.unpack("<ii", raw[4:12])
    if not (0 < width <= _MAX_DIM and 0 < height <= _MAX_DIM):
        raise DvloInputError(path, f".flo size {width}x{height} is not a valid image size")
    expected = width * height * 2 * 4
    if len(raw) - 12 != expected:
        raise DvloInputError(path, f".flo data is {len(raw) - 12} bytes, expected {expected} for {width}x{height}x2")
    return np.frombuffer(raw, dtype="<f4", offset=12).reshape(height, width, 2).astype(np.float32)


def encode_flo(flow: np.ndarray) -> bytes:
    f = np.asarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must be [H, W, 2], got {f.shape}")
    h, w = f.shape[:2]
    return struct.pack("<fii", FLO_MAGIC, w, h) + np.ascontiguousarray(f, dtype="<f4").tobytes()


def write_flo(path: str | Path, flow: np.ndarray) -> None:
    write_bytes_atomic(path, encode_flo(flow))


def read_flow(path: str | Path) -> np.ndarray:
    """Optical flow `[H, W, 2]` from a .flo or a 3-channel .pfm (whose third channel is unused)."""
    path = Path(path)
    if path.suffix.lower() == ".flo":
        return read_flo(path)
    data = read_pfm(path)
    if data.ndim != 3:
        raise DvloInputError(path, "flow PFM must have 3 channels ('PF'), found 1 ('Pf')")
    return np.ascontiguousarray(data[..., :2])


# ---------------------------------------------------------------------------------------------------- PNG masks


def read_occlusion_png(path: str | Path) -> np.ndarray:
    """Occlusion mask `[H, W]` bool: channel 0 of the PNG > 1 (spec data-formats.md, Masks and sampling)."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
        raise DvloInputError(path, f"unreadable occlusion PNG ({e.__class__.__name__})") from None
    if a.ndim == 3:
        a = a[..., 0]
    if a.ndim != 2:
        raise DvloInputError(path, f"occlusion PNG has shape {a.shape}, expected an image")
    return a > 1


def write_occlusion_png(path: str | Path, occluded: np.ndarray) -> None:
    """Write a mask as a single-channel PNG, 255 = occluded, 0 = visible (the FlyingThings3D convention)."""
    import io

    m = np.asarray(occluded)
    if m.ndim != 2:
        raise ValueError(f"mask must be [H, W], got {m.shape}")
    buf = io.BytesIO()
    Image.fromarray(np.where(m, 255, 0).astype(np.uint8)).save(buf, format="PNG")
    write_bytes_atomic(path, buf.getvalue())


def read_npy(path: str | Path, what: str) -> np.ndarray:
    """`np.load` of a plain array (no pickles), with a clean error naming the file."""
    path = Path(path)
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DvloInputError(path, f"{what} not found") from None
    except (OSError, ValueError, EOFError) as e:
        raise DvloInputError(path, f"unreadable {what} ({e.__class__.__name__}: {e})") from None
