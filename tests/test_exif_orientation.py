"""EXIF orientation (format 1.7): a JPEG is turned upright by its orientation tag, by the builder and the runtime
alike; a bundle before 1.7 describes it as stored, as it was built.  OpenCV's own EXIF handling
(``IMREAD_COLOR``) is the reference for the eight orientations."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

import test_sdk_helpers as H
from test_format_roundtrip import reseal
from vforest.format import write_bundle
from vforest.format.layout import honours_exif_orientation
from vforest.sdk import Index
from vforest.sdk.features import decode_image, load_image
from vforest.sdk.image_header import read_image_header


def with_exif(jpeg: bytes, orientation: int, order: str = "II", *, tiff: bytes | None = None) -> bytes:
    """``jpeg`` with an APP1 Exif segment after SOI whose IFD0 holds one Orientation entry (or ``tiff`` as is)."""
    return jpeg[:2] + _app1(_ifd0(orientation, order=order) if tiff is None else tiff) + jpeg[2:]


def _app1(tiff: bytes) -> bytes:
    payload = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def _ifd0(orientation: int, kind: int = 3, order: str = "II") -> bytes:
    """A TIFF structure whose IFD0 holds one Orientation entry, SHORT (kind 3) or LONG (4)."""
    e = "<" if order == "II" else ">"
    value = struct.pack(e + "HH", orientation, 0) if kind == 3 else struct.pack(e + "I", orientation)
    return ((b"II*\0" if order == "II" else b"MM\0*") + struct.pack(e + "IH", 8, 1) + struct.pack(e + "HHI", 274, kind, 1)
            + value + struct.pack(e + "I", 0))


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def stored():
    rng = np.random.default_rng(0)
    return cv2.resize(rng.integers(0, 255, (6, 8, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_NEAREST)


@pytest.mark.parametrize("order", ["II", "MM"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_each_orientation_turns_the_image_as_opencv_shows_it(stored, orientation, order):
    data = np.frombuffer(with_exif(_jpeg(stored), orientation, order), np.uint8)
    assert read_image_header(data).orientation == orientation
    shown = cv2.imdecode(data, cv2.IMREAD_COLOR)  # OpenCV applies the tag itself
    np.testing.assert_array_equal(decode_image(data, exif_orientation=True), shown)
    np.testing.assert_array_equal(decode_image(data), cv2.imdecode(np.frombuffer(_jpeg(stored), np.uint8), cv2.IMREAD_COLOR))


def test_a_reduced_decode_is_turned_too(tmp_path):
    big = cv2.resize(np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3), (1280, 960))
    path = tmp_path / "side.jpg"
    path.write_bytes(with_exif(_jpeg(big), 6))
    reduced = load_image(path, keep_side=300, exif_orientation=True)  # libjpeg at 1/4: 320 x 240, then turned
    assert reduced.shape == (320, 240, 3)
    assert load_image(path, keep_side=300).shape == (240, 320, 3)


@pytest.mark.parametrize("tiff", [
    b"",                                                              # nothing after "Exif\0\0"
    b"XX*\0\x08\0\0\0",                                                # unknown byte order
    b"II*\0\xff\xff\0\0",                                              # IFD0 beyond the block
    b"II*\0\x08\0\0\0\xff\xff" + b"\0" * 12,                           # 65535 entries declared, one present
    b"II*\0\x08\0\0\0\x01\0" + struct.pack("<HHIHH", 274, 5, 1, 6, 0),  # RATIONAL, not SHORT or LONG
    b"II*\0\x08\0\0\0\x01\0" + struct.pack("<HHIHH", 274, 3, 1, 9, 0),  # no such orientation
    b"II*\0\x08\0\0\0\x01\0" + struct.pack("<HHI", 274, 3, 1),          # entry cut short
])
def test_a_broken_exif_block_leaves_the_image_as_stored(stored, tiff):
    data = np.frombuffer(with_exif(_jpeg(stored), 1, tiff=tiff), np.uint8)
    assert read_image_header(data).orientation == 1
    np.testing.assert_array_equal(decode_image(data, exif_orientation=True), decode_image(data))


def test_only_bundles_from_format_1_7_turn_images_upright():
    assert honours_exif_orientation((1, 7)) and honours_exif_orientation((1, 8))
    assert not honours_exif_orientation((1, 6)) and not honours_exif_orientation((1, 0))


def test_the_runtime_follows_the_bundle_s_version(tmp_path):
    imgs = H.synthetic_images(8, seed=4)
    content = H.build_content(imgs, [f"i{i}" for i in range(8)], [f"p{i // 4}" for i in range(8)], k=2)
    bundle = tmp_path / "b.vfb"
    write_bundle(bundle, content, zstd_level=1)
    upright = imgs[2]
    sideways = cv2.rotate(upright, cv2.ROTATE_90_COUNTERCLOCKWISE)  # stored so that orientation 6 shows it upright
    photo = tmp_path / "photo.jpg"
    photo.write_bytes(with_exif(_jpeg(sideways), 6))
    decoded_upright = cv2.rotate(load_image(photo), cv2.ROTATE_90_CLOCKWISE)  # the JPEG's pixels, turned by hand
    with Index.open(bundle) as idx:
        got, want = idx.describe(photo), idx.describe(decoded_upright)
        np.testing.assert_array_equal(got.global_descriptor, want.global_descriptor)
        np.testing.assert_array_equal(got.keypoints, want.keypoints)
    data = bytearray(bundle.read_bytes())
    data[14:16] = (6).to_bytes(2, "little")  # the same bundle, as format 1.6 wrote it
    old = tmp_path / "old.vfb"
    old.write_bytes(reseal(data))
    with Index.open(old) as idx:
        np.testing.assert_array_equal(idx.describe(photo).global_descriptor, idx.describe(load_image(photo)).global_descriptor)


def test_feature_cache_entries_of_turned_images_are_made_anew(stored, tmp_path):
    """Entries made before format 1.7 hold features of the image as stored: an EXIF-turned JPEG gets a new key,
    every other image keeps its old one."""
    from vforest.builder.extract import _orientation_key

    plain, turned, png = tmp_path / "plain.jpg", tmp_path / "turned.jpg", tmp_path / "p.png"
    plain.write_bytes(with_exif(_jpeg(stored), 1))
    turned.write_bytes(with_exif(_jpeg(stored), 6))
    cv2.imwrite(str(png), stored)
    assert [_orientation_key(p) for p in (plain, turned, png, tmp_path / "gone.jpg")] == ["", "|exif6", "", ""]
    profile = b"\xff\xe2" + struct.pack(">H", 65000) + b"ICC_PROFILE\0" + b"\0" * (65000 - 14)
    icc = tmp_path / "icc.jpg"  # five 64 kB ICC segments: its frame header lies beyond the first 256 KiB
    data = with_exif(_jpeg(stored), 6)
    icc.write_bytes(data[:2] + profile * 5 + data[2:])
    assert _orientation_key(icc) == "|exif6"


@pytest.mark.parametrize("where", ["second segment", "after the frame header", "typed LONG"])
def test_orientations_opencv_reads_are_read(stored, where):
    """OpenCV takes the first readable Orientation of the Exif segments before the scan, SHORT or LONG."""
    jpeg = _jpeg(stored)
    if where == "second segment":  # a first Exif block without the tag
        data = jpeg[:2] + _app1(b"II*\0" + struct.pack("<IH", 8, 0) + b"\0" * 4) + _app1(_ifd0(6)) + jpeg[2:]
    elif where == "typed LONG":
        data = jpeg[:2] + _app1(_ifd0(6, kind=4)) + jpeg[2:]
    else:
        sos = jpeg.index(b"\xff\xda")
        data = jpeg[:sos] + _app1(_ifd0(6)) + jpeg[sos:]
    buf = np.frombuffer(data, np.uint8)
    assert read_image_header(buf).orientation == 6
    shown = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert shown.shape[:2] == stored.shape[1::-1]
    np.testing.assert_array_equal(decode_image(buf, exif_orientation=True), shown)


def test_a_reduced_opencv_flag_is_not_turned_twice(stored, tmp_path):
    """OpenCV applies EXIF to reduced decodes unless told not to: decode_image always tells it, and turns once."""
    big = cv2.resize(stored, (1280, 960), interpolation=cv2.INTER_NEAREST)
    data = np.frombuffer(with_exif(_jpeg(big), 6), np.uint8)
    ours = decode_image(data, cv2.IMREAD_REDUCED_COLOR_4, exif_orientation=True)
    np.testing.assert_array_equal(ours, cv2.imdecode(data, cv2.IMREAD_REDUCED_COLOR_4))
    assert decode_image(data, cv2.IMREAD_REDUCED_COLOR_4).shape == (240, 320, 3)  # as stored
