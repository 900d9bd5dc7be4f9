"""Viewer end to end: a real build (builder.build_bundle + BuildTracer), real queries
(sdk Index.query + QueryTracer, QueryResult from a real query), ``vforest trace`` and
``vforest view``; every recording is read back with ``rerun.chunk.RrdReader``.

Images: the first 16 of ../shared/datasets/ukbench_subset when present (4 objects x 4
views), else synthetic textured images; the CNN is a tiny random-init ONNX conv net
(a real onnxruntime model, with a ModelDescriptor sidecar as ``build`` accepts).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest

pytest.importorskip("rerun")

from conftest import data_root  # noqa: E402
from rrd_recording import Recording, bar, jpeg, one, stage_timings  # noqa: E402
from vforest.viewer import BuildTracer, QueryTracer  # noqa: E402
from vforest.viewer import blueprints as bp  # noqa: E402

N_IMAGES = 16


def _tiny_onnx(seed=0) -> bytes:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w = rng.standard_normal((32, 3, 8, 8)).astype(np.float32) * 0.05
    b = rng.standard_normal(32).astype(np.float32) * 0.1
    nodes = [
        helper.make_node("Conv", ["image", "W", "B"], ["c"], strides=[8, 8], kernel_shape=[8, 8]),
        helper.make_node("Relu", ["c"], ["r"]),
        helper.make_node("AveragePool", ["r"], ["p"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Flatten", ["p"], ["descriptor"], axis=1),
    ]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 64, 64])],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", 128])],
        initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], producer_name="vforest-viewer-tests")
    model.ir_version = 8
    return model.SerializeToString()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from vforest.builder.build import BuildConfig, build_bundle
    from vforest.format.model import ModelDescriptor

    tmp = tmp_path_factory.mktemp("viewer_e2e")
    images = tmp / "images"
    images.mkdir()
    src = data_root() / "ukbench_subset"
    files = sorted(src.glob("ukbench*.jpg"))[:N_IMAGES] if src.is_dir() else []
    if len(files) == N_IMAGES:
        for f in files:
            shutil.copy(f, images / f.name)  # a temporary copy outside the repo
    else:
        rng = np.random.default_rng(0)
        for i in range(N_IMAGES):
            base = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) if i % 4 == 0 else base
            img = cv2.resize(np.roll(base, i % 4, axis=1), (640, 480), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(str(images / f"syn{i:03d}.jpg"), cv2.GaussianBlur(img, (5, 5), 0))
    onnx_bytes = _tiny_onnx()
    model = tmp / "tiny.onnx"
    model.write_bytes(onnx_bytes)
    md = ModelDescriptor("tiny-test-cnn", "random-init:seed=0", 64, (123.7, 116.3, 103.5), (58.4, 57.1, 57.4), "mac",
                         128, "fp32", hashlib.sha256(onnx_bytes).hexdigest())
    (tmp / "tiny.onnx.json").write_text(json.dumps(dataclasses.asdict(md)))
    bundle = tmp / "site.vfb"
    build_rrd = tmp / "build.rrd"
    cfg = BuildConfig(clusters=3, branching=4, depth=3, max_features=200, max_side=256, zstd_level=1)
    with BuildTracer(build_rrd, image_root=images) as tracer:
        report = build_bundle(images, bundle, model_path=model, config=cfg, progress=False, tracer=tracer)
    return {"tmp": tmp, "images": images, "bundle": bundle, "build_rrd": build_rrd, "report": report,
            "files": sorted(images.glob("*.jpg"))}


def test_build_trace_from_a_real_build(world):
    from vforest.format import open_bundle

    rec = Recording(world["build_rrd"])
    with open_bundle(world["bundle"]) as b:
        dec = b.decomposition
        sizes = np.asarray(dec.cluster_sizes)
        labels = np.array([r.cluster for r in b.images()])
        words = [b.cluster_info(c) for c in range(b.n_clusters)]
        balance, distortion = float(dec.balance), float(dec.distortion)
    ts = "build_step"
    np.testing.assert_array_equal(bar(one(list(rec.values(bp.B_SIZES, "BarChart:values", ts).values()))), sizes)
    pts = one(list(rec.values(bp.B_DESCRIPTORS, "Points2D:positions", ts).values()))
    cls = one(list(rec.values(bp.B_DESCRIPTORS, "Points2D:class_ids", ts).values()))
    assert len(pts) == N_IMAGES and sorted(cls) == sorted(labels.tolist())
    assert one(one(list(rec.values(f"{bp.B_METRICS}/balance", "Scalars:scalars", ts).values()))
               ) == pytest.approx(balance)
    assert one(one(list(rec.values(f"{bp.B_METRICS}/distortion", "Scalars:scalars", ts).values()))
               ) == pytest.approx(distortion, rel=1e-6)
    wp = bar(one(list(rec.values(bp.B_WORDS, "BarChart:values", ts).values())))
    np.testing.assert_array_equal(wp, [w.n_words for w in words])  # each cluster's vocabulary, as the bundle records it
    mosaics = [e for e in rec.entities if e.startswith(f"/{bp.B_THUMBS}/") and e.endswith("/mosaic")]
    assert len(mosaics) == len(sizes)  # one per cluster, from the real source files
    stages = bar(one(list(rec.values(bp.B_STAGE_TIMINGS, "BarChart:values", ts).values())))
    assert len(stages) >= 3 and (stages >= 0).all()


def test_real_queries_trace(world):
    from vforest.sdk import Index

    files = world["files"]
    seen = []

    class Tee:
        """Keeps what Index.query handed to the tracer, then forwards it."""

        def __init__(self, inner):
            self.inner = inner

        def log_query(self, image_bgr, result, **kw):
            seen.append((image_bgr.shape, result, kw["keypoints"].copy(), np.array(kw["centroid_similarity"])))
            return self.inner.log_query(image_bgr, result, **kw)

    from vforest.sdk import QueryTracer as TracerProtocol

    out = world["tmp"] / "q.rrd"
    with Index.open(world["bundle"]) as index, QueryTracer(out, image_root=world["images"], top_k=3) as tracer:
        assert isinstance(tracer, TracerProtocol) and isinstance(tracer.with_truth("x"), TracerProtocol)
        places = {r.source: r.place for r in index.images}
        results = []
        for i, f in enumerate(files[:4]):
            truth = places[f.name] if i != 3 else "elsewhere"
            results.append(index.query(str(f), top_k=3, visit=2,
                                       tracer=Tee(tracer.with_truth(truth, label=f.name))))
        n_clusters = index.n_clusters
    rec = Recording(out)
    assert len(seen) == 4
    sims = rec.values(bp.Q_SIMILARITY, "BarChart:values")
    for i, (shape, res, kps, sim) in enumerate(seen):
        assert res is results[i]
        np.testing.assert_allclose(bar(sims[i]), sim, rtol=1e-6)
        assert len(sim) == n_clusters and int(np.argmax(sim)) == res.clusters_visited[0]
        mask = bar(rec.values(bp.Q_VISITED, "BarChart:values")[i])
        assert set(np.flatnonzero(mask)) == set(res.clusters_visited)
        assert stage_timings(rec)[i] == pytest.approx(res.timings_ms)
        np.testing.assert_allclose(bar(rec.values(bp.Q_HIT_SCORES, "BarChart:values")[i]),
                                   [h.score for h in res.hits], rtol=1e-6)
        pos = np.array(rec.values(bp.Q_KEYPOINTS, "Points2D:positions")[i])
        scale = min(1.0, 320 / max(shape[:2]))
        assert len(pos) == len(kps) == res.n_keypoints > 0
        np.testing.assert_allclose(pos, kps[:, :2] * scale, rtol=1e-4, atol=1e-3)
        img = jpeg(rec.values(bp.Q_IMAGE, "EncodedImage:blob")[i])
        assert max(img.shape[:2]) == min(320, max(shape[:2]))
        # thumbnails come from the bundle's source files under image_root
        for r, hit in enumerate(res.hits):
            th = jpeg(rec.values(f"{bp.Q_HITS}/{r}/thumbnail", "EncodedImage:blob")[i])
            want = cv2.imread(str(world["images"] / hit.source))
            assert max(th.shape[:2]) == 160 and th.shape[1] / th.shape[0] == pytest.approx(
                want.shape[1] / want.shape[0], rel=0.02)
        pred = one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[i])
        assert f"# {res.place}" in pred and f"{res.confidence:.3f}" in pred and files[i].name in pred
    # a database image finds itself first: correct; the bogus truth is marked wrong
    assert results[0].hits[0].source == files[0].name
    correct = {k: one(v) for k, v in rec.values(f"{bp.Q_METRICS}/correct", "Scalars:scalars").items()}
    assert correct[3] == 0.0 and correct[0] == float(results[0].place == places[files[0].name])
    assert "WRONG" in one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[3])


def test_query_batch_with_tracer_and_overhead_free_default(world):
    from vforest.sdk import Index

    out = world["tmp"] / "batch.rrd"
    files = [str(f) for f in world["files"][:6]]
    with Index.open(world["bundle"]) as index:
        plain = index.query_batch(files, workers=2, top_k=2)
        with QueryTracer(out) as tracer:
            traced = index.query_batch(files, workers=2, top_k=2, tracer=tracer)
    assert [r.hits for r in plain] == [r.hits for r in traced]  # tracing changes no answer
    rec = Recording(out)
    assert sorted(rec.values(bp.Q_SIMILARITY, "BarChart:values")) == list(range(6))
    got = sorted(bar(v).tolist() for v in rec.values(bp.Q_HIT_SCORES, "BarChart:values").values())
    assert got == sorted([h.score for h in r.hits] for r in traced)


def test_vforest_trace_and_view_cli(world, capsys, monkeypatch):
    from vforest.sdk.cli import main as vforest_main

    monkeypatch.delenv("DISPLAY", raising=False)
    out = world["tmp"] / "cli.rrd"
    files = [str(f) for f in world["files"][:2]]
    bad = world["tmp"] / "bad.jpg"
    bad.write_bytes(b"not an image")
    rc = vforest_main(["trace", str(world["bundle"]), *files, str(bad), "-o", str(out),
                       "--image-root", str(world["images"]), "--top-k", "2", "--visit", "2"])
    cap = capsys.readouterr()
    assert rc == 1  # one image failed, the others were traced
    assert "bad.jpg: error:" in cap.err and f"wrote {out}: 2 queries" in cap.out and "KiB per query" in cap.out
    rec = Recording(out)
    assert sorted(rec.values(bp.Q_SIMILARITY, "BarChart:values")) == [0, 1]
    assert any(e.endswith("/thumbnail") for e in rec.entities)
    assert "ukbench" in one(rec.values(bp.Q_LOG, "TextLog:text")[0]) or "syn" in one(rec.values(bp.Q_LOG, "TextLog:text")[0])
    assert vforest_main(["view", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 queries" in text and "not opening a viewer" in text and f"rerun {out}" in text
    # a missing bundle is our error, not a traceback
    assert vforest_main(["trace", str(world["tmp"] / "none.vfb"), files[0], "-o", str(out)]) == 2
    assert "vforest trace: error:" in capsys.readouterr().err


def test_rerun_itself_verifies_the_recordings(world):
    """`rerun rrd verify` (the viewer's own loader) accepts the build and query traces."""
    import subprocess

    from vforest.viewer.cli import find_viewer

    viewer = find_viewer()  # rerun-sdk (the [viewer] extra, imported above) ships the viewer: `python -m rerun` at least
    assert viewer is not None
    q = world["tmp"] / "verify_q.rrd"
    with QueryTracer(q) as tr:
        tr.log_query(cv2.imread(str(world["files"][0])), None)  # tolerated: no result at all
    proc = subprocess.run([*viewer, "rrd", "verify", str(world["build_rrd"]), str(q)], capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    assert "2 files verified without error" in proc.stdout + proc.stderr
    bad = world["tmp"] / "trunc.rrd"
    bad.write_bytes(world["build_rrd"].read_bytes()[:200])
    proc = subprocess.run([*viewer, "rrd", "verify", str(bad)], capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode != 0  # the check can fail
