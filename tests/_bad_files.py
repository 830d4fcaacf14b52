"""Hostile files built byte by byte in the tests: PNG headers that claim more pixels than they
hold (decompression bombs of a few hundred bytes) and zip archives whose directory says what the
test wants (links, sizes that lie, gigabytes of zeros in a few MB)."""

from __future__ import annotations

import stat
import struct
import zlib
from collections.abc import Iterable
from pathlib import Path

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def bomb_png(width: int, height: int) -> bytes:
    """A complete PNG (IHDR, one tiny IDAT, IEND) whose header claims ``width`` x ``height`` RGB."""
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(bytes(4096)))
            + _chunk(b"IEND", b""))


def zeros_png(width: int, height: int) -> bytes:
    """A valid grayscale PNG of zeros (a few KB per megapixel), its zlib stream built from one block of
    rows compressed once and repeated (after a full flush every block compresses alike), as
    :func:`zero_stream` does: compressing 169 MP row by row took over a second."""
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    row = bytes(width + 1)  # filter byte 0, then the row
    per_block = max(1, (1 << 20) // len(row))
    blocks, rest = divmod(height, per_block)
    block, tail = row * per_block, row * rest
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    repeated = compressor.compress(block) + compressor.flush(zlib.Z_FULL_FLUSH)
    ending = compressor.compress(tail) + compressor.flush()
    adler = 1
    for _ in range(blocks):
        adler = zlib.adler32(block, adler)
    adler = zlib.adler32(tail, adler)
    data = b"\x78\xda" + repeated * blocks + ending + struct.pack(">I", adler)  # zlib header: deflate, level 9
    return PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")


def zero_stream(total: int, block: int = 1 << 20) -> tuple[bytes, int]:
    """(raw deflate data of ``total`` zero bytes, their CRC-32), built from one compressed block:
    after a full flush the compressor starts afresh, so every block of zeros compresses alike."""
    assert total % block == 0
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    zeros = bytes(block)
    repeated = compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH)
    crc = 0
    for _ in range(total // block):
        crc = zlib.crc32(zeros, crc)
    return repeated * (total // block) + compressor.flush(), crc


def raw_zip(path: Path, members: Iterable[tuple[str, bytes, int, int, int]]) -> Path:
    """Write a zip whose directory says exactly what it is told: ``(name, deflated data, CRC-32,
    uncompressed size, Unix mode)`` per member; the sizes need not be true."""
    local, central = bytearray(), bytearray()
    count = 0
    for name, data, crc, size, mode in members:
        encoded = name.encode()
        offset = len(local)
        local += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, len(data), size, len(encoded), 0)
        local += encoded + data
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, (3 << 8) | 20, 20, 0, 8, 0, 0, crc, len(data), size,
                               len(encoded), 0, 0, 0, 0, mode << 16, offset)
        central += encoded
        count += 1
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, count, count, len(central), len(local), 0)
    path.write_bytes(bytes(local + central + end))
    return path


def deflated(data: bytes) -> tuple[bytes, int, int]:
    """(raw deflate data, CRC-32, size) of ``data`` for :func:`raw_zip`."""
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    return compressor.compress(data) + compressor.flush(), zlib.crc32(data), len(data)


REGULAR = stat.S_IFREG | 0o644
SYMLINK = stat.S_IFLNK | 0o777
