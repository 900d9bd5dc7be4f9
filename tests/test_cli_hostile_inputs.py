"""Every `vforest` subcommand, run as the console script runs it, through hostile inputs:
decode bombs, undecodable images, a 1 MB CSV field, an external-data model, a bundle with
absurd local-feature settings, garbage bundles, keys and recordings.  Each must exit non-zero
with exactly one clear line on stderr and no traceback; and bundle strings print escaped."""

from __future__ import annotations

import dataclasses

from vforest.format.testing import BundleParts
import json
import os
import random
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import hostile_inputs as HI
import test_sdk_helpers as H
from vforest.format import write_bundle
from vforest.sdk.cli import COMMANDS

ESC, BEL = "\x1b", "\x07"
HOSTILE_TEXT = f"{ESC}]0;pwned{BEL}{ESC}[2J\u202eroom"


@pytest.fixture(scope="module")
def w(tmp_path_factory, vgg16_gem64):
    d = tmp_path_factory.mktemp("hostile_cli")
    imgs = H.synthetic_images(8, seed=9)
    ids = [f"img{i}" for i in range(8)]
    places = [f"room{i // 4}" for i in range(8)]
    content = H.build_content(imgs, ids, places, k=2)
    good = d / "good.vfb"
    write_bundle(good, content, zstd_level=3)
    # a bundle whose strings carry terminal escapes
    evil_records = [dataclasses.replace(r, place=HOSTILE_TEXT, image_id=f"{r.image_id}{ESC}[31m") for r in content.images]
    evil = d / "escapes.vfb"
    write_bundle(evil, dataclasses.replace(content, images=evil_records, producer=f"evil{ESC}[5m{BEL}"), zstd_level=3)
    # absurd local-feature settings (uint32 max: OpenCV cannot even take it)
    huge = d / "huge_features.vfb"
    parts = BundleParts.read(good)  # the writer refuses such a bundle: craft it, checksums recomputed
    parts.set_field("local_config/max_features", 2**32 - 1)
    parts.write(huge)
    # an embedded model whose weights live in ./secret.bin
    ext_model, values = HI.external_data_onnx(H.tiny_onnx_model())
    ext = d / "external.vfb"
    md = H.model_descriptor(ext_model)
    write_bundle(ext, dataclasses.replace(content, onnx_model=ext_model, model=dataclasses.replace(content.model, onnx_sha256=md.onnx_sha256)), zstd_level=3)
    values.tofile(d / "secret.bin")
    (d / "external.onnx").write_bytes(ext_model)
    (d / "external.onnx.json").write_text(json.dumps(dataclasses.asdict(md)))
    garbage = d / "garbage.vfb"
    rng = random.Random(20240611)  # seeded: the same garbage, and so the same refusal, every run
    garbage.write_bytes(b"\x89VFB\r\n\x1a\nVFRB" + rng.randbytes(500))
    bombs = d / "bombs"
    bombs.mkdir()
    HI.png_bomb(bombs / "png_bomb.png")
    HI.jpeg_declaring(bombs / "jpeg_bomb.jpg")
    (bombs / "text.jpg").write_text("not an image")
    big_csv = d / "big.csv"
    big_csv.write_text("image,place,split\n" + f"png_bomb.png,{'x' * (1 << 20)},gallery\njpeg_bomb.jpg,b,query\n")
    big_header = d / "big_header.csv"
    big_header.write_text("image,place" + "y" * (1 << 20) + "\npng_bomb.png,a\n")
    (d / "bad.key").write_text("-----BEGIN PRIVATE KEY-----\nnot base64\n-----END PRIVATE KEY-----\n")
    (d / "garbage.rrd").write_bytes(b"RRF2" + rng.randbytes(300))
    good_img = d / "q.png"
    cv2.imwrite(str(good_img), imgs[1])
    return {"d": d, "good": good, "evil": evil, "huge": huge, "ext": ext, "garbage": garbage, "bombs": bombs,
            "big_csv": big_csv, "big_header": big_header, "model": vgg16_gem64[0], "img": good_img}


def _vforest(args: list, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("VFOREST_TRACEBACK", None)
    return subprocess.run([sys.executable, "-m", "vforest.sdk.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


# Exit statuses (sdk/cli.py, sdk/query_cli.py): 2 for a user error the command refuses (the project's
# ValueError / OSError subclasses), 1 when `vforest query` could not read some query image; 70 is the
# fallback for a library exception that leaked, which no hostile input may reach.
USER_ERROR, SOME_IMAGE_UNREADABLE, LEAKED = 2, 1, 70

# (command, arguments built from the fixture, text the one stderr line must contain, exit status)
CASES = [
    ("inspect", lambda w: [w["garbage"]], "garbage.vfb: bundle format version", USER_ERROR),
    ("inspect", lambda w: [w["bombs"]], "bombs: is a directory, not a bundle file", USER_ERROR),
    ("query", lambda w: [w["good"], w["bombs"] / "png_bomb.png"], "image too large: its PNG header declares 30000x30000 pixels",
     SOME_IMAGE_UNREADABLE),
    ("query", lambda w: [w["good"], w["bombs"] / "jpeg_bomb.jpg"], "image too large: its JPEG header declares 60000x60000 pixels",
     SOME_IMAGE_UNREADABLE),
    ("query", lambda w: [w["good"], w["bombs"] / "text.jpg"], "cannot decode image", SOME_IMAGE_UNREADABLE),
    ("query", lambda w: [w["huge"], w["img"]], "local_config: max_features=4294967295 outside 1..1048576", USER_ERROR),
    ("query", lambda w: [w["ext"], w["img"]], "the ONNX model is not self-contained", USER_ERROR),
    ("query", lambda w: [w["garbage"], w["img"]], "garbage.vfb: bundle format version", USER_ERROR),
    ("export-model", lambda w: ["--arch", "vgg16", "--random-init", "--input-size", "64", "--calibration-images",
                                w["bombs"], "-o", w["d"] / "m.onnx"], "none of the 3 calibration images could be read", USER_ERROR),
    ("build", lambda w: [w["bombs"], "--model", w["model"], "-o", w["d"] / "o.vfb", "--quiet"],
     "none of the 3 images could be used", USER_ERROR),
    ("build", lambda w: [w["bombs"], "--metadata", w["big_header"], "--model", w["model"], "-o", w["d"] / "o.vfb", "--quiet"],
     "unreadable header row: field larger than field limit", USER_ERROR),
    ("build", lambda w: [w["bombs"], "--model", w["d"] / "external.onnx", "-o", w["d"] / "o.vfb", "--quiet"],
     "the ONNX model is not self-contained", USER_ERROR),
    ("sweep", lambda w: [w["bombs"], "--model", w["model"], "-o", w["d"] / "s.png"], "none of the 3 images could be described",
     USER_ERROR),
    ("eval", lambda w: ["--dataset", w["big_csv"], "--bundle", w["good"]], "big.csv: field larger than field limit", USER_ERROR),
    ("trace", lambda w: [w["good"], w["bombs"] / "png_bomb.png", "-o", w["d"] / "t.rrd"],
     "image too large: its PNG header declares 30000x30000 pixels", USER_ERROR),
    ("trace", lambda w: [w["huge"], w["img"], "-o", w["d"] / "t2.rrd"], "local_config: max_features=4294967295 outside 1..1048576",
     USER_ERROR),
    ("view", lambda w: [w["garbage"].with_suffix(".rrd"), "--no-spawn"], "cannot read recording", USER_ERROR),
    ("keygen", lambda w: [w["d"] / "no" / "such" / "dir" / "k"], "its folder does not exist", USER_ERROR),
    ("sign", lambda w: [w["good"], "--key", w["d"] / "bad.key"], "bad.key is not an Ed25519 private key", USER_ERROR),
    ("verify", lambda w: [w["good"], "--key", w["d"] / "bad.key"], "bad.key is not an Ed25519 public key", USER_ERROR),
]


def test_every_command_is_covered():
    assert {c for c, _, _, _ in CASES} == set(COMMANDS)


@pytest.mark.parametrize("command,build_args,expect,status", CASES, ids=[f"{c}-{i}" for i, (c, _, _, _) in enumerate(CASES)])
def test_hostile_input_gives_one_clear_line_and_no_traceback(w, command, build_args, expect, status):
    args = build_args(w)
    if command in ("keygen", "sign", "verify"):
        pytest.importorskip("cryptography")
    r = _vforest([command, *args], cwd=w["d"])
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = err.splitlines()
    assert len(lines) == 1, err[-2000:]
    assert r.returncode != LEAKED, lines[0]  # a library exception escaped the command
    assert r.returncode == status, (r.returncode, r.stdout[-1000:], lines[0])
    assert expect in lines[0], lines[0]
    assert "error: " in lines[0] and "(an unexpected error" not in lines[0], lines[0]
    assert ESC not in r.stderr and BEL not in r.stderr


def test_bundle_strings_are_printed_escaped(w):
    r = _vforest(["query", w["evil"], w["img"], "--visit", "2"], cwd=w["d"])
    assert r.returncode == 0, r.stderr
    assert ESC not in r.stdout and BEL not in r.stdout and "\u202e" not in r.stdout
    assert "\\x1b]0;pwned\\x07\\x1b[2J\\u202eroom" in r.stdout and "\\x1b[31m" in r.stdout
    r = _vforest(["inspect", w["evil"]], cwd=w["d"])
    assert r.returncode == 0, r.stderr
    assert ESC not in r.stdout and BEL not in r.stdout
    assert "evil\\x1b[5m\\x07" in r.stdout
    r = _vforest(["query", w["evil"], w["img"], "--json"], cwd=w["d"])
    assert ESC not in r.stdout and json.loads(r.stdout)["results"][0]["place"] == HOSTILE_TEXT


def test_a_1mb_csv_field_is_a_bad_row_or_a_metadata_error(tmp_path):
    from vforest.builder.datasets import DatasetError, load_csv_dataset
    from vforest.builder.errors import MetadataError
    from vforest.builder.extract import read_metadata

    rows = tmp_path / "rows.csv"
    rows.write_text("image,place\na.jpg," + "x" * (1 << 20) + "\nb.jpg,p\n")
    entries, issues, _ = read_metadata(rows)
    assert [e.source for _, e in entries] == ["b.jpg"]  # the other rows are still read
    assert issues[0].kind == "bad_row" and issues[0].line == 2 and "field limit" in issues[0].message
    head = tmp_path / "head.csv"
    head.write_text("image,place" + "y" * (1 << 20) + "\n")
    with pytest.raises(MetadataError, match="header row"):
        read_metadata(head)
    with pytest.raises(DatasetError, match="field limit"):
        load_csv_dataset(rows)


def test_a_library_exception_that_escapes_is_one_line_exit_70(monkeypatch, capsys):
    """The console script's last line of defence: a foreign exception type still prints one line."""
    import vforest.format.inspect as inspect_mod
    from vforest.sdk.cli import main

    def boom(argv):
        raise cv2.error("OpenCV(5.1.0) somewhere.cpp:1: error: (-215:Assertion failed)\n> detail")

    monkeypatch.setattr(inspect_mod, "main", boom)
    assert main(["inspect", "x.vfb"]) == 70
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vforest inspect: error: cv2.error:") and "Assertion failed" in err[0]
    monkeypatch.setattr(inspect_mod, "main", lambda argv: (_ for _ in ()).throw(MemoryError()))
    assert main(["inspect", "x.vfb"]) == 2
    assert capsys.readouterr().err.strip() == "vforest inspect: error: out of memory"


def test_decoder_warnings_do_not_reach_the_terminal(w, tmp_path):
    """OpenCV logs a TIFF whose tags are out of order and decodes it: the CLI answers without that log line
    (vforest.sdk imports cv2 before the CLI runs, so OPENCV_LOG_LEVEL set then was read too late)."""
    ok, buf = cv2.imencode(".tif", cv2.imread(str(w["img"])))
    b = bytearray(buf.tobytes())
    ifd = int.from_bytes(b[4:8], "little")
    first, second = ifd + 2, ifd + 14
    b[first:first + 12], b[second:second + 12] = b[second:second + 12], b[first:first + 12]
    unsorted = tmp_path / "unsorted.tif"
    unsorted.write_bytes(bytes(b))
    assert cv2.imread(str(unsorted)) is not None
    env = {k: v for k, v in os.environ.items() if k not in ("OPENCV_LOG_LEVEL", "VFOREST_TRACEBACK")}
    r = subprocess.run([sys.executable, "-m", "vforest.sdk.cli", "query", str(w["good"]), str(unsorted)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert "you are here" in r.stdout
    assert r.stderr.strip() == "", r.stderr
    loud = subprocess.run([sys.executable, "-c", f"import cv2; cv2.imread({str(unsorted)!r})"],
                          capture_output=True, text=True, timeout=60, env=env)
    assert "TIFFReadDirectoryCheckOrder" in loud.stderr  # what the CLI keeps off the terminal
