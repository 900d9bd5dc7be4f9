"""`vforest build` never overwrites its inputs, publishes nothing when it fails (the report included), and says in
plain words what it trimmed, what it could not fit and where bag-of-words cannot rank.

Builds use the session's random-init VGG16 export and the synthetic dataset of test_builder_build."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from test_builder_build import fast_config, synth_dataset, vgg_model  # noqa: F401  (fixtures)
from vforest.builder.build import BuildConfig, build_bundle
from vforest.builder.errors import BuildError
from vforest.builder.extract import identical_images, read_metadata
from vforest.builder.fit_depth import MAX_WORDS_PER_TREE, candidate_depths, choose_depth
from vforest.format import open_bundle
from vforest.format.validate import MAX_BRANCHING, MAX_IMAGE_STRING_BYTES
from vforest.sdk import Index
from vforest.sdk.cli import main as vforest


def _digests(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def work(tmp_path, synth_dataset, vgg_model):
    """A folder holding copies of the inputs: images (three places), meta.csv, model.onnx and its sidecar."""
    src, _, rows = synth_dataset
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    keep = [r for r in rows if r[1] in ("P0", "P2", "P4")]  # the .png images, at the folder's top
    for name, *_ in keep:
        shutil.copy(src / name, imgs / name)
    with open(tmp_path / "meta.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place"])
        w.writerows([name, place] for name, place, _, _ in keep)
    shutil.copy(vgg_model, tmp_path / "model.onnx")
    (tmp_path / "model.json").write_text("{}")  # a sidecar: an input of the build too
    (tmp_path / "adir").mkdir()
    return tmp_path, keep


@pytest.mark.parametrize("extra, names", [
    (["-o", "meta.csv"], ("output meta.csv", "the metadata CSV")),
    (["-o", "./meta.csv"], ("output meta.csv", "the metadata CSV")),
    (["-o", "imgs/place0_view0.png"], ("output imgs/place0_view0.png", "image folder imgs")),
    (["-o", "imgs/new.jpg"], ("output imgs/new.jpg", "image folder imgs")),
    (["-o", "model.onnx"], ("output model.onnx", "the model model.onnx")),
    (["-o", "model.json"], ("output model.json", "the model's sidecar model.json")),
    (["-o", "adir/x.vfb", "--report", "meta.csv"], ("report meta.csv", "the metadata CSV")),
    (["-o", "adir/x.vfb", "--report", "adir/x.vfb"], ("output adir/x.vfb", "report adir/x.vfb")),
    (["-o", "adir/x.vfb", "--report", "adir/../adir/x.vfb"], ("output adir/x.vfb", "report adir/../adir/x.vfb")),
    (["-o", "adir/x.vfb", "--report", "nofolder/r.json"], ("report", "nofolder/r.json", "folder does not exist")),
    (["-o", "adir/x.vfb", "--report", "adir"], ("report", "adir", "is a directory")),
    (["-o", "adir"], ("output", "adir", "is a directory")),
    (["-o", "adir/x.vfb", "--feature-cache", "meta.csv"], ("feature cache meta.csv", "not a folder")),
    (["-o", "adir/x.vfb", "--feature-cache", "adir/x.vfb"], ("output adir/x.vfb", "feature cache adir/x.vfb")),
    (["-o", "adir/x.vfb", "--trace", "meta.csv"], ("trace meta.csv", "the metadata CSV")),
])
def test_an_output_that_would_replace_an_input_or_another_output_is_refused_before_any_work(
        work, monkeypatch, capsys, extra, names):
    folder, _ = work
    monkeypatch.chdir(folder)
    before = _digests(folder)
    rc = vforest(["build", "imgs", "--metadata", "meta.csv", "--model", "model.onnx", "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("vforest build: error: ")
    assert all(n in err for n in names), err
    assert ".tmp" not in err and "Traceback" not in err
    assert _digests(folder) == before  # nothing changed, nothing added (no feature cache, no temporary file)
    assert sorted(p.name for p in folder.iterdir()) == ["adir", "imgs", "meta.csv", "model.json", "model.onnx"]


def test_the_api_refuses_an_output_that_is_an_input(work):
    folder, _ = work
    with pytest.raises(BuildError, match="output .*meta.csv is the metadata CSV"):
        build_bundle(folder / "imgs", folder / "meta.csv", metadata_csv=folder / "meta.csv",
                     model_path=folder / "model.onnx", config=fast_config(clusters=1), progress=False)
    with pytest.raises(BuildError, match="report .*model.onnx is the model"):
        build_bundle(folder / "imgs", folder / "x.vfb", metadata_csv=folder / "meta.csv", model_path=folder / "model.onnx",
                     report_path=folder / "model.onnx", config=fast_config(clusters=1), progress=False)
    assert not (folder / "x.vfb").exists()


def test_a_report_that_fails_to_write_leaves_the_old_bundle_and_no_report(work, monkeypatch):
    import vforest.format.atomic as atomic

    folder, _ = work
    out, rep = folder / "adir" / "site.vfb", folder / "adir" / "r.json"
    out.write_bytes(b"the previous bundle")
    real = atomic.write_atomic

    def disk_full(target, data, **kw):
        if Path(target) == rep:
            raise OSError(28, f"cannot write {target}: No space left on device")
        return real(target, data, **kw)

    monkeypatch.setattr(atomic, "write_atomic", disk_full)
    with pytest.raises(OSError, match="No space left"):
        build_bundle(folder / "imgs", out, metadata_csv=folder / "meta.csv", model_path=folder / "model.onnx",
                     report_path=rep, config=fast_config(clusters=1), progress=False)
    assert out.read_bytes() == b"the previous bundle"
    assert sorted(p.name for p in out.parent.iterdir()) == ["site.vfb"]  # no report, no temporary files

    monkeypatch.setattr(atomic, "write_atomic", real)
    report = build_bundle(folder / "imgs", out, metadata_csv=folder / "meta.csv", model_path=folder / "model.onnx",
                          report_path=rep, config=fast_config(clusters=1), progress=False)
    stored = json.loads(rep.read_text())
    assert stored["bundle_bytes"] == out.stat().st_size == report.bundle_bytes
    assert stored["out_path"] == str(out) and "write" in stored["stages"]


def test_trimmed_and_merged_place_names_are_reported(tmp_path):
    meta = tmp_path / "m.csv"
    meta.write_text("image,place\na.jpg, padded \nb.jpg,padded\nc.jpg, padded \nd.jpg,\tlone\ne.jpg,plain\nf.jpg, held \n",
                    encoding="utf-8")
    rows, issues, _ = read_metadata(meta)
    assert [e.place for _, e in rows] == ["padded", "padded", "padded", "lone", "plain", "held"]
    got = [(i.kind, i.line) for i in issues]
    assert got == [("places_merged", 2), ("place_trimmed", 2), ("place_trimmed", 5), ("place_trimmed", 7)]
    merged = issues[0].message
    assert "' padded ' and 'padded'" in merged and "all 3 rows are the one place 'padded'" in merged
    assert "place ' padded ' has leading or trailing spaces: read as 'padded' (2 rows)" == issues[1].message


def test_a_place_over_the_format_limit_is_refused_when_the_csv_is_read(tmp_path):
    meta = tmp_path / "m.csv"
    long = "é" * (MAX_IMAGE_STRING_BYTES // 2 + 1)  # 2 bytes each in UTF-8
    meta.write_text(f"image,place\na.jpg,{long}\nb.jpg,ok\n", encoding="utf-8")
    rows, issues, _ = read_metadata(meta)
    assert [e.source for _, e in rows] == ["b.jpg"]
    assert [(i.kind, i.line) for i in issues] == [("bad_row", 2)]
    assert f"place is {2 * len(long)} bytes of UTF-8, over the bundle's limit of {MAX_IMAGE_STRING_BYTES}" in issues[0].message


def test_every_row_held_back_says_so(work):
    folder, keep = work
    meta = folder / "q.csv"
    meta.write_text("image,place,split\n" + "".join(f"{n},{p},query\n" for n, p, *_ in keep))
    with pytest.raises(BuildError, match=rf"every image the metadata CSV lists \({len(keep)}\) is held back as a query"):
        build_bundle(folder / "imgs", folder / "x.vfb", metadata_csv=meta, model_path=folder / "model.onnx",
                     config=fast_config(clusters=1), progress=False)


def test_byte_identical_images_of_different_places_are_found(work):
    folder, keep = work
    shutil.copy(folder / "imgs" / keep[0][0], folder / "imgs" / "copy.png")
    from vforest.builder.extract import ImageEntry

    entries = [ImageEntry(n, n, p) for n, p, *_ in keep] + [ImageEntry("copy.png", "copy", "elsewhere")]
    pairs = identical_images(folder / "imgs", entries)
    assert [(e.source, o.source) for e, o in pairs] == [("copy.png", keep[0][0])]
    assert identical_images(folder / "imgs", entries[:-1] + [ImageEntry("copy.png", "copy", keep[0][1])]) == []


def test_branching_is_checked_against_the_format_limit_up_front(capsys):
    with pytest.raises(BuildError, match=rf"branching must be an integer in 2\.\.{MAX_BRANCHING}"):
        BuildConfig(branching=MAX_BRANCHING + 36, depth=3).validate()
    # refused before the (missing) image folder is even looked at
    rc = vforest(["build", "/nonexistent/images", "--model", "m.onnx", "-o", "/nonexistent/x.vfb",
                  "--branching", "100", "--depth", "3"])
    assert rc == 2 and "branching must be an integer in 2..64" in capsys.readouterr().err


def test_depth_auto_tries_only_depths_that_fit():
    assert candidate_depths("bits-u8", 10) == (4, 5)
    assert candidate_depths("bits-u8", 30) == (4,)  # 30**5 is over the limit
    assert candidate_depths("bits-u8", 64) == ()
    BuildConfig(branching=30).validate()  # depth auto: only depth 4 is tried
    with pytest.raises(BuildError, match=r"--depth auto: at branching 64 depths 4, 5 all give over 4,000,000 words per "
                                         r"tree; give --depth 3 or less"):
        BuildConfig(branching=64).validate()
    with pytest.raises(BuildError, match=r"at branching 64 depth 4 gives over"):
        BuildConfig(branching=64, features="rootsift").validate()
    BuildConfig(branching=64, depth=3).validate()
    assert 64 ** 3 <= MAX_WORDS_PER_TREE < 64 ** 4

    from vforest.builder.extract import local_feature_config

    rng = np.random.default_rng(0)
    desc = [rng.integers(0, 256, (40, 32), dtype=np.uint8) for _ in range(4)]
    depth, rep = choose_depth(desc, ["a", "a", "b", "b"], [0, 2], local_config=local_feature_config(BuildConfig(branching=30)),
                              branching=30, seed=0, max_train_descriptors=1000)
    assert depth == 4 and rep["candidates"] == [4] and "depth 5 would give over 4,000,000 words" in rep["rule"]


def test_bow_blind_clusters_are_named():
    from vforest.builder.vocabulary import bow_blind_reason, build_cluster_index, train_vocabulary_tree

    rng = np.random.default_rng(0)
    a, b = rng.random((60, 8), np.float32), rng.random((60, 8), np.float32) + 3
    tree = train_vocabulary_tree(np.concatenate([a, b]), 4, 2, seed=0)
    assert bow_blind_reason(build_cluster_index(tree, [a], 0)) == "holds one image"
    assert bow_blind_reason(build_cluster_index(tree, [a, a.copy()], 0)) == "has every visual word in all of its images"
    assert bow_blind_reason(build_cluster_index(tree, [a, b], 0)) is None


def test_a_gallery_without_two_images_of_a_place_says_no_auto_rule_was_fitted(work, capsys):
    """Every image its own place (one written with spaces), two words per tree: nothing to fit "auto" visiting on,
    and every word in every image, so bag-of-words cannot rank."""
    folder, keep = work
    meta = folder / "solo.csv"
    meta.write_text("image,place\n" + "".join(f"{n},{' solo ' if i == 0 else n}\n" for i, (n, *_) in enumerate(keep)))
    out, rep = folder / "adir" / "solo.vfb", folder / "adir" / "solo.json"
    rc = vforest(["build", str(folder / "imgs"), "--metadata", str(meta), "--model", str(folder / "model.onnx"),
                  "-o", str(out), "--report", str(rep), "--clusters", "3", "--branching", "2", "--depth", "1",
                  "--max-features", "150", "--max-side", "200", "--no-embed-model", "--zstd-level", "3"])
    text = capsys.readouterr().out
    assert rc == 0
    routing = next(line for line in text.splitlines() if line.startswith("routing"))
    assert "best 1048576" not in routing
    assert ('auto: no rule fitted (no held-out frame has another image of its place to fit on), so "auto" visits the 3 '
            'nearest cluster(s)') in routing
    assert "warning     [place_trimmed]" in text and "' solo '" in text
    stored = json.loads(rep.read_text())
    assert stored["routing"]["auto_fitted"] is False
    blind = [n for n in stored["notes"] if n.startswith("bag-of-words cannot rank the images of cluster")]
    assert blind and all(f"note        {n}" in text for n in blind)
    with Index.open(out, model_path=folder / "model.onnx", threads=1) as index:
        res = index.query(str(folder / "imgs" / keep[1][0]))
        assert "no fitted auto rule" in res.visit_reason
    with open_bundle(out) as b:
        assert "solo" in {r.place for r in b.images()}
