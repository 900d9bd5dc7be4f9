"""CSV and sidecar intake: only CSV line ends split records, duplicate header columns and non-object
or deeply nested sidecars are refused, and the eval CSV checks heading as the build does."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import pytest

from vforest.builder import datasets as D
from vforest.builder.errors import MetadataError, ModelFileError
from vforest.builder.extract import load_model, model_descriptor_from_dict, read_metadata
from vforest.format.model import ModelDescriptor

# Characters str.splitlines() breaks at but a CSV record does not.  The readers keep control
# characters in places (tests/test_cli_hostile_inputs.py shows an ESC place escaped on output), so
# a place holding one stays whole.
NON_CSV_LINE_BREAKS = ["\u2028", "\u2029", "\x85", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e"]


def _write(tmp_path: Path, text: str, name: str = "m.csv") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8"))  # bytes: no newline translation
    return p


@pytest.mark.parametrize("quoted", [False, True], ids=["unquoted", "quoted"])
@pytest.mark.parametrize("sep", NON_CSV_LINE_BREAKS, ids=[f"U+{ord(c):04X}" for c in NON_CSV_LINE_BREAKS])
def test_build_csv_keeps_a_place_with_a_unicode_line_break_whole(tmp_path, sep, quoted):
    place = f"a{sep}b"
    cell = f'"{place}"' if quoted else place
    rows, issues, held = read_metadata(_write(tmp_path, f"image,place\nx.jpg,{cell}\ny.jpg,c\n"))
    assert not issues and not held
    assert [(line, e.source, e.place) for line, e in rows] == [(2, "x.jpg", place), (3, "y.jpg", "c")]


def test_build_csv_still_splits_at_csv_line_ends(tmp_path):
    rows, issues, _ = read_metadata(_write(tmp_path, "image,place\r\nx.jpg,a\ry.jpg,b\nz.jpg,c\r\n"))
    assert not issues
    assert [(e.source, e.place) for _, e in rows] == [("x.jpg", "a"), ("y.jpg", "b"), ("z.jpg", "c")]


@pytest.mark.parametrize("quoted", [False, True], ids=["unquoted", "quoted"])
@pytest.mark.parametrize("sep", ["\u2028", "\x85"], ids=["U+2028", "U+0085"])
def test_eval_csv_keeps_a_place_with_a_unicode_line_break_whole(tmp_path, sep, quoted):
    place = f"a{sep}b"
    cell = f'"{place}"' if quoted else place
    ds = D.load_csv_dataset(_write(tmp_path, f"image,place,split\nx.jpg,{cell},gallery\ny.jpg,{cell},query\n"))
    assert [g.place for g in ds.gallery] == [place] and [q.place for q in ds.queries] == [place]


@pytest.mark.parametrize("header, column", [
    ("image,image,place,place", "image"),
    ("image,place, Place ,x,y,z", "Place"),
    ("IMAGE,place,Image", "Image"),
])
def test_build_csv_refuses_duplicate_columns(tmp_path, header, column):
    p = _write(tmp_path, f"{header}\n" + ",".join(["a.jpg"] * len(header.split(","))) + "\n")
    with pytest.raises(MetadataError, match=f"column '{column}' appears twice in the header") as e:
        read_metadata(p)
    assert "\n" not in str(e.value)


def test_build_csv_allows_repeated_empty_header_names(tmp_path):
    rows, issues, _ = read_metadata(_write(tmp_path, "image,place,,\nx.jpg,a,,\n"))
    assert not issues and [(e.source, e.place) for _, e in rows] == [("x.jpg", "a")]


@pytest.mark.parametrize("header, column", [
    ("image,place,split,place", "place"),
    ("image,place,split,Split", "Split"),
])
def test_eval_csv_refuses_duplicate_columns(tmp_path, header, column):
    p = _write(tmp_path, f"{header}\nx.jpg,a,gallery,b\ny.jpg,a,query,b\n")
    with pytest.raises(D.DatasetError, match=f"column '{column}' appears twice in the header") as e:
        D.load_csv_dataset(p)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("value", ["nan", "NaN", "1e400", "-inf"])
def test_eval_csv_refuses_a_non_finite_heading(tmp_path, value):
    p = _write(tmp_path, f"image,place,split,heading\nx.jpg,a,gallery,{value}\ny.jpg,a,query,0\n")
    with pytest.raises(D.DatasetError, match=f"m.csv:2: column 'heading' must be finite, got '{value}'"):
        D.load_csv_dataset(p)


def test_eval_csv_heading_empty_number_and_text(tmp_path):
    ds = D.load_csv_dataset(_write(tmp_path, "image,place,split,heading\nx.jpg,a,gallery, 90 \ny.jpg,a,query,\n"))
    assert ds.gallery[0].heading == 90.0 and ds.queries[0].heading is None
    p = _write(tmp_path, "image,place,split,heading\nx.jpg,a,gallery,north\ny.jpg,a,query,0\n")
    with pytest.raises(D.DatasetError, match="m.csv:2: column 'heading' is not a number: 'north'"):
        D.load_csv_dataset(p)


def test_eval_csv_refuses_nul_bytes_as_the_build_does(tmp_path):
    p = _write(tmp_path, "image,place,split\nx.jpg,a\x00b,gallery\ny.jpg,a,query\n")
    with pytest.raises(MetadataError, match="NUL bytes"):
        read_metadata(p)
    with pytest.raises(D.DatasetError, match="NUL bytes"):
        D.load_csv_dataset(p)


@pytest.mark.parametrize("text, match", [
    ("[]", "expected a JSON object, got list"),
    ('"x"', "expected a JSON object, got str"),
    ("3", "expected a JSON object, got int"),
    ("[" * 2000 + "]" * 2000, "maximum recursion depth"),
    ('{"a":' * 2000 + "{}" + "}" * 2000, "maximum recursion depth"),
], ids=["list", "string", "number", "nested-list-2000", "nested-object-2000"])
def test_sidecar_that_is_not_a_usable_json_object_is_refused(tmp_path, text, match):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not an onnx file")  # no embedded descriptor: the sidecar is read
    sidecar = tmp_path / "m.onnx.json"
    sidecar.write_text(text)
    with pytest.raises(ModelFileError, match=match) as e:
        load_model(model)
    assert f"ModelDescriptor sidecar {sidecar} is invalid" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("value", [[], "x", None])
def test_model_descriptor_from_dict_refuses_a_non_object(value):
    with pytest.raises(ModelFileError, match="expected a JSON object"):
        model_descriptor_from_dict(value)


@pytest.mark.parametrize("wrap", [False, True], ids=["top-level", "under-model"])
def test_sidecar_json_object_still_gives_the_descriptor(tmp_path, wrap):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not an onnx file")
    sha = hashlib.sha256(model.read_bytes()).hexdigest()
    md = ModelDescriptor("tiny", "random-init:seed=0", 64, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), "mac", 8, "fp32", sha)
    doc = dataclasses.asdict(md)
    (tmp_path / "m.onnx.json").write_text(json.dumps({"model": doc} if wrap else doc))
    data, got = load_model(model)
    assert data == b"not an onnx file" and got == md
