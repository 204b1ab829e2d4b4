"""Minimal lossless PNG codec for 8-bit RGB images (the cache's image format; no imaging library needed).

Writes one IDAT with filter type 1 (Sub) on every row; reads back files written this way (other PNGs raise)."""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray, level: int = 3) -> bytes:
    """PNG bytes of ``image`` uint8 [H, W, 3]."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"encode_png: expected uint8 [H, W, 3], got {image.dtype} {image.shape}")
    h, w, _ = image.shape
    sub = image.astype(np.int16)
    sub[:, 1:] -= image[:, :-1]
    rows = np.concatenate([np.ones((h, 1), np.uint8), (sub % 256).astype(np.uint8).reshape(h, w * 3)], axis=1)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
            + _chunk(b"IEND", b""))


def decode_png(data: bytes, name: str = "<png>") -> np.ndarray:
    """uint8 [H, W, 3] from PNG bytes written by :func:`encode_png`; ValueError naming ``name`` otherwise."""
    if data[:8] != _SIGNATURE:
        raise ValueError(f"{name}: not a PNG file")
    pos, idat, header = 8, [], None
    while pos < len(data):
        if pos + 8 > len(data):
            raise ValueError(f"{name}: truncated PNG")
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise ValueError(f"{name}: truncated PNG")
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        if crc != zlib.crc32(kind + body) & 0xFFFFFFFF:
            raise ValueError(f"{name}: corrupt PNG chunk {kind!r}")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None or header[2:] != (8, 2, 0, 0, 0):
        raise ValueError(f"{name}: only 8-bit RGB non-interlaced PNGs written by encode_png are supported")
    w, h = header[0], header[1]
    try:
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    except zlib.error as e:
        raise ValueError(f"{name}: corrupt PNG data ({e})") from None
    if raw.size != h * (w * 3 + 1):
        raise ValueError(f"{name}: PNG data size does not match {w}x{h}")
    rows = raw.reshape(h, w * 3 + 1)
    if np.any(rows[:, 0] != 1):
        raise ValueError(f"{name}: unsupported PNG row filter (only Sub)")
    return np.cumsum(rows[:, 1:].reshape(h, w, 3), axis=1, dtype=np.uint8)
