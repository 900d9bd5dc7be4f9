"""Byte layout constants shared by the writer, the reader and SPEC.md.

All integers are little-endian.  See SPEC.md for the normative description.
"""

from __future__ import annotations

import struct

import numpy as np

#: (major, minor).  A reader refuses a newer major; reads any minor of its major.
FORMAT_VERSION: tuple[int, int] = (1, 7)
#: From this version on the builder and the runtime turn a JPEG upright by its EXIF orientation (SPEC.md §3.8).
EXIF_ORIENTATION_SINCE: tuple[int, int] = (1, 7)


def honours_exif_orientation(version: tuple[int, int]) -> bool:
    """Whether images of a bundle of format ``version`` are turned upright by their EXIF orientation."""
    return tuple(version) >= EXIF_ORIENTATION_SINCE
#: Eight-byte magic at offset 0 (PNG-style: catches text-mode and 7-bit transfers).
MAGIC: bytes = b"\x89VFB\r\n\x1a\n"
#: FlatBuffers file identifier; also stored at header offset 8.
FILE_IDENTIFIER: bytes = b"VFRB"

HEADER_SIZE = 128
ALIGNMENT = 64
SECTION_ENTRY_SIZE = 128

# magic, ident, major, minor, header_size, flags, file_size, metadata_offset,
# metadata_length, section_table_offset, section_table_length, section_count,
# section_entry_size, reserved, header_crc32
HEADER_STRUCT = struct.Struct("<8s4sHHIIQQQQQII52sI")
assert HEADER_STRUCT.size == HEADER_SIZE
HEADER_CRC_OFFSET = 124  # the CRC covers header[0:124] + metadata + section table

SECTION_DTYPE = np.dtype(
    [
        ("name", "S64"),
        ("offset", "<u8"),
        ("length", "<u8"),
        ("uncompressed_length", "<u8"),
        ("crc32", "<u4"),
        ("codec", "u1"),
        ("dtype", "u1"),
        ("ndim", "u1"),
        ("reserved", "u1"),
        ("shape", "<u8", (4,)),
    ]
)
assert SECTION_DTYPE.itemsize == SECTION_ENTRY_SIZE
MAX_NDIM = 4

CODEC_RAW = 0
CODEC_ZSTD = 1
CODEC_NAMES = {CODEC_RAW: "raw", CODEC_ZSTD: "zstd"}

#: dtype code -> little-endian numpy dtype string
DTYPE_CODES: dict[int, str] = {
    1: "|u1",
    2: "|i1",
    3: "<u2",
    4: "<i2",
    5: "<u4",
    6: "<i4",
    7: "<u8",
    8: "<i8",
    9: "<f2",
    10: "<f4",
    11: "<f8",
}
DTYPE_TO_CODE: dict[str, int] = {v: k for k, v in DTYPE_CODES.items()}

#: Largest expansion a zstd frame can achieve: one 3-byte block header can
#: describe an RLE block of 128 KiB.  Anything declaring more is impossible.
ZSTD_MAX_RATIO = 1 << 15
ZSTD_MAX_WINDOW = 1 << 27


def align(n: int, a: int = ALIGNMENT) -> int:
    return (n + a - 1) // a * a
