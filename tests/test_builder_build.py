"""End-to-end builds with a real (random-init, 64 px) VGG16 ONNX model, real SIFT, real bundles on disk."""

from __future__ import annotations

import csv
import json
import os
import shutil
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from vforest.builder.build import BuildConfig, BuildReport, build_bundle, main as build_main
from vforest.builder.errors import BuildError, MetadataError, ModelFileError
from vforest.format import open_bundle
from vforest.sdk.cnn import GlobalDescriber

N_PLACES = 6
VIEWS = 4


def _texture(rng: np.random.Generator, h: int = 150, w: int = 200) -> np.ndarray:
    img = np.zeros((h, w), np.float32)
    for scale in (4, 8, 16, 32):
        small = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * (scale / 16.0)
    img = (img - img.min()) / (np.ptp(img) + 1e-6) * 255
    out = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    for _ in range(12):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.rectangle(out, (x, y), (x + int(rng.integers(8, 40)), y + int(rng.integers(8, 40))), c, -1)
        else:
            cv2.circle(out, (x, y), int(rng.integers(4, 20)), c, -1)
    return out


def make_dataset(root: Path, seed: int = 0) -> list[tuple[str, str, tuple[float, float, float], float]]:
    """N_PLACES places x VIEWS views (shifted crops of one texture). Returns CSV rows."""
    rng = np.random.default_rng(seed)
    rows = []
    (root / "sub").mkdir(parents=True, exist_ok=True)
    for p in range(N_PLACES):
        base = _texture(rng, 170, 230)
        for v in range(VIEWS):
            dx, dy = int(rng.integers(0, 30)), int(rng.integers(0, 20))
            view = base[dy : dy + 150, dx : dx + 200]
            name = f"place{p}_view{v}.png" if p % 2 == 0 else f"sub/place{p}_view{v}.jpg"
            cv2.imwrite(str(root / name), view)
            rows.append((name, f"P{p}", (float(p), float(v), 0.5), float(10 * v)))
    return rows


def write_csv(path: Path, rows, extra_rows=()):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place", "x", "y", "z", "heading"])
        for name, place, (x, y, z), h in rows:
            w.writerow([name, place, x, y, z, h])
        for r in extra_rows:
            w.writerow(r)


@pytest.fixture(scope="session")
def vgg_model(vgg16_gem64) -> Path:
    """A real random-init VGG16 (GeM, 64 px input, fp32): the session's shared export (conftest)."""
    return vgg16_gem64[0]


@pytest.fixture(scope="session")
def synth_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("images")
    rows = make_dataset(root)
    csv_path = root.parent / "meta.csv"
    write_csv(csv_path, rows)
    return root, csv_path, rows


def fast_config(**kw) -> BuildConfig:
    base = dict(clusters=3, branching=4, depth=2, max_features=150, max_side=200, embed_model=False, zstd_level=3)
    base.update(kw)
    preset = base.pop("preset", "compact")
    return BuildConfig.preset(preset, **base)


@pytest.fixture(scope="session")
def built(tmp_path_factory, vgg_model, synth_dataset):
    root, csv_path, rows = synth_dataset
    out = tmp_path_factory.mktemp("bundle") / "site.vfb"
    report = build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(embed_model=True), progress=False)
    return out, report


def test_bundle_opens_and_clusters_partition_images(built, synth_dataset):
    out, report = built
    _, _, rows = synth_dataset
    assert isinstance(report, BuildReport)
    assert report.n_images == len(rows) and not report.skipped
    with open_bundle(out) as b:
        b.verify()
        assert b.n_images == len(rows) and b.n_clusters == 3
        starts = [b.cluster_info(c).image_start for c in range(3)]
        counts = [b.cluster_info(c).image_count for c in range(3)]
        assert starts[0] == 0 and all(starts[c] + counts[c] == starts[c + 1] for c in range(2))
        assert starts[2] + counts[2] == b.n_images
        assert counts == list(b.decomposition.cluster_sizes) == report.cluster_sizes
        recs = b.images()
        for c in range(3):
            assert all(recs[i].cluster == c for i in range(starts[c], starts[c] + counts[c]))
            cl = b.cluster(c)
            assert cl.image_start == starts[c] and cl.image_count == counts[c]
        assert sorted(r.source for r in recs) == sorted(r[0] for r in rows)
        by_src = {r[0]: r for r in rows}
        for r in recs:
            name, place, pos, heading = by_src[r.source]
            assert r.place == place and r.image_id == os.path.splitext(name)[0]
            assert r.position == pytest.approx(pos) and r.heading == pytest.approx(heading)
        d = b.image_descriptors
        assert d.dtype == np.float16 and d.shape == (len(rows), b.global_config.dim)
        assert b.decomposition.centroids.shape == (3, b.global_config.dim)
        assert b.global_config.distance == "l2" and b.global_config.l2_normalize
        assert b.onnx_model_bytes() is not None
        assert b.model.onnx_sha256 == report.model["onnx_sha256"]
        assert report.words_per_tree == [b.cluster_info(c).n_words for c in range(3)]
        rep = json.loads(b.build_report_json)
        assert rep["decomposition"]["k"] == 3 and "stages" not in rep and "seconds" not in json.dumps(rep)


def test_stored_descriptors_equal_what_the_sdk_computes(built, synth_dataset, vgg_model):
    """The builder's whitening + normalisation must be exactly the runtime's (GlobalDescriber.finalize)."""
    out, _ = built
    root, _, _ = synth_dataset
    with open_bundle(out) as b:
        desc = GlobalDescriber(b.onnx_model_bytes(), b.model, b.global_config, threads=1)
        for i in (0, b.n_images // 2, b.n_images - 1):
            rec = b.image(i)
            got = desc.describe(str(root / rec.source))
            np.testing.assert_allclose(got, b.image_descriptors[i].astype(np.float32), atol=3e-3)
            # and each image sits in the cluster of its nearest centroid (L2 k-means)
            c = b.decomposition.centroids
            assert int(np.argmin(((c - b.image_descriptors[i].astype(np.float32)) ** 2).sum(1))) == rec.cluster


def test_build_is_byte_identical_and_worker_count_independent(tmp_path, vgg_model, synth_dataset, built):
    root, csv_path, _ = synth_dataset
    out1, _ = built
    out2 = tmp_path / "again.vfb"
    build_bundle(root, out2, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(embed_model=True, workers=2), progress=False)
    assert out1.read_bytes() == out2.read_bytes()


def test_source_date_epoch_sets_created(tmp_path, vgg_model, synth_dataset, monkeypatch):
    root, csv_path, _ = synth_dataset
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    out = tmp_path / "s.vfb"
    build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(clusters=2), progress=False)
    with open_bundle(out) as b:
        assert b.created_unix == 1700000000
        assert b.onnx_model_bytes() is None  # embed_model=False


def test_k1_flat_baseline_and_no_csv(tmp_path, vgg_model, synth_dataset):
    root, _, rows = synth_dataset
    out = tmp_path / "flat.vfb"
    rep = build_bundle(root, out, model_path=vgg_model, config=fast_config(clusters=1), progress=False)
    assert rep.k == 1 and rep.balance == 1.0
    with open_bundle(out) as b:
        assert b.n_clusters == 1
        info = b.cluster_info(0)
        assert (info.image_start, info.image_count) == (0, len(rows))
        # without a CSV every image is its own place
        assert all(r.place == r.image_id for r in b.images())
        assert all(r.position is None for r in b.images())


def test_paper_preset_is_l1_without_whitening(tmp_path, vgg_model, synth_dataset):
    root, csv_path, _ = synth_dataset
    out = tmp_path / "paper.vfb"
    rep = build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(preset="paper", clusters=2), progress=False)
    with open_bundle(out) as b:
        g = b.global_config
        assert (g.preset, g.distance, g.l2_normalize, g.whitening_matrix) == ("paper", "l1", False, None)
        assert g.dim == b.model.output_dim and b.decomposition.distance == "l1"
        assert b.decomposition.algorithm == "kmeans"
    assert any("flatten" in n for n in rep.notes)  # this test model pools with GeM


@pytest.fixture()
def bad_dataset(tmp_path, synth_dataset):
    """The synthetic set plus every kind of bad input."""
    src, _, rows = synth_dataset
    root = tmp_path / "imgs"
    shutil.copytree(src, root)
    good = (root / rows[0][0]).read_bytes()
    (root / "truncated.jpg").write_bytes((root / "sub" / "place1_view0.jpg").read_bytes()[:200])
    (root / "empty.png").write_bytes(b"")
    (root / "notanimage.jpg").write_text("hello, I am text")
    cv2.imwrite(str(root / "blank.png"), np.full((120, 160, 3), 128, np.uint8))  # no SIFT keypoints
    (root / "dup.png").write_bytes(good)
    (root / "dup.jpg").write_bytes(good)  # same id "dup"
    (root / "README.txt").write_text("not an image, ignored")
    extra = [
        ["truncated.jpg", "X", "", "", "", ""],
        ["empty.png", "X", "", "", "", ""],
        ["notanimage.jpg", "X", "", "", "", ""],
        ["blank.png", "BLANK", "", "", "", ""],
        ["dup.png", "D", "", "", "", ""],
        ["dup.jpg", "D", "", "", "", ""],
        ["missing.jpg", "X", "", "", "", ""],
        [rows[1][0], "again", "", "", "", ""],  # duplicate row
        ["sub/place3_view3.jpg", "X", "not-a-number", "1", "2", ""],  # bad row
    ]
    csv_path = tmp_path / "meta.csv"
    good = [r for r in rows[2:] if r[0] != "sub/place3_view3.jpg"]
    write_csv(csv_path, good, extra_rows=[[r[0], r[1], *r[2], r[3]] for r in rows[:2]] + extra)
    return root, csv_path, rows


def test_bad_inputs_are_skipped_and_reported(tmp_path, vgg_model, bad_dataset):
    root, csv_path, rows = bad_dataset
    out = tmp_path / "bad.vfb"
    rep = build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(), progress=False)
    kinds = {(i.kind, i.file) for i in rep.skipped}
    assert ("unreadable", "truncated.jpg") in kinds
    assert ("unreadable", "notanimage.jpg") in kinds
    assert ("empty_file", "empty.png") in kinds
    assert ("missing_file", "missing.jpg") in kinds
    assert ("duplicate_id", "dup.png") in kinds or ("duplicate_id", "dup.jpg") in kinds
    assert ("duplicate_id", rows[1][0]) in kinds
    assert any(i.kind == "bad_row" and i.line is not None for i in rep.skipped)
    assert [(i.kind, i.file) for i in rep.warnings] == [("no_keypoints", "blank.png")]
    with open_bundle(out) as b:
        recs = {r.source: r for r in b.images()}
        assert "blank.png" in recs and "truncated.jpg" not in recs and "missing.jpg" not in recs
        # the blank image has an empty bag of words but a global descriptor
        i = [r.source for r in b.images()].index("blank.png")
        assert np.isfinite(b.image_descriptors[i].astype(np.float32)).all()
        assert recs[rows[1][0]].place == rows[1][1]  # first row wins
        assert "sub/place3_view3" not in {r.image_id for r in recs.values()}  # bad row skipped
        stored = json.loads(b.build_report_json)
    assert {s["file"] for s in stored["skipped"]} >= {"truncated.jpg", "empty.png", "missing.jpg"}
    assert stored["warnings"][0]["kind"] == "no_keypoints"
    assert rep.n_unlisted == 1 and rep.n_non_image == 1  # the bad row's file; README.txt


def test_strict_stops_and_leaves_no_file(tmp_path, vgg_model, bad_dataset):
    root, csv_path, _ = bad_dataset
    out = tmp_path / "strict.vfb"
    with pytest.raises(BuildError, match="--strict"):
        build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(strict=True), progress=False)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".strict.vfb")]


def test_clear_errors(tmp_path, vgg_model, synth_dataset):
    root, csv_path, rows = synth_dataset
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BuildError, match="nothing to build"):
        build_bundle(empty, tmp_path / "e.vfb", model_path=vgg_model, config=fast_config(), progress=False)
    with pytest.raises(BuildError, match="larger than the number of usable images"):
        build_bundle(root, tmp_path / "k.vfb", model_path=vgg_model, config=fast_config(clusters=len(rows) + 1), progress=False)
    bad_header = tmp_path / "h.csv"
    bad_header.write_text("file,label\na.png,x\n")
    with pytest.raises(MetadataError, match=r"header \['file', 'label'\] lacks column\(s\) image, place; expected a header row"):
        build_bundle(root, tmp_path / "h.vfb", metadata_csv=bad_header, model_path=vgg_model, config=fast_config(), progress=False)
    junk_model = tmp_path / "junk.onnx"
    junk_model.write_bytes(b"not onnx at all")
    with pytest.raises(ModelFileError, match=r"junk\.onnx: cannot load the ONNX model \(corrupt or not an ONNX file\)"):
        build_bundle(root, tmp_path / "m.vfb", model_path=junk_model, config=fast_config(), progress=False)
    with pytest.raises(BuildError, match="branching"):
        build_bundle(root, tmp_path / "b.vfb", model_path=vgg_model, config=fast_config(branching=1), progress=False)
    with pytest.raises(BuildError, match="unknown preset"):
        BuildConfig.preset("huge")
    assert not list(tmp_path.glob("*.vfb"))


def test_existing_bundle_survives_a_failed_build(tmp_path, vgg_model, synth_dataset, built):
    root, csv_path, rows = synth_dataset
    out = tmp_path / "keep.vfb"
    shutil.copy(built[0], out)
    before = out.read_bytes()
    with pytest.raises(BuildError):
        build_bundle(root, out, model_path=vgg_model, config=fast_config(clusters=len(rows) + 5), progress=False)
    assert out.read_bytes() == before


def test_cli_build_and_report(tmp_path, vgg_model, synth_dataset, capsys):
    from vforest.sdk.cli import main as vforest

    root, csv_path, rows = synth_dataset
    out, rep = tmp_path / "cli.vfb", tmp_path / "report.json"
    rc = vforest([
        "build", str(root), "--metadata", str(csv_path), "--model", str(vgg_model), "-o", str(out),
        "--clusters", "2", "--algorithm", "minibatch", "--branching", "4", "--depth", "2", "--max-features", "100",
        "--max-side", "200", "--features", "rootsift", "--no-rootsift", "--no-embed-model", "--seed", "5", "--report", str(rep), "--zstd-level", "3",
    ])
    assert rc == 0
    text = capsys.readouterr().out
    assert "clusters    k=2" in text and "words/tree" in text and "stages" in text
    r = json.loads(rep.read_text())
    assert r["config"]["algorithm"] == "minibatch" and r["config"]["rootsift"] is False and r["config"]["seed"] == 5
    assert r["inputs"]["images"] == len(rows) and r["bundle_bytes"] == out.stat().st_size
    # the build fits the router, indexes its guests, then verification on held-out gallery frames, then writes again
    assert set(r["stages"]) == {"inputs", "extract", "global", "decompose", "vocabulary", "fit_routing", "redundancy",
                                "write", "fit_verification", "write_verified"}
    with open_bundle(out) as b:
        assert b.local_config.rootsift is False and b.local_config.max_features == 100
        assert b.decomposition.algorithm == "minibatch" and b.decomposition.seed == 5
    # errors come out as one line, exit 2
    rc = vforest(["build", str(root), "--model", str(vgg_model), "-o", str(tmp_path / "x.vfb"), "--clusters", "999"])
    assert rc == 2
    assert "error: --clusters 999 is larger" in capsys.readouterr().err


def test_cli_sweep_writes_png_and_json(tmp_path, vgg_model, synth_dataset):
    from vforest.sdk.cli import main as vforest

    root, csv_path, rows = synth_dataset
    png = tmp_path / "sweep.png"
    rc = vforest(["sweep", str(root), "--model", str(vgg_model), "--k-min", "2", "--k-max", "6", "-o", str(png), "--quiet"])
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(png.with_suffix(".json").read_text())
    assert data["n_images"] == len(rows) and data["ks"] == [2, 3, 4, 5, 6]
    assert {p["algorithm"] for p in data["points"]} == {"kmeans", "kmeans++", "minibatch"}
    assert len(data["points"]) == 15
    assert all(0 < p["balance"] <= 1 and p["distortion"] >= 0 for p in data["points"])
    assert set(data["auto_k"]) == {"kmeans", "kmeans++", "minibatch"}
    assert all("reach" not in p for p in data["points"])  # no places without a CSV: every image its own place
    # with places, every k gets its routing self-check and auto picks by it
    png2 = tmp_path / "sweep_places.png"
    rc = vforest(["sweep", str(root), "--model", str(vgg_model), "--metadata", str(csv_path), "--k-min", "2", "--k-max", "4",
                  "--algorithms", "kmeans++", "-o", str(png2), "--quiet"])
    assert rc == 0
    data = json.loads(png2.with_suffix(".json").read_text())
    assert all(0 <= p["reach"]["reach_at_1"] <= 1 and p["reach"]["mean_images_auto"] > 0 for p in data["points"])
    assert "fewest images searched" in data["auto_k"]["kmeans++"]["rule"]


@pytest.mark.slow
def test_ukbench_subset_build(tmp_path, vgg_model, ukbench_dir):
    out = tmp_path / "uk.vfb"
    rep = build_bundle(ukbench_dir, out, model_path=vgg_model, config=fast_config(clusters=4, max_side=200, max_features=100), progress=False)
    assert rep.n_images == 56 and rep.n_non_image >= 1  # SOURCE.txt
    with open_bundle(out) as b:
        assert b.n_images == 56 and sum(b.cluster_info(c).image_count for c in range(4)) == 56


def test_cli_trace_writes_a_rerun_recording(tmp_path, vgg_model, synth_dataset):
    pytest.importorskip("rerun", reason="rerun-sdk (vforest[viewer]) not installed")
    from vforest.sdk.cli import main as vforest

    from rrd_recording import Recording, bar

    root, csv_path, rows = synth_dataset
    rrd = tmp_path / "build.rrd"
    rc = vforest([
        "build", str(root), "--model", str(vgg_model), "-o", str(tmp_path / "t.vfb"), "--clusters", "2",
        "--branching", "4", "--depth", "2", "--max-features", "80", "--max-side", "200", "--no-embed-model",
        "--zstd-level", "3", "--trace", str(rrd), "--quiet",
    ])
    assert rc == 0
    rec = Recording(rrd)
    assert [r.application_id for r in rec.recordings] == ["vforest-build"]
    assert {"/build/cluster_sizes", "/build/words_per_tree", "/build/descriptors_pca", "/build/summary"} <= rec.entities
    with open_bundle(tmp_path / "t.vfb") as b:
        sizes = [b.cluster_info(c).image_count for c in range(b.n_clusters)]
        n_images = b.n_images
    assert len(sizes) == 2
    (cell,) = rec.values("build/cluster_sizes", "BarChart:values", "build_step").values()
    np.testing.assert_array_equal(bar(cell), sizes)  # the bundle's two clusters, as built
    (pts,) = rec.values("build/descriptors_pca", "Points2D:positions", "build_step").values()
    assert len(pts) == n_images == sum(sizes)


def test_a_build_interrupted_after_its_first_write_publishes_nothing(tmp_path, vgg_model, synth_dataset, monkeypatch):
    """The verification fit runs on a bundle already written once; an interrupt there must leave no bundle at the
    output path (it would lack its fitted model) and keep an old one unchanged."""
    import vforest.builder.build as B

    root, csv_path, _ = synth_dataset
    out = tmp_path / "out" / "site.vfb"
    out.parent.mkdir()
    out.write_bytes(b"the previous bundle")
    seen = []

    def interrupted(path, *args, **kwargs):
        seen.append(path.is_file() and path != out)  # the first bundle exists, but elsewhere
        raise KeyboardInterrupt

    monkeypatch.setattr(B, "_fit_verification", interrupted)
    with pytest.raises(KeyboardInterrupt):
        B.build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, progress=False,
                       config=B.BuildConfig(clusters=2, branching=4, depth=2, zstd_level=3))
    assert seen == [True]
    assert out.read_bytes() == b"the previous bundle" and list(out.parent.iterdir()) == [out]


_INTERRUPTING_WRITER = textwrap.dedent('''
    import contextlib, os, signal, sys, time
    import vforest.format.writer as writer
    from vforest.sdk import cli

    real_atomic_output = writer.atomic_output

    @contextlib.contextmanager
    def interrupted_output(target, **kwargs):
        """The bundle writer's atomic output, interrupted by a real SIGINT once its temporary file holds bytes."""
        with real_atomic_output(target, **kwargs) as f:
            f.write(b"the first bytes of a bundle")
            f.flush()
            folder = os.path.dirname(os.path.abspath(target))
            with open(os.environ["SEEN_AT_SIGINT"], "w") as fh:
                fh.write("\\n".join(sorted(os.listdir(folder))))
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)  # the handler raises KeyboardInterrupt long before this ends
            yield f

    writer.atomic_output = interrupted_output
    sys.argv = ["vforest", *sys.argv[1:]]
    cli.run()
''')


def test_interrupted_build_leaves_no_partial_bundle(tmp_path, vgg_model, synth_dataset):
    """Interrupted by SIGINT while the bundle is being written (a real signal, raised by the process itself once the
    writer's temporary file exists, so nothing hangs on timing): the console script says so in one line, ends by
    SIGINT, and neither the output path nor any temporary file is left."""
    import signal
    import subprocess
    import sys

    root, csv_path, _ = synth_dataset
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "int.vfb"
    script = tmp_path / "interrupting_build.py"
    script.write_text(_INTERRUPTING_WRITER)
    seen = tmp_path / "seen_at_sigint.txt"
    proc = subprocess.run(
        [sys.executable, str(script), "build", str(root), "--model", str(vgg_model), "-o", str(out),
         "--clusters", "2", "--branching", "4", "--depth", "2", "--quiet"],
        capture_output=True, env=dict(os.environ, SEEN_AT_SIGINT=str(seen)), timeout=300,
    )
    err = proc.stderr.decode()
    # the signal came while a temporary file (and only that) existed beside the output
    at_sigint = seen.read_text().splitlines()
    assert len(at_sigint) == 1 and at_sigint[0].startswith(".") and at_sigint[0].endswith(".tmp"), at_sigint
    # the console entry point ends an interrupted command by SIGINT (shell status 130), see sdk/cli.run
    assert proc.returncode == -signal.SIGINT, err[-500:]
    assert err.strip().splitlines()[-1] == "vforest build: interrupted"
    assert "Traceback" not in err
    assert list(out_dir.iterdir()) == []  # neither the bundle nor a temp file


def test_split_column_builds_the_gallery_only(tmp_path, vgg_model, synth_dataset):
    root, _, rows = synth_dataset
    csv_path = tmp_path / "places.csv"
    held = {rows[0][0], rows[5][0]}
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place", "split"])
        for name, place, _, _ in rows:
            w.writerow([name, place, "query" if name in held else "gallery"])
    out = tmp_path / "g.vfb"
    rep = build_bundle(root, out, metadata_csv=csv_path, model_path=vgg_model, config=fast_config(clusters=2),
                       progress=False)
    assert rep.n_held_back == 2 and rep.n_unlisted == 0 and rep.n_images == len(rows) - 2
    assert "2 held back (split=query)" in rep.summary()
    with open_bundle(out) as b:
        assert {r.source for r in b.images()} == {r[0] for r in rows} - held
        assert json.loads(b.build_report_json)["inputs"]["held_back"] == 2


def test_default_features_are_orb_and_the_paper_preset_keeps_sift():
    # ORB is the default because it is the more accurate at equal latency budget (README, query_budget.md)
    assert BuildConfig().local_config().kind == "orb"
    assert BuildConfig.preset("compact").local_config().descriptor_layout == "bits-u8"
    paper = BuildConfig.preset("paper").local_config()
    assert (paper.kind, paper.rootsift, paper.descriptor_layout) == ("sift", True, "float32")
    assert BuildConfig.preset("paper", features="orb").local_config().kind == "orb"
