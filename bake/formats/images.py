"""Image files the bake writes: OpenEXR (half-float data, lossless ZIP) and 16-bit grayscale PNG.

EXR conventions (docs/references.md, "Ecosystem conventions"): reserved channel names (Y for a single value),
ZIP compression, bake parameters and input hashes as custom string header attributes. Row 0 is the top of
the image in both formats, which is also glTF's UV origin (v = 0 at the first row).
"""
from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import OpenEXR


def exr_bytes(channels: dict[str, np.ndarray], attributes: dict[str, str], half: bool = True) -> bytes:
    """A scanline EXR of `channels` (name -> (h, w) array, stored as half, or as 32-bit float with
    half=False), ZIP-compressed, with string header `attributes`. Equal inputs give equal bytes."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **attributes}
    pixels = {k: np.ascontiguousarray(v, np.float16 if half else np.float32) for k, v in channels.items()}
    fd, tmp = tempfile.mkstemp(suffix=".exr")
    # OpenEXR writes only to a path. On Linux the file is unlinked before it is written, through its
    # descriptor's /proc path, so a killed bake leaves nothing in the temp folder; elsewhere it is removed
    # after reading.
    target = f"/proc/self/fd/{fd}"
    if os.path.exists(target):
        os.unlink(tmp)
    else:
        target = tmp
    try:
        with OpenEXR.File(header, pixels) as f:
            f.write(target)
        os.lseek(fd, 0, os.SEEK_SET)
        with os.fdopen(os.dup(fd), "rb") as stream:
            return stream.read()
    finally:
        os.close(fd)
        if target == tmp:
            os.unlink(tmp)


def read_exr(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """(channel name -> pixels, header) of an EXR file."""
    with OpenEXR.File(str(path)) as f:
        return {k: np.array(c.pixels) for k, c in f.channels().items()}, dict(f.header())


def rgba(channels: dict[str, np.ndarray]) -> np.ndarray:
    """The R, G, B, A pixels (H, W, 4) float32 of `read_exr`'s channels."""
    # OpenEXR's File API reads R, G, B, A back as one interleaved "RGBA" channel.
    image = channels["RGBA"] if "RGBA" in channels else np.stack([channels[c] for c in "RGBA"], axis=2)
    return image.astype(np.float32)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png16_bytes(values: np.ndarray) -> bytes:
    """A 16-bit grayscale PNG of values (h, w) in [0, 1] (clipped), round(v * 65535) per pixel.

    PNG is the lossless format core glTF allows for an occlusionTexture; the encoder is the format's own
    few chunks (signature, IHDR, IDAT of filter-0 rows, IEND) with zlib at a fixed level, so bytes are stable.
    """
    h, w = values.shape
    q = np.round(np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * 65535.0).astype(">u2")
    rows = np.concatenate([np.zeros((h, 1), np.uint8), q.view(np.uint8).reshape(h, 2 * w)], axis=1)
    header = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 9))
            + _chunk(b"IEND", b""))


def png_rgb_bytes(rgb: np.ndarray) -> bytes:
    """An 8-bit RGB PNG of rgb (h, w, 3) uint8 (debug pictures), encoded as `png16_bytes` is."""
    h, w, _ = rgb.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), np.ascontiguousarray(rgb, np.uint8).reshape(h, 3 * w)], axis=1)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 9))
            + _chunk(b"IEND", b""))


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear reads of image (h, w) at points xy (n, 2) in texel units (x right, y down; texel (i, j) covers
    [i, i + 1) x [j, j + 1), its centre at + 0.5), as a GPU's linear filter reads; edges clamp."""
    h, w = image.shape
    x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    img = np.asarray(image, np.float64)
    return (1 - fy) * ((1 - fx) * img[ya, xa] + fx * img[ya, xb]) + fy * ((1 - fx) * img[yb, xa] + fx * img[yb, xb])
