"""Input discovery and metadata CSV parsing (no model needed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vforest.builder.errors import MetadataError
from vforest.builder.extract import collect_inputs, image_id_of, read_metadata, scan_images


def _img(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))


def test_scan_is_recursive_sorted_and_ignores_other_files(tmp_path):
    for name in ("b.png", "a/z.jpg", "a/b.JPG", "c.txt", ".hidden.png", ".git/x.png"):
        _img(tmp_path / name) if name.lower().endswith(("png", "jpg")) else (tmp_path / name).write_text("x")
    files, other = scan_images(tmp_path)
    assert files == ["a/b.JPG", "a/z.jpg", "b.png"]
    assert other == 1
    assert image_id_of("a/b.JPG") == "a/b"


def test_metadata_columns_order_bom_and_extras(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("\ufeffHeading,Place,image,z,y,x,notes\n90,hall,a.png,3,2,1,whatever\n,hall,b.png,,,,\n", encoding="utf-8")
    rows, issues, held = read_metadata(p)
    assert not issues and not held
    (l1, a), (l2, b) = rows
    assert (l1, a.source, a.place, a.position, a.heading) == (2, "a.png", "hall", (1.0, 2.0, 3.0), 90.0)
    assert (b.position, b.heading) == (None, None)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("image,label\n", "place"),
        ("image,place,x,y\na.png,p,1,2\n", "x,y,z"),
    ],
)
def test_bad_headers_are_errors(tmp_path, text, match):
    p = tmp_path / "m.csv"
    p.write_text(text)
    with pytest.raises(MetadataError, match=match):
        read_metadata(p)


def test_bad_rows_are_reported_with_line_numbers(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("image,place,x,y,z,heading\n"
                 "a.png,p,1,2,3,0\n"
                 "b.png,,1,2,3,0\n"          # empty place
                 "c.png,p,1,,3,0\n"          # partial xyz
                 "d.png,p,1,2,3,north\n"     # bad heading
                 "/etc/e.png,p,,,,\n"        # absolute
                 "../f.png,p,,,,\n"          # escapes the folder
                 "g.png,p,inf,0,0,\n")       # not finite
    rows, issues, _ = read_metadata(p)
    assert [e.source for _, e in rows] == ["a.png"]
    assert [i.line for i in issues] == [3, 4, 5, 6, 7, 8]
    assert all(i.kind == "bad_row" for i in issues)
    assert "heading" in issues[2].message and "relative" in issues[3].message


def test_collect_inputs_missing_duplicate_unlisted(tmp_path):
    imgs = tmp_path / "imgs"
    for n in ("a.png", "b.png", "c.png", "c.jpg"):
        _img(imgs / n)
    (imgs / "notes.md").write_text("x")
    p = tmp_path / "m.csv"
    p.write_text("image,place\na.png,p\nmissing.png,p\na.png,q\nc.png,r\nc.jpg,r\nnotes.md,p\n")
    s = collect_inputs(imgs, p)
    assert [e.source for e in s.entries] == ["a.png", "c.jpg"]  # sorted; c.png loses the id "c" to c.jpg
    kinds = sorted((i.kind, i.file) for i in s.issues)
    assert kinds == [("duplicate_id", "a.png"), ("duplicate_id", "c.png"), ("missing_file", "missing.png"), ("missing_file", "notes.md")]
    assert s.n_unlisted == 1  # b.png
    # the report goes into the bundle: no issue names the folder (the same inputs elsewhere give the same bytes)
    assert all(str(imgs) not in i.message and str(tmp_path) not in i.message for i in s.issues)
    with pytest.raises(MetadataError, match="not found"):
        collect_inputs(tmp_path / "nope")
    with pytest.raises(MetadataError, match="not found"):
        collect_inputs(imgs, tmp_path / "nope.csv")


def test_split_column_holds_query_rows_back(tmp_path):
    # the generic evaluation CSV (image,place,split) builds its gallery as is
    imgs = tmp_path / "imgs"
    for n in ("g1.png", "g2.png", "q1.png", "q2.png", "x.png"):
        _img(imgs / n)
    p = tmp_path / "m.csv"
    p.write_text("image,place,split\ng1.png,hall,gallery\nq1.png,hall,query\ng2.png,deck,\nq2.png,deck,QUERY\n"
                 "x.png,deck,validation\n")
    rows, issues, held = read_metadata(p)
    assert [e.source for _, e in rows] == ["g1.png", "g2.png"]
    assert held == ["q1.png", "q2.png"]
    assert [(i.kind, i.line) for i in issues] == [("bad_row", 6)] and "split" in issues[0].message
    s = collect_inputs(imgs, p)
    assert [e.source for e in s.entries] == ["g1.png", "g2.png"]
    assert s.n_held_back == 2 and s.n_unlisted == 1  # x.png (bad row); held-back rows are listed, just not built


def test_a_csv_name_in_another_unicode_normal_form_finds_its_file(tmp_path):
    """A folder copied from macOS holds "café" decomposed (NFD); a CSV typed elsewhere spells it composed (NFC)."""
    import unicodedata

    imgs = tmp_path / "imgs"
    nfd, nfc = unicodedata.normalize("NFD", "café_1.png"), unicodedata.normalize("NFC", "café_1.png")
    assert nfd != nfc
    _img(imgs / nfd)
    _img(imgs / "b.png")
    p = tmp_path / "m.csv"
    p.write_text(f"image,place\n{nfc},cafe\nb.png,hall\n", encoding="utf-8")
    s = collect_inputs(imgs, p)
    assert [e.source for e in s.entries] == sorted([nfd, "b.png"]) and s.issues == [] and s.n_unlisted == 0
    assert (imgs / s.entries[[e.source for e in s.entries].index(nfd)].source).is_file()


@pytest.mark.parametrize("value", ["abc", "1.5e9", "-1"])
def test_a_malformed_source_date_epoch_is_refused(monkeypatch, value):
    from vforest.builder.errors import BuildError
    from vforest.builder.report import env_source_date_epoch

    monkeypatch.setenv("SOURCE_DATE_EPOCH", value)
    with pytest.raises(BuildError, match="SOURCE_DATE_EPOCH must be"):
        env_source_date_epoch()
    monkeypatch.setenv("SOURCE_DATE_EPOCH", " 1700000000 ")
    assert env_source_date_epoch() == 1700000000
