"""Frame codecs: a fast lossless PNG writer (numpy + zlib), JPEG through Pillow, decoding through Pillow."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image

from foresight_pl.errors import DataError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    body = tag + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


def encode_png(frame: np.ndarray, level: int = 3) -> bytes:
    """Lossless PNG bytes of one RGB frame, uint8 (H, W, 3) -> bytes.

    Pillow spends most of its time choosing a filter per row; rendered frames are smooth, so the fixed
    "Sub" filter (each byte minus its left neighbour) compresses as well and encodes ~3x faster. zlib level 3
    is ~2x faster than 6 for 6 % more bytes (measured on synthetic frames, docs/data.md).
    """
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise DataError(f"frame: expected uint8 array (H, W, 3), found {frame.dtype} {tuple(frame.shape)}")
    h, w, _ = frame.shape
    rows = frame.reshape(h, w * 3)
    filtered = np.empty((h, w * 3 + 1), np.uint8)
    filtered[:, 0] = 1  # filter type 1 = Sub
    filtered[:, 1:4] = rows[:, :3]
    np.subtract(rows[:, 3:], rows[:, :-3], out=filtered[:, 4:], dtype=np.uint8, casting="unsafe")
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit, colour type 2 (RGB), no interlace
    return (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(filtered.tobytes(), level))
        + _png_chunk(b"IEND", b"")
    )


def encode_jpg(frame: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes (lossy, 4:4:4 chroma so thin coloured edges survive), uint8 (H, W, 3) -> bytes."""
    if not 1 <= quality <= 100:
        raise DataError(f"jpg_quality: expected 1..100, found {quality}")
    buf = io.BytesIO()
    Image.fromarray(frame, "RGB").save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue()


def encode_image(frame: np.ndarray, image_format: str, jpg_quality: int = 95) -> bytes:
    """Encode one frame as `png` or `jpg`, uint8 (H, W, 3) -> bytes."""
    if image_format == "png":
        return encode_png(frame)
    if image_format == "jpg":
        return encode_jpg(frame, jpg_quality)
    raise DataError(f"image_format: expected 'png' or 'jpg', found {image_format!r}")


def decode_image(data: bytes, where: str = "") -> np.ndarray:
    """Decode png/jpg bytes to an RGB frame, bytes -> uint8 (H, W, 3); DataError if undecodable."""
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            mode = img.mode
            if mode == "RGB":
                return np.asarray(img, dtype=np.uint8).copy()
    except Exception as err:  # Pillow raises many types (OSError, SyntaxError, ValueError) on bad data
        raise DataError(f"{where}image not decodable ({len(data)} bytes): {err}") from None
    # Converting grey or RGBA silently would change the data; the contract is 3-channel RGB.
    raise DataError(f"{where}image: expected an RGB image, found mode {mode!r}")
