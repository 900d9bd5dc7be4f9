"""Format 1.6: ``GlobalDescriptorConfig.cnn_input``, the images both describers take (SPEC.md §3.8).

The builder's extraction and the runtime's ``Index.describe`` derive the frame, the feature image and the CNN's
image with one function, ``prepare_image``; these tests hold it to the SPEC on real JPEG and PNG files, real
OpenCV decodes and real bundles built with a real (random-init) ONNX model.
"""

from __future__ import annotations

import dataclasses
import json
import struct

import cv2
import numpy as np
import pytest

from vforest.builder.build import BuildConfig, build_bundle
from vforest.builder.errors import BuildError
from vforest.format import CorruptBundleError, InvalidContentError, open_bundle, write_bundle
from vforest.format.testing import BundleParts, make_synthetic_content
from vforest.sdk import Index
from vforest.sdk.features import FeatureConfigError, jpeg_reduction, load_image, prepare_image, resize_max_side

from test_builder_build import _texture, write_csv


def _jpeg(path, img, exif_orientation=None):
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = enc.tobytes()
    if exif_orientation is not None:  # an APP1 Exif segment right after SOI: one IFD0 entry, Orientation (0x0112)
        tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
        tiff += struct.pack("<HHIHH", 0x0112, 3, 1, exif_orientation, 0) + struct.pack("<I", 0)
        app1 = b"Exif\x00\x00" + tiff
        data = data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("w,h,keep,want", [
    (1280, 720, 640, 2), (1279, 720, 640, 2), (1281, 720, 640, 2), (1278, 720, 640, 1),
    (4000, 3000, 640, 4), (5120, 2880, 640, 8), (640, 480, 640, 1), (100, 100, 640, 1),
    (720, 1280, 640, 2), (1, 1, 1, 8),
])
def test_jpeg_reduction_keeps_the_longer_side_at_least_keep_side(w, h, keep, want):
    f = jpeg_reduction(w, h, keep)
    assert f == want
    assert -(-max(w, h) // f) >= keep or f == 1


def test_a_reduced_decode_is_the_size_libjpeg_scales_to_and_close_to_an_area_downscale(tmp_path):
    img = cv2.resize(_texture(np.random.default_rng(1), 180, 240), (641, 481), interpolation=cv2.INTER_CUBIC)
    p = _jpeg(tmp_path / "odd.jpg", img)
    full = load_image(p)
    reduced = load_image(p, keep_side=300)  # 641 -> ceil(641 / 2) = 321 >= 300; / 4 = 161 < 300
    assert full.shape == (481, 641, 3)
    assert reduced.shape == (241, 321, 3) and reduced.dtype == np.uint8
    area = cv2.resize(full, (321, 241), interpolation=cv2.INTER_AREA)
    assert np.abs(area.astype(np.int16) - reduced.astype(np.int16)).mean() < 2.0


def test_keep_side_leaves_other_formats_and_arrays_alone(tmp_path):
    img = _texture(np.random.default_rng(2), 300, 400)
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), img)
    assert np.array_equal(load_image(png, keep_side=100), img)
    assert np.array_equal(load_image(img, keep_side=100), img)
    small = _jpeg(tmp_path / "small.jpg", img)
    assert np.array_equal(load_image(small, keep_side=400), load_image(small))  # no f keeps 400 px


def test_a_reduced_decode_ignores_exif_orientation_as_the_full_decode_does(tmp_path):
    img = _texture(np.random.default_rng(3), 300, 400)  # landscape; orientation 6 would rotate it to portrait
    p = _jpeg(tmp_path / "rotated.jpg", img, exif_orientation=6)
    assert cv2.imread(str(p), cv2.IMREAD_COLOR).shape[:2] == (400, 300)  # OpenCV's colour decode would rotate it
    assert load_image(p).shape == (300, 400, 3)
    assert load_image(p, keep_side=150).shape == (150, 200, 3)


def test_grey_jpeg_reduced_decode_is_bgr(tmp_path):
    grey = cv2.cvtColor(_texture(np.random.default_rng(4), 300, 400), cv2.COLOR_BGR2GRAY)
    p = _jpeg(tmp_path / "grey.jpg", grey)
    out = load_image(p, keep_side=150)
    assert out.shape == (150, 200, 3) and np.array_equal(out[:, :, 0], out[:, :, 2])


def test_prepare_image_frame_is_the_behaviour_before_format_1_6(tmp_path):
    img = _texture(np.random.default_rng(5), 300, 400)
    p = _jpeg(tmp_path / "f.jpg", img)
    full = load_image(p)
    small, scale = resize_max_side(full, 150)
    got = prepare_image(p, 150, "frame")
    assert np.array_equal(got.frame, full) and np.array_equal(got.feature_image, small) and got.scale == scale
    assert got.cnn_image is got.frame
    fi = prepare_image(p, 150, "feature_image")
    assert fi.frame.shape == (150, 200, 3) and fi.feature_image.shape == small.shape == (112, 150, 3)
    assert fi.cnn_image is fi.feature_image and fi.scale == pytest.approx(150 / 200)
    with pytest.raises(FeatureConfigError, match="cnn_input 'gpu'"):
        prepare_image(p, 150, "gpu")


# ------------------------------------------------------------------ the format field
def _content(cnn_input="frame"):
    c = make_synthetic_content(n_images=20, n_clusters=2, dim=16, seed=7, branching=4, depth=2, words_per_image=10)
    c.global_config = dataclasses.replace(c.global_config, cnn_input=cnn_input)
    return c


def test_cnn_input_round_trips_and_frame_is_not_written(tmp_path):
    fi, fr = tmp_path / "fi.vfb", tmp_path / "frame.vfb"
    write_bundle(fi, _content("feature_image"), zstd_level=3)
    write_bundle(fr, _content("frame"), zstd_level=3)
    with open_bundle(fi) as b:
        assert b.global_config.cnn_input == "feature_image"
        again = tmp_path / "again.vfb"
        write_bundle(again, b.to_content(), zstd_level=3)
    assert again.read_bytes() == fi.read_bytes()
    assert BundleParts.read(fi).get_field("global_config/cnn_input") == b"feature_image"
    bp = BundleParts.read(fr)
    assert "global_config/cnn_input" not in {f.path for f in bp.fields()}  # as a 1.5 writer's
    bp.version = (1, 5)
    old = tmp_path / "old.vfb"
    bp.write(old)
    with open_bundle(old) as b:
        assert b.header.version == (1, 5) and b.global_config.cnn_input == "frame"


@pytest.mark.parametrize("value,message", [(b"feature_imagX", "cnn_input 'feature_imagX' is not one of"),
                                           (b"\xff" * 13, "not valid UTF-8")])
def test_a_crafted_cnn_input_is_refused_at_open(tmp_path, value, message):
    p = tmp_path / "fi.vfb"
    write_bundle(p, _content("feature_image"), zstd_level=3)
    bp = BundleParts.read(p)
    bp.set_field("global_config/cnn_input", value)
    bad = tmp_path / "bad.vfb"
    bp.write(bad)
    with pytest.raises(CorruptBundleError, match=message) as ei:
        open_bundle(bad)
    assert "\n" not in str(ei.value)


def test_the_writer_refuses_an_unknown_cnn_input(tmp_path):
    with pytest.raises(InvalidContentError, match="cnn_input 'gpu' is not one of"):
        write_bundle(tmp_path / "x.vfb", _content("gpu"), zstd_level=3)


# ------------------------------------------------------------------ builder and runtime agree
@pytest.fixture(scope="module")
def jpeg_gallery(tmp_path_factory):
    """6 places x 4 views, 320 x 240 JPEGs: with max_side 150 a feature_image build decodes them at 1/2."""
    root = tmp_path_factory.mktemp("jpegs")
    rng = np.random.default_rng(0)
    rows = []
    for p in range(6):
        base = _texture(rng, 170, 230)
        for v in range(4):
            dx, dy = int(rng.integers(0, 30)), int(rng.integers(0, 20))
            view = cv2.resize(base[dy:dy + 150, dx:dx + 200], (320, 240), interpolation=cv2.INTER_CUBIC)
            _jpeg(root / f"p{p}_v{v}.jpg", view)
            rows.append((f"p{p}_v{v}.jpg", f"P{p}", (float(p), float(v), 0.0), 0.0))
    csv_path = root.parent / "jpegs.csv"
    write_csv(csv_path, rows)
    return root, csv_path, rows


@pytest.mark.parametrize("cnn_input", ["feature_image", "frame"])
def test_the_runtime_describes_a_gallery_image_as_the_builder_did(tmp_path, vgg16_gem64, jpeg_gallery, cnn_input):
    root, csv_path, rows = jpeg_gallery
    out = tmp_path / "site.vfb"
    cfg = BuildConfig.preset("compact", clusters=2, branching=4, depth=2, max_features=150, max_side=150, embed_model=True,
                             zstd_level=3, cnn_input=cnn_input, self_test_queries=0, routing_self_test=0)
    build_bundle(root, out, metadata_csv=csv_path, model_path=vgg16_gem64[0], config=cfg, progress=False)
    with Index.open(out) as ix:
        with open_bundle(out) as b:
            assert b.global_config.cnn_input == cnn_input
            stored = b.image_descriptors.astype(np.float32)
            recs = b.images()
        for i in (0, len(recs) // 2, len(recs) - 1):
            f = ix.describe(str(root / recs[i].source))
            np.testing.assert_allclose(f.global_descriptor, stored[i], atol=3e-3)
            assert f.image_bgr.shape == ((120, 160, 3) if cnn_input == "feature_image" else (240, 320, 3))
            assert f.scale == pytest.approx(150 / f.image_bgr.shape[1])
            r = ix.query(str(root / recs[i].source), top_k=1, exclude=None)
            assert r.hits[0].image_id == recs[i].image_id


def test_the_builder_refuses_an_unknown_cnn_input():
    with pytest.raises(BuildError, match="unknown cnn_input 'gpu'"):
        BuildConfig.preset("compact", cnn_input="gpu").validate()


def test_inspect_shows_the_cnn_input(tmp_path, capsys):
    from vforest.format.inspect import main

    for value in ("feature_image", "frame"):
        p = tmp_path / f"{value}.vfb"
        write_bundle(p, _content(value), zstd_level=3)
        assert main([str(p)]) == 0
        assert f"cnn_input={value}\n" in capsys.readouterr().out
        assert main([str(p), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["global_config"]["cnn_input"] == value


@pytest.mark.parametrize("cut", [0.5, 0.1, 0.02])
def test_a_truncated_jpeg_decoded_reduced_is_a_clear_error_or_an_image(tmp_path, cut):
    """libjpeg's scaled decode of a cut file: OpenCV either returns what it decoded or nothing; never a cv2.error."""
    from vforest.sdk.features import ImageError

    full = _jpeg(tmp_path / "full.jpg", _texture(np.random.default_rng(6), 300, 400)).read_bytes()
    p = tmp_path / "cut.jpg"
    p.write_bytes(full[: max(200, int(len(full) * cut))])
    try:
        out = load_image(p, keep_side=150)
    except ImageError as exc:
        assert "\n" not in str(exc) and "cut.jpg" in str(exc)
    else:
        assert out.shape == (150, 200, 3) and out.dtype == np.uint8
