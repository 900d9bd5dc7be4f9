"""Image dimensions read from the file header, before any decoder allocates.

A compressed image can declare far more pixels than its file size suggests (a
2.6 MB PNG can declare 30000 x 30000).  OpenCV allocates the whole output
before decoding, so :func:`read_image_header` reads width and height from the
bytes first and the caller refuses what is too large.  Only the formats listed
in :data:`SUPPORTED_FORMATS` are recognised; anything else is refused rather
than handed to a decoder whose header we cannot check.  Every parser reads a
bounded number of bytes and only moves forward, so it costs O(header) time.

Written by hand (rather than with a library) because the runtime depends on
numpy and OpenCV only, and OpenCV has no header-only read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Optional

SUPPORTED_FORMATS = ("JPEG", "PNG", "BMP", "TIFF", "WebP", "PNM")

_PNM_HEADER_LIMIT = 64 << 10  # a PNM header longer than this (comments) is refused
_TIFF_MAX_ENTRIES = 4096  # a first IFD with more entries is refused
_TIFF_MAX_BITS = 16  # bits per sample: 8 or 16 (float/64-bit TIFFs are refused)
_TIFF_MAX_SAMPLES = 4


class ImageHeaderError(ValueError):
    """The bytes are not one of the supported formats, or their header is truncated or invalid."""


@dataclass(frozen=True)
class ImageHeader:
    format: str  # one of SUPPORTED_FORMATS
    width: int
    height: int
    orientation: int = 1  # a JPEG's EXIF orientation (1..8, TIFF tag 274); 1 when absent, unreadable or another format

    @property
    def pixels(self) -> int:
        return self.width * self.height


def read_image_header(data) -> ImageHeader:
    """Format and dimensions of an encoded image (bytes, bytearray, memoryview or uint8 array).

    Raises :class:`ImageHeaderError` when the format is not recognised or the header is
    truncated, inconsistent or declares a zero dimension.
    """
    b = memoryview(data)
    if b.format != "B" or b.ndim != 1:
        b = b.cast("B")
    try:
        return _read(b)
    except (struct.error, IndexError, ValueError) as exc:
        if isinstance(exc, ImageHeaderError):
            raise
        raise ImageHeaderError(f"truncated or invalid image header ({exc})") from None


def _read(b: memoryview) -> ImageHeader:
    head = bytes(b[:16])
    orientation = 1
    if head[:3] == b"\xff\xd8\xff":
        w, h, orientation = _jpeg(b)
        fmt = "JPEG"
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        w, h = _png(b)
        fmt = "PNG"
    elif head[:2] == b"BM":
        w, h = _bmp(b)
        fmt = "BMP"
    elif head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        w, h = _tiff(b)
        fmt = "TIFF"
    elif head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        w, h = _webp(b)
        fmt = "WebP"
    elif len(head) >= 3 and head[0:1] == b"P" and head[1:2] in b"123456" and head[2:3].isspace():
        w, h = _pnm(b)
        fmt = "PNM"
    else:
        raise ImageHeaderError(f"not a {', '.join(SUPPORTED_FORMATS[:-1])} or {SUPPORTED_FORMATS[-1]} file")
    if w <= 0 or h <= 0:
        raise ImageHeaderError(f"{fmt} header declares a zero or negative size ({w}x{h})")
    return ImageHeader(fmt, int(w), int(h), int(orientation))


def _need(b: memoryview, end: int, fmt: str) -> None:
    if len(b) < end:
        raise ImageHeaderError(f"truncated {fmt} header")


def _png(b: memoryview) -> tuple[int, int]:
    # The first chunk must be IHDR (13 bytes): width, height (big-endian u32), depth, colour type, ...
    _need(b, 8 + 8 + 13, "PNG")
    length, ctype = struct.unpack(">I4s", b[8:16])
    if ctype != b"IHDR" or length != 13:
        raise ImageHeaderError("PNG does not start with an IHDR chunk")
    w, h = struct.unpack(">II", b[16:24])
    if w > 0x7FFFFFFF or h > 0x7FFFFFFF:
        raise ImageHeaderError(f"PNG header declares an invalid size ({w}x{h})")
    return w, h


# SOFn markers (start of frame): C0-CF except DHT (C4), JPG (C8) and DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_NO_LENGTH = frozenset(range(0xD0, 0xD8)) | {0x01, 0xD8}
_JPEG_MAX_SEGMENTS = 1024  # real files have a few dozen before the frame header
_JPEG_MAX_GAP = 4096  # stray or fill bytes skipped between two segments


def _jpeg(b: memoryview) -> tuple[int, int, int]:
    # Walk the marker segments up to the first SOFn, as libjpeg does: bytes between segments are
    # skipped up to the next 0xFF, fill bytes (0xFF 0xFF) are skipped, and the first SOFn is the frame.
    # The orientation is the first readable one of the APP1 "Exif" segments before the scan (SOS), as OpenCV
    # reads it: after the frame header the walk goes on for it only, and stops quietly where the bytes do.
    i, n = 2, len(b)
    size: Optional[tuple[int, int]] = None
    orientation = 0
    for _ in range(_JPEG_MAX_SEGMENTS):
        try:
            i, marker, length = _next_segment(b, i, n)
        except ImageHeaderError:
            if size is None:
                raise
            break
        if marker is None:
            continue
        if marker in (0xD9, 0xDA):  # EOI or SOS
            if size is None:
                raise ImageHeaderError("JPEG has no frame header (SOF) before its scan data")
            break
        if marker in _JPEG_SOF and size is None:
            _need(b, i + 7, "JPEG")
            h, w = struct.unpack(">HH", b[i + 3 : i + 7])
            if h == 0:
                raise ImageHeaderError("JPEG frame declares height 0 (defined later by a DNL marker): unsupported")
            size = (w, h)
        elif marker == 0xE1 and not orientation and bytes(b[i + 2 : i + 8]) == b"Exif\x00\x00":
            orientation = exif_orientation(b[i + 8 : min(n, i + length)])
        if size is not None and orientation:
            break
        i += length
    if size is None:
        raise ImageHeaderError(f"JPEG has more than {_JPEG_MAX_SEGMENTS} marker segments before its frame header")
    return size[0], size[1], orientation or 1


def _next_segment(b: memoryview, i: int, n: int) -> tuple[int, Optional[int], int]:
    """(position after the marker, the marker or None for one without a length, the segment's length)."""
    gap = i
    while i < n and b[i] != 0xFF and i - gap < _JPEG_MAX_GAP:
        i += 1
    while i < n and b[i] == 0xFF and i - gap < _JPEG_MAX_GAP:
        i += 1
    if i - gap >= _JPEG_MAX_GAP:
        raise ImageHeaderError("corrupt JPEG: a long run of bytes between marker segments")
    if i >= n:
        raise ImageHeaderError("truncated JPEG: no frame header (SOF) found")
    marker = b[i]
    i += 1
    if marker == 0x00 or marker in _JPEG_NO_LENGTH:
        return i, None, 0
    if marker in (0xD9, 0xDA):
        return i, marker, 0
    _need(b, i + 2, "JPEG")
    (length,) = struct.unpack(">H", b[i : i + 2])
    if length < 2:
        raise ImageHeaderError("JPEG marker segment with an invalid length")
    return i, marker, length


_EXIF_MAX_ENTRIES = 1024  # IFD0 of a camera file has a few dozen


def exif_orientation(tiff: memoryview) -> int:
    """The Orientation (tag 274) of IFD0 of an EXIF block's TIFF structure, a SHORT or LONG value; 0 when it is
    absent, malformed or outside 1..8 (then another Exif segment may give it, else the image is used as stored).
    Every read is bounds-checked against the block."""
    t = bytes(tiff[:8])
    if len(t) < 8 or t[:4] not in (b"II*\x00", b"MM\x00*"):
        return 0
    e = "<" if t[:2] == b"II" else ">"
    (ifd,) = struct.unpack(e + "I", t[4:8])
    if ifd < 8 or ifd + 2 > len(tiff):
        return 0
    (count,) = struct.unpack(e + "H", tiff[ifd : ifd + 2])
    for k in range(min(count, _EXIF_MAX_ENTRIES)):
        at = ifd + 2 + 12 * k
        if at + 12 > len(tiff):
            return 0
        tag, kind, n = struct.unpack(e + "HHI", tiff[at : at + 8])
        if tag == 274:
            if kind == 3 and n in (1, 2):  # SHORT: the first value, inline
                (value,) = struct.unpack(e + "H", tiff[at + 8 : at + 10])
            elif kind == 4 and n == 1:  # LONG, inline
                (value,) = struct.unpack(e + "I", tiff[at + 8 : at + 12])
            else:
                return 0
            return int(value) if 1 <= value <= 8 else 0
    return 0


def _bmp(b: memoryview) -> tuple[int, int]:
    _need(b, 18, "BMP")
    (dib,) = struct.unpack("<I", b[14:18])
    if dib == 12:  # BITMAPCOREHEADER: 16-bit sizes
        _need(b, 22, "BMP")
        w, h = struct.unpack("<HH", b[18:22])
        return w, h
    if dib < 16:
        raise ImageHeaderError(f"BMP with an unknown info header size {dib}")
    _need(b, 26, "BMP")
    w, h = struct.unpack("<ii", b[18:26])
    return w, abs(h)  # a negative height is a top-down bitmap


_TIFF_SIZE_TAGS = (256, 257, 258, 277, 322, 323)  # width, length, bits, samples, tile width, tile length


def _tiff(b: memoryview) -> tuple[int, int]:
    e = "<" if bytes(b[:2]) == b"II" else ">"
    big = struct.unpack(e + "H", b[2:4])[0] == 43
    if big:
        _need(b, 16, "TIFF")
        if struct.unpack(e + "HH", b[4:8]) != (8, 0):
            raise ImageHeaderError("BigTIFF header with an unsupported offset size")
        (ifd,) = struct.unpack(e + "Q", b[8:16])
        count_fmt, count_len, entry_len, val_len = "Q", 8, 20, 8
    else:
        _need(b, 8, "TIFF")
        (ifd,) = struct.unpack(e + "I", b[4:8])
        count_fmt, count_len, entry_len, val_len = "H", 2, 12, 4
    _need(b, ifd + count_len, "TIFF")
    (count,) = struct.unpack(e + count_fmt, b[ifd : ifd + count_len])
    if count > _TIFF_MAX_ENTRIES:
        raise ImageHeaderError(f"TIFF directory with {count} entries")
    base = ifd + count_len
    _need(b, base + count * entry_len, "TIFF")
    sizes = {1: 1, 2: 1, 3: 2, 4: 4, 6: 1, 7: 1, 8: 2, 9: 4, 11: 4, 13: 4, 16: 8, 17: 8, 18: 8}
    codes = {3: "H", 4: "I", 8: "h", 9: "i", 16: "Q", 1: "B"}
    tags: dict[int, list[int]] = {}
    seen: set[int] = set()
    for k in range(count):
        p = base + k * entry_len
        if big:
            tag, typ, n = struct.unpack(e + "HHQ", b[p : p + 12])
            field = p + 12
        else:
            tag, typ, n = struct.unpack(e + "HHI", b[p : p + 8])
            field = p + 8
        if tag not in _TIFF_SIZE_TAGS:
            continue
        # decoders differ on which copy of a repeated tag wins, so a repeat could hide the real size
        if tag in seen:
            raise ImageHeaderError(f"TIFF directory repeats tag {tag}")
        seen.add(tag)
        if typ not in codes or n == 0 or n > 16:
            if tag in (256, 257):
                raise ImageHeaderError(f"TIFF ImageWidth / ImageLength of unsupported type {typ} or count {n}")
            continue
        size = sizes[typ] * n
        if size <= val_len:
            start = field
        else:
            (start,) = struct.unpack(e + ("Q" if big else "I"), b[field : field + val_len])
        _need(b, start + size, "TIFF")
        tags[tag] = list(struct.unpack(e + codes[typ] * n, b[start : start + size]))
    if 256 not in tags or 257 not in tags:
        raise ImageHeaderError("TIFF first directory lacks ImageWidth / ImageLength")
    w, h = tags[256][0], tags[257][0]
    samples = tags.get(277, [1])[0]
    bits = max(tags.get(258, [1]))
    if not 1 <= samples <= _TIFF_MAX_SAMPLES or not 1 <= bits <= _TIFF_MAX_BITS:
        raise ImageHeaderError(f"unsupported TIFF layout: {samples} samples of {bits} bits per pixel")
    if 322 in tags or 323 in tags:
        tw, th = tags.get(322, [0])[0], tags.get(323, [0])[0]
        # a tile is never usefully larger than the image (rounded up to the 16-pixel tile grid)
        if not (0 < tw <= w + 15 and 0 < th <= h + 15):
            raise ImageHeaderError(f"TIFF tile size {tw}x{th} does not fit the image size {w}x{h}")
    return w, h


def _webp(b: memoryview) -> tuple[int, int]:
    _need(b, 30, "WebP")
    fourcc = bytes(b[12:16])
    p = 20
    if fourcc == b"VP8 ":
        if b[p + 3 : p + 6] != b"\x9d\x01\x2a":
            raise ImageHeaderError("WebP VP8 frame without its start code")
        w, h = struct.unpack("<HH", b[p + 6 : p + 10])
        return w & 0x3FFF, h & 0x3FFF
    if fourcc == b"VP8L":
        if b[p] != 0x2F:
            raise ImageHeaderError("WebP VP8L frame without its signature")
        (bits,) = struct.unpack("<I", b[p + 1 : p + 5])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if fourcc == b"VP8X":  # extended: the canvas size (24-bit, minus one)
        w = int.from_bytes(b[p + 4 : p + 7], "little") + 1
        h = int.from_bytes(b[p + 7 : p + 10], "little") + 1
        return w, h
    raise ImageHeaderError(f"WebP with an unknown first chunk {fourcc!r}")


def _pnm(b: memoryview) -> tuple[int, int]:
    # "P1".."P6", then width and height as ASCII decimals, separated by whitespace or '#' comments.
    head = bytes(b[:_PNM_HEADER_LIMIT])
    i, values = 2, []
    while len(values) < 2:
        while i < len(head) and (head[i : i + 1].isspace() or head[i] == 0x23):
            if head[i] == 0x23:
                while i < len(head) and head[i] not in (0x0A, 0x0D):
                    i += 1
            else:
                i += 1
        j = i
        while j < len(head) and 0x30 <= head[j] <= 0x39:
            j += 1
        if j == i or j - i > 9:
            if i >= len(head):
                raise ImageHeaderError("truncated PNM header")
            raise ImageHeaderError("PNM header without a valid width and height")
        values.append(int(head[i:j]))
        i = j
    return values[0], values[1]
