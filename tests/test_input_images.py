"""Hostile images: decode bombs refused from the header before OpenCV allocates, every decoder
failure an ImageError, float input outside [0, 1] refused, `vforest build` skipping bombs, and thin,
tiny or odd-typed images answered by bundles of both local-feature kinds."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

import hostile_inputs as HI
from vforest.sdk.features import MAX_IMAGE_PIXELS, ImageError, ImageTooLargeError, decode_image, load_image
from vforest.sdk.image_header import ImageHeaderError, read_image_header

FORMATS = (".jpg", ".png", ".bmp", ".tif", ".webp", ".ppm", ".pgm")


@pytest.fixture(scope="module")
def bombs(tmp_path_factory):
    d = tmp_path_factory.mktemp("bombs")
    return {"png": HI.png_bomb(d / "bomb.png"), "jpg": HI.jpeg_declaring(d / "bomb.jpg")}


def _load_in_child(path: Path, limit_bytes: int = 3 << 30) -> dict:
    """load_image in a fresh interpreter under an address-space limit; its outcome and peak RSS (VmHWM)."""
    code = textwrap.dedent(f"""
        import json, resource, sys
        resource.setrlimit(resource.RLIMIT_AS, ({limit_bytes}, {limit_bytes}))
        from vforest.sdk.features import load_image
        try:
            load_image({str(path)!r})
            out = {{"error": None}}
        except BaseException as exc:
            out = {{"error": type(exc).__name__, "message": str(exc)}}
        # VmHWM: this process image's peak RSS (ru_maxrss would carry the forking parent's over exec)
        hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:"))
        out["maxrss_mb"] = int(hwm.split()[1]) / 1024
        print(json.dumps(out))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_png_bomb_is_refused_from_its_header_with_low_memory(bombs):
    path = bombs["png"]
    assert path.stat().st_size < 3 << 20  # 2.6 MB on disk, 2.7 GB decoded
    out = _load_in_child(path)
    assert out["error"] == "ImageTooLargeError", out
    assert "30000x30000" in out["message"] and "PNG header" in out["message"]
    assert out["maxrss_mb"] < 300, out  # the decoder never allocated the 2.7 GB image


def test_jpeg_declaring_60000_squared_is_an_image_error(bombs):
    out = _load_in_child(bombs["jpg"])
    assert out["error"] == "ImageTooLargeError", out
    assert "60000x60000" in out["message"] and out["maxrss_mb"] < 300
    with pytest.raises(ImageTooLargeError):
        decode_image(bombs["jpg"].read_bytes())


@pytest.mark.parametrize("ext", FORMATS)
def test_header_dimensions_agree_with_opencv(ext):
    rng = np.random.default_rng(1)
    for h, w, c in ((37, 53, 3), (20, 31, 1), (9, 300, 3)):
        img = (rng.random((h, w, c)) * 255).astype(np.uint8)
        if c == 1 or ext == ".pgm":
            img = img[:, :, 0]
        if ext == ".ppm" and img.ndim == 2:
            continue
        ok, buf = cv2.imencode(ext, img)
        assert ok
        hd = read_image_header(buf)
        dec = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        assert (hd.width, hd.height) == (dec.shape[1], dec.shape[0]) == (w, h)
        assert load_image_bytes_roundtrip(buf).shape == (h, w, 3)


def load_image_bytes_roundtrip(buf: np.ndarray) -> np.ndarray:
    from vforest.sdk.features import _to_bgr8

    return _to_bgr8(decode_image(buf), "test")


@pytest.mark.parametrize("ext", FORMATS)
def test_every_format_header_enforces_the_pixel_limit(ext, tmp_path):
    """Rewrite each format's declared size beyond the limit: refused before decoding."""
    ok, buf = cv2.imencode(ext, np.full((16, 16, 3) if ext != ".pgm" else (16, 16), 100, np.uint8))
    b = bytearray(buf.tobytes())
    big = 20000  # 20000 x 20000 = 400 M pixels
    if ext == ".png":
        b[16:24] = big.to_bytes(4, "big") * 2
    elif ext == ".jpg":
        b = bytearray(HI.jpeg_declaring(tmp_path / "j.jpg", big, big).read_bytes())
    elif ext == ".bmp":
        b[18:26] = big.to_bytes(4, "little") * 2
    elif ext == ".webp":
        # VP8L / VP8 / VP8X: rebuild as a VP8X canvas of big x big
        payload = bytes(4) + (big - 1).to_bytes(3, "little") * 2
        b = bytearray(b"RIFF" + (4 + 8 + len(payload)).to_bytes(4, "little") + b"WEBPVP8X"
                      + len(payload).to_bytes(4, "little") + payload + bytes(16))
    elif ext in (".ppm", ".pgm"):
        b = bytearray(f"P{6 if ext == '.ppm' else 5}\n# comment\n{big} {big}\n255\n".encode()) + bytes(64)
    elif ext == ".tif":
        raw = bytes(b)  # patch ImageWidth / ImageLength of IFD0 (little-endian, as OpenCV writes it)
        ifd = int.from_bytes(raw[4:8], "little")
        n = int.from_bytes(raw[ifd:ifd + 2], "little")
        for k in range(n):
            p = ifd + 2 + 12 * k
            tag = int.from_bytes(raw[p:p + 2], "little")
            if tag in (256, 257):
                b[p + 2:p + 4] = (4).to_bytes(2, "little")  # LONG
                b[p + 8:p + 12] = big.to_bytes(4, "little")
    with pytest.raises(ImageTooLargeError, match=f"{big}x{big}"):
        decode_image(bytes(b))
    assert big * big > MAX_IMAGE_PIXELS


@pytest.mark.parametrize("big_first", [True, False])
def test_a_tiff_that_repeats_its_size_tag_is_refused(big_first):
    """Decoders disagree on which copy of a repeated tag wins, so a repeated ImageWidth could hide a bomb."""
    ok, buf = cv2.imencode(".tif", np.zeros((16, 16), np.uint8))
    b = bytearray(buf.tobytes())
    ifd = int.from_bytes(b[4:8], "little")
    entries = [ifd + 2 + 12 * k for k in range(int.from_bytes(b[ifd:ifd + 2], "little"))]
    width = next(p for p in entries if int.from_bytes(b[p:p + 2], "little") == 256)
    other = next(p for p in entries if int.from_bytes(b[p:p + 2], "little") not in (256, 257, 258, 273, 277, 279))
    b[other:other + 12] = b[width:width + 12]  # a second ImageWidth entry
    big = width if big_first else other
    b[big + 2:big + 4] = (4).to_bytes(2, "little")  # LONG
    b[big + 4:big + 8] = (1).to_bytes(4, "little")
    b[big + 8:big + 12] = (30000).to_bytes(4, "little")
    with pytest.raises(ImageHeaderError, match="TIFF directory repeats tag 256"):
        read_image_header(bytes(b))
    with pytest.raises(ImageError, match="repeats tag 256"):
        decode_image(bytes(b))


def test_damaged_headers_never_escape_as_foreign_errors():
    """Truncations and byte mutations of every format: an ImageError or a decoded image, nothing else."""
    rng = np.random.default_rng(7)
    img = (rng.random((24, 32, 3)) * 255).astype(np.uint8)
    cases = 0
    for ext in FORMATS:
        ok, buf = cv2.imencode(ext, img if ext != ".pgm" else img[:, :, 0])
        good = buf.tobytes()
        for _ in range(40):
            b = bytearray(good)
            if rng.random() < 0.4:
                b = b[: int(rng.integers(0, min(len(b), 200)))]
            else:
                for _ in range(int(rng.integers(1, 6))):
                    i = int(rng.integers(0, min(len(b), 120)))
                    b[i] = int(rng.integers(0, 256))
            cases += 1
            try:
                out = decode_image(bytes(b) if b else b"\x00")
            except ImageError:
                continue
            assert out.size > 0 and out.shape[0] * out.shape[1] <= MAX_IMAGE_PIXELS
    assert cases == 40 * len(FORMATS)


def test_unsupported_and_garbage_files(tmp_path):
    gif = tmp_path / "a.gif"
    gif.write_bytes(b"GIF89a" + bytes(40))
    for p, data in ((gif, None), (tmp_path / "t.jpg", b"\xff\xd8\xff\xe0\x00\x10JFIF"), (tmp_path / "n.png", b"\x89PNG\r\n\x1a\n")):
        if data is not None:
            p.write_bytes(data)
        with pytest.raises(ImageError, match="cannot decode image"):
            load_image(p)
    with pytest.raises(ImageHeaderError):
        read_image_header(b"P6\n#" + b"x" * 100)


def test_float_images_outside_unit_range_are_refused():
    grey = np.full((40, 50, 3), 0.5, np.float32)
    out = load_image(grey)
    assert out.dtype == np.uint8 and int(out[0, 0, 0]) == 128
    assert load_image(np.ones((8, 8), np.float64)).max() == 255
    for bad in (grey * 255.0, grey - 1.0, np.full((8, 8), 1.0001, np.float32)):
        with pytest.raises(ImageError, match=r"float image values must be in \[0, 1\]"):
            load_image(bad)


def test_build_skips_and_lists_bombs(tmp_path, bombs, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle
    import test_sdk_helpers as H

    model_path, _ = vgg16_gem64
    root = tmp_path / "imgs"
    root.mkdir()
    for i, im in enumerate(H.synthetic_images(8, seed=2)):
        cv2.imwrite(str(root / f"good{i}.jpg"), im)
    (root / "bomb_png.png").write_bytes(bombs["png"].read_bytes())
    (root / "bomb_jpg.jpg").write_bytes(bombs["jpg"].read_bytes())
    out = tmp_path / "site.vfb"
    cfg = BuildConfig.preset("compact", clusters=2, branching=4, depth=2, max_features=200)
    report = build_bundle(root, out, model_path=model_path, config=cfg, progress=False)
    assert out.is_file() and report.n_images == 8
    skipped = {i.file: i for i in report.skipped}
    assert set(skipped) == {"bomb_png.png", "bomb_jpg.jpg"}
    assert all(i.kind == "too_large" for i in skipped.values()), report.skipped
    assert "30000x30000" in skipped["bomb_png.png"].message
    assert "skipped     [too_large] bomb_jpg.jpg" in report.summary()


DEGENERATE = {  # name -> image array handed to Index.query
    "1x1": np.full((1, 1, 3), 200, np.uint8),
    "1x640": np.random.default_rng(1).integers(0, 256, (1, 640, 3), dtype=np.uint8),
    "640x1": np.random.default_rng(2).integers(0, 256, (640, 1, 3), dtype=np.uint8),
    "3x4000 (640x1 once resized)": np.random.default_rng(3).integers(0, 256, (3, 4000, 3), dtype=np.uint8),
    "2x2 grey": np.full((2, 2), 7, np.uint8),
    "black 64x64": np.zeros((64, 64, 3), np.uint8),
    "rgba 40x30": np.random.default_rng(4).integers(0, 256, (40, 30, 4), dtype=np.uint8),
    "uint16 48x48": np.random.default_rng(5).integers(0, 65536, (48, 48, 3), dtype=np.uint16),
    "float 33x17": np.random.default_rng(6).random((33, 17, 3)).astype(np.float32),
}


@pytest.fixture(scope="module", params=["sift", "orb"])
def queryable_bundle(request, tmp_path_factory):
    from vforest.format import write_bundle
    from vforest.format.testing import make_queryable_content

    p = tmp_path_factory.mktemp(f"degenerate_{request.param}") / "site.vfb"
    write_bundle(p, make_queryable_content(n_images=20, n_clusters=2, dim=8, seed=21, branching=4, depth=3,
                                           words_per_image=20, routing=True, local_kind=request.param), zstd_level=3)
    return p


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_images_get_an_answer_from_either_kind_of_bundle(queryable_bundle, name):
    """Thin, tiny, flat, 4-channel, 16-bit and float images: the SDK answers (from the global descriptor where no
    local feature fits); nothing raises from inside OpenCV (ORB raised on a 1-pixel-high image)."""
    from vforest.sdk import Index

    with Index.open(queryable_bundle, threads=1) as index:
        result = index.query(DEGENERATE[name], top_k=3)
    assert result.hits and result.place is not None
    assert result.n_keypoints >= 0 and (result.n_keypoints > 0 or result.used_global_only)


@pytest.mark.parametrize("bad", [np.zeros((0, 5, 3), np.uint8), np.zeros((4, 4, 2), np.uint8), np.zeros((3, 3, 3), np.int64)])
def test_images_no_extractor_can_take_are_one_image_error(queryable_bundle, bad):
    from vforest.sdk import Index

    with Index.open(queryable_bundle, threads=1) as index, pytest.raises(ImageError):
        index.query(bad)
