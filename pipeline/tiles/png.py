"""A PNG's structure, checked without decoding: signature, IHDR first, chunks whole with CRCs, IEND last.

Corrupt or cut bodies must never reach the decoder: OpenCV's libpng prints ``libpng error: ...`` to stderr
itself (its own error handler, which OpenCV's log level does not reach), once per bad tile and attempt.
Walking the chunks and checking their CRCs with :func:`zlib.crc32` finds every truncation and every flipped
byte (the CRC covers each chunk's type and data) in a few microseconds, against the milliseconds a decode
takes, so a bad body is a retryable "corrupt tile" before libpng sees it.
"""

from __future__ import annotations

import struct
import zlib

SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHUNK_HEAD = struct.Struct(">I4s")
"""Each chunk: a 4-byte big-endian data length and a 4-byte type; then the data and a 4-byte CRC."""
_IHDR_SIZE = struct.Struct(">II")
_MAX_CHUNK_BYTES = 2**31 - 1
"""The PNG specification's limit on one chunk's data."""


def png_problem(data: bytes, size_px: tuple[int, int]) -> str | None:
    """What keeps ``data`` from being one whole PNG of ``size_px = (width, height)``; ``None`` if nothing."""
    if not data.startswith(SIGNATURE):
        return "no PNG signature"
    view = memoryview(data)
    pos = len(SIGNATURE)
    chunk_types: list[bytes] = []
    while pos < len(data):
        if pos + 12 > len(data):
            return f"cut short at byte {pos} (a chunk needs at least 12 bytes, {len(data) - pos} left)"
        length, kind = _CHUNK_HEAD.unpack_from(data, pos)
        end = pos + 12 + length
        if length > _MAX_CHUNK_BYTES or end > len(data):
            return f"cut short in chunk {kind!r} at byte {pos} ({length} data bytes announced)"
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(view[pos + 4 : end - 4]) != crc:
            return f"chunk {kind!r} at byte {pos} fails its CRC"
        if not chunk_types:
            if kind != b"IHDR" or length != 13:
                return f"first chunk is {kind!r}, not a 13-byte IHDR"
            width, height = _IHDR_SIZE.unpack_from(data, pos + 8)
            if (width, height) != size_px:
                return f"{width}x{height} px, not {size_px[0]}x{size_px[1]}"
        chunk_types.append(kind)
        pos = end
        if kind == b"IEND":
            break
    if chunk_types[-1:] != [b"IEND"]:
        return "no IEND chunk (cut short)"
    if pos != len(data):
        return f"{len(data) - pos} bytes after IEND"
    if b"IDAT" not in chunk_types:
        return "no IDAT chunk (no image data)"
    return None
