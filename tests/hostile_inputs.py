"""Hostile inputs for the tests: decode bombs, external-data ONNX models, oversized CSV fields.

(No tests here; test files import these.)  Everything is a real file that the real decoders and
onnxruntime would act on.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _zeros_zlib(n: int) -> bytes:
    """A valid zlib stream of ``n`` zero bytes, built in milliseconds.

    After Z_FULL_FLUSH a deflate stream is byte-aligned and shares no history with what
    follows, so the compressed block of one 1 MiB run of zeros can be repeated; a final
    empty fixed-Huffman block and the Adler-32 of ``n`` zeros close the stream.
    """
    chunk = 1 << 20
    co = zlib.compressobj(9)
    first = co.compress(bytes(chunk)) + co.flush(zlib.Z_FULL_FLUSH)
    block = co.compress(bytes(chunk)) + co.flush(zlib.Z_FULL_FLUSH)
    assert co.compress(bytes(chunk)) + co.flush(zlib.Z_FULL_FLUSH) == block
    full, rest = divmod(n, chunk)
    assert full >= 1
    rest_block = b""
    if rest:  # a second compressor, past its header, gives a headerless block for the remainder
        co2 = zlib.compressobj(9)
        co2.compress(bytes(chunk))
        co2.flush(zlib.Z_FULL_FLUSH)
        rest_block = co2.compress(bytes(rest)) + co2.flush(zlib.Z_FULL_FLUSH)
    adler = ((n % 65521) << 16) | 1
    return first + block * (full - 1) + rest_block + b"\x03\x00" + struct.pack(">I", adler)


def png_bomb(path: Path, width: int = 30000, height: int = 30000, channels: int = 3) -> Path:
    """A valid 8-bit PNG of ``width`` x ``height`` black pixels (30000 x 30000 RGB: 2.6 MB on disk, 2.7 GB decoded)."""
    colour = {1: 0, 3: 2, 4: 6}[channels]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    idat = _zeros_zlib(height * (1 + width * channels))
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b""))
    return Path(path)


def jpeg_declaring(path: Path, width: int = 60000, height: int = 60000) -> Path:
    """A real small JPEG whose frame header (SOF0) is rewritten to declare ``width`` x ``height``."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))
    b = bytearray(buf.tobytes())
    i = 2
    while i < len(b):
        marker = b[i + 1]
        (length,) = struct.unpack(">H", b[i + 2 : i + 4])
        if marker in (0xC0, 0xC1, 0xC2):
            b[i + 5 : i + 9] = struct.pack(">HH", height, width)
            break
        i += 2 + length
    Path(path).write_bytes(bytes(b))
    return Path(path)


def external_data_onnx(model_bytes: bytes, location: str = "secret.bin", initializer: str = "W") -> tuple[bytes, np.ndarray]:
    """The model with one initializer moved to "external data" at ``location``; returns (model, its values)."""
    import onnx
    from onnx import TensorProto, numpy_helper

    m = onnx.load_from_string(model_bytes)
    t = next(t for t in m.graph.initializer if t.name == initializer)
    values = numpy_helper.to_array(t).copy()
    t.ClearField("raw_data")
    t.ClearField("float_data")
    t.data_location = TensorProto.EXTERNAL
    for key, value in (("location", location), ("offset", "0"), ("length", str(values.nbytes))):
        e = t.external_data.add()
        e.key, e.value = key, value
    return m.SerializeToString(), values
