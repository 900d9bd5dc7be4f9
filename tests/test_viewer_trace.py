"""Viewer: query / build traces are real Rerun recordings, read back with Rerun's own API.

Every test writes a .rrd with the tracers and reads it with ``rerun.chunk.RrdReader``,
asserting entity paths and the logged values (bar chart = similarities, scalars =
timings, hit scores, thumbnails, ...), not only that a file exists.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rrd_recording import Recording, bar, jpeg, one, stage_timings  # noqa: E402,F401  (shared by other test files)

from vforest.sdk.result import Hit, QueryResult, StageTimings  # noqa: E402
from vforest.viewer import BuildTracer, QueryTracer, TraceError  # noqa: E402
from vforest.viewer import blueprints as bp  # noqa: E402
from vforest.viewer import cli as vcli  # noqa: E402


# ---- synthetic but real inputs ---------------------------------------------------------
def _textured(h, w, seed):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    return cv2.GaussianBlur(img, (3, 3), 0)


@pytest.fixture()
def gallery(tmp_path):
    root = tmp_path / "gallery"
    (root / "deck3").mkdir(parents=True)
    sources = []
    for i in range(6):
        src = f"deck3/img{i}.jpg"
        cv2.imwrite(str(root / src), _textured(480, 640, i))
        sources.append(src)
    return root, sources


def _result(i, sources, *, n_hits=3, budget=False, place="deck 3", positions=False):
    hits = tuple(
        Hit(rank=r + 1, image_index=(i + r) % len(sources), image_id=f"img{(i + r) % len(sources)}",
            place=place if r % 2 == 0 else "deck 4", score=1.5 - 0.25 * r - 0.01 * i, cluster=r % 2,
            source=sources[(i + r) % len(sources)], position=(1.0, 2.0, float(r)) if positions else None)
        for r in range(n_hits)
    )
    return QueryResult(
        hits=hits, place=place, confidence=0.61 + 0.1 * i, clusters_visited=(1, 0) if i % 2 else (0,),
        budget_exhausted=budget, used_global_only=False, global_only_reason=None,
        timings=StageTimings(decode_resize=1.0 + i, cnn=20.0 + i, local_features=8.5, routing=0.1, descent=0.7,
                             scoring=0.4, merge=0.2, total=31.0 + 2 * i),
        metric="l1", n_keypoints=40,
    )


# ---- query traces ----------------------------------------------------------------------
def test_query_trace_values_round_trip(tmp_path, gallery):
    root, sources = gallery
    out = tmp_path / "q.rrd"
    sims = [np.array([0.9, 0.2, -0.3], np.float32), np.array([0.1, 0.8, 0.05], np.float32),
            np.array([-1.0, -2.0, -0.5], np.float32)]
    rng = np.random.default_rng(0)
    kps = [np.c_[rng.uniform(0, 1280, (n, 2)), rng.uniform(2, 10, (n, 1)), rng.uniform(0, 360, (n, 1))].astype(np.float32)
           for n in (40, 7, 0)]
    results = [_result(i, sources, budget=(i == 2)) for i in range(3)]
    results[1] = dataclasses.replace(results[1], confidence_features={"place_logit": 1.25, "log_inliers": 3.5},
                                     not_sure_reason="not sure: confidence 0.71 is below min_confidence 0.90")
    image = _textured(720, 1280, 99)  # large: must be downscaled to max side 320
    with QueryTracer(out, image_root=root) as tracer:
        for i in range(3):
            n = tracer.log_query(image, results[i], keypoints=kps[i], centroid_similarity=sims[i], index=None,
                                 ground_truth_place="deck 3" if i < 2 else "deck 9")
            assert n == i
    assert tracer.closed
    rec = Recording(out)
    assert [r.application_id for r in rec.recordings] == ["vforest-query"]
    expected = {"/query/image", "/query/image/keypoints", "/query/centroid_similarity", "/query/clusters_visited",
                "/query/prediction", "/query/hits_table", "/query/hit_scores", "/log", "/summary",
                "/timings_ms", "/metrics/confidence", "/metrics/budget_exhausted",
                "/query/hits/0/thumbnail", "/query/hits/0/frame", "/query/hits/2/frame"}
    assert expected <= rec.entities, expected - rec.entities

    # bar chart = the similarities, per query on the query timeline
    got = rec.values(bp.Q_SIMILARITY, "BarChart:values")
    assert sorted(got) == [0, 1, 2]
    for i in range(3):
        np.testing.assert_allclose(bar(got[i]), sims[i], rtol=1e-6)
    # visited clusters as a 0/1 mask over the k clusters
    vis = rec.values(bp.Q_VISITED, "BarChart:values")
    np.testing.assert_array_equal(bar(vis[0]), [1, 0, 0])
    np.testing.assert_array_equal(bar(vis[1]), [1, 1, 0])
    # timings: one scalar series per stage, equal to the result's timings
    got = stage_timings(rec)
    assert sorted(got) == [0, 1, 2]
    for i in range(3):
        assert list(got[i]) == list(results[i].timings_ms)  # every stage, in the result's order
        assert got[i] == pytest.approx(results[i].timings_ms)
    # hit scores, budget flag and confidence
    for i in range(3):
        np.testing.assert_allclose(bar(rec.values(bp.Q_HIT_SCORES, "BarChart:values")[i]),
                                   [h.score for h in results[i].hits], rtol=1e-9)
    assert {k: one(v) for k, v in rec.values("metrics/budget_exhausted", "Scalars:scalars").items()} == {0: 0, 1: 0, 2: 1}
    assert one(rec.values("metrics/confidence", "Scalars:scalars")[1]) == pytest.approx(0.71)
    assert {k: one(v) for k, v in rec.values("metrics/correct", "Scalars:scalars").items()} == {0: 1, 1: 1, 2: 0}

    # the query image: JPEG, downscaled to the max side, keypoints scaled with it
    img = jpeg(rec.values(bp.Q_IMAGE, "EncodedImage:blob")[0])
    assert img.shape[:2] == (180, 320)
    assert one(rec.values(bp.Q_IMAGE, "EncodedImage:media_type")[0]) == "image/jpeg"
    pos = rec.values(bp.Q_KEYPOINTS, "Points2D:positions")
    assert len(pos[0]) == 40 and len(pos[1]) == 7
    np.testing.assert_allclose(np.array(pos[0]), kps[0][:, :2] * 0.25, rtol=1e-5)

    # hits: thumbnails from image_root, labels with place + correctness, the table
    thumb = jpeg(rec.values(f"{bp.Q_HITS}/0/thumbnail", "EncodedImage:blob")[0])
    assert max(thumb.shape[:2]) == 160
    labels = rec.values(f"{bp.Q_HITS}/1/frame", "Boxes2D:labels")
    assert "deck 4 ✘" in one(labels[0]) and "(1.250)" in one(labels[0])
    table = one(rec.values(bp.Q_HITS_TABLE, "TextDocument:text")[0])
    assert "| 1 | deck 3 | 1.5000 | img0 | 0 | yes |" in table
    assert "| 2 | deck 4 | 1.2500 | img1 | 1 | no |" in table
    assert "position" not in table  # no hit has one
    pred = one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[2])
    assert "# deck 3" in pred and "0.810" in pred and "budget exhausted" in pred and "WRONG" in pred
    assert "confidence from" not in pred and "not sure" not in pred
    pred = one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[1])
    assert "**confidence from** place_logit 1.25, log_inliers 3.50" in pred
    assert "not sure: confidence 0.71 is below min_confidence 0.90" in pred
    levels = rec.values(bp.Q_LOG, "TextLog:level")
    assert one(levels[0]) == "INFO" and one(levels[2]) == "ERROR"
    summary = [c for t, c in rec.rows["/summary"] if not t][0]
    assert "queries: 3" in one(summary["TextDocument:text"]) and "correct: 2" in one(summary["TextDocument:text"])

    # the blueprint travels in the file and names the query / cluster / timing views
    assert rec.blueprints
    assert {bp.Q_IMAGE, bp.Q_SIMILARITY, bp.Q_TIMINGS, bp.Q_PREDICTION, f"{bp.Q_HITS}/0"} <= rec.blueprint_origins


def test_hits_without_image_root_get_a_placeholder(tmp_path, gallery):
    _, sources = gallery
    out = tmp_path / "q.rrd"
    with QueryTracer(out) as tracer:
        tracer.log_query(_textured(100, 80, 1), _result(0, sources, n_hits=2), keypoints=None,
                         centroid_similarity=None, index=None)
        # fewer hits in a later query: earlier hits are cleared, not left standing
        tracer.log_query(_textured(100, 80, 2), _result(1, sources, n_hits=1), keypoints=np.zeros((0, 4)),
                         centroid_similarity=None, index=None)
        # the serial form: tracer.truth is the default ground truth
        tracer.truth = "deck 4"
        assert tracer.log_query(_textured(10, 10, 3), _result(2, sources, n_hits=2)) == 2
        tracer.truth = None
        # a set of acceptable places: any of them is correct
        tracer.log_query(_textured(10, 10, 3), _result(2, sources, n_hits=2, positions=True),
                         ground_truth_place={"deck 4", "x"})
    rec = Recording(out)
    labels = rec.values(f"{bp.Q_HITS}/1/frame", "Boxes2D:labels")
    assert "deck 4 ✔" in one(labels[3]) and "deck 4 ✔" in one(labels[2]) and "✔" not in one(labels[0])
    assert "deck 3 ✘" in one(rec.values(f"{bp.Q_HITS}/0/frame", "Boxes2D:labels")[3])
    assert "ground truth** deck 4 or x: WRONG" in one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[3])
    assert "ground truth** deck 4: WRONG" in one(rec.values(bp.Q_PREDICTION, "TextDocument:text")[2])
    table = one(rec.values(bp.Q_HITS_TABLE, "TextDocument:text")[3])
    assert "| correct | position |" in table and "| 1 | deck 3 | 1.4800 | img2 | 0 | no | (1.00, 2.00, 0.00) |" in table
    assert "| 1 | deck 3 | 1.5000 | img0 | 0 |  |" in one(rec.values(bp.Q_HITS_TABLE, "TextDocument:text")[0])
    assert not any(e.endswith("/thumbnail") for e in rec.entities)
    ph = one(rec.values(f"{bp.Q_HITS}/0/placeholder", "TextDocument:text")[0])
    assert sources[0] in ph and "image_root" in ph
    # small image: logged at its own size
    assert jpeg(rec.values(bp.Q_IMAGE, "EncodedImage:blob")[0]).shape[:2] == (100, 80)
    # no similarity given, no bar chart; visited mask sized by the visited ids
    assert "/query/centroid_similarity" not in rec.entities
    np.testing.assert_array_equal(bar(rec.values(bp.Q_VISITED, "BarChart:values")[1]), [1, 1])
    # a recursive Clear of query/hits is logged for each query
    clears = [c for t, c in rec.rows["/query/hits"] if "Clear:is_recursive" in c]
    assert len(clears) == 4 and all(one(c["Clear:is_recursive"]) for c in clears)


def test_thumbnails_resolve_through_the_bundle_records(tmp_path, gallery):
    """Hits without ``source`` are looked up in the real bundle's records (index.bundle.image(i))."""
    import dataclasses

    from vforest.format import write_bundle
    from vforest.format.testing import make_queryable_content
    from vforest.sdk import Index

    root, sources = gallery
    content = make_queryable_content(n_images=len(sources), n_clusters=2, seed=4)
    # record i names gallery file i+2: a thumbnail shows the file the bundle names, not the i-th file of the folder
    content.images = [dataclasses.replace(r, source=sources[(i + 2) % len(sources)]) for i, r in enumerate(content.images)]
    bundle = tmp_path / "site.vfb"
    write_bundle(bundle, content)
    res = _result(0, [""] * len(sources), n_hits=2)  # hits 0, 1 for images 0, 1, no source of their own
    out = tmp_path / "q.rrd"
    with Index.open(bundle) as index, QueryTracer(out, image_root=root, thumb_side=64) as tracer:
        assert index.n_clusters == 2 and index.bundle.image(1).source == sources[3]
        tracer.log_query(_textured(50, 50, 3), res, keypoints=None, centroid_similarity=None, index=index)
    rec = Recording(out)
    thumb = jpeg(rec.values(f"{bp.Q_HITS}/1/thumbnail", "EncodedImage:blob")[0])
    assert thumb.shape[:2] == (48, 64)  # 640x480 scaled to max side 64

    def diff(src):
        small = cv2.resize(cv2.imread(str(root / src)), (64, 48), interpolation=cv2.INTER_AREA)
        return float(np.abs(small.astype(np.int16) - thumb.astype(np.int16)).mean())

    assert diff(sources[3]) < min(diff(s) for s in sources if s != sources[3])  # the file record 1 names
    np.testing.assert_array_equal(bar(rec.values(bp.Q_VISITED, "BarChart:values")[0]), [1, 0])  # n_clusters: the bundle's


def test_query_tracer_errors(tmp_path, gallery):
    with pytest.raises(TraceError, match="does not exist"):
        QueryTracer(tmp_path / "missing" / "q.rrd")
    with pytest.raises(TraceError, match="directory"):
        QueryTracer(tmp_path)
    with pytest.raises(TraceError, match="image_root"):
        QueryTracer(tmp_path / "q.rrd", image_root=tmp_path / "nope")
    assert issubclass(TraceError, OSError)
    tr = QueryTracer(tmp_path / "q2.rrd")
    tr.close()
    tr.close()  # idempotent
    with pytest.raises(TraceError, match="closed"):
        tr.log_query(np.zeros((4, 4, 3), np.uint8), _result(0, gallery[1]))


def test_query_tracer_is_thread_safe(tmp_path, gallery):
    from concurrent.futures import ThreadPoolExecutor

    _, sources = gallery
    out = tmp_path / "q.rrd"
    img = _textured(64, 64, 0)
    with QueryTracer(out) as tracer:
        with ThreadPoolExecutor(4) as ex:
            seqs = list(ex.map(lambda i: tracer.log_query(img, _result(i % 3, sources), centroid_similarity=[i, 0.0]),
                               range(12)))
    assert sorted(seqs) == list(range(12))
    rec = Recording(out)
    got = rec.values(bp.Q_SIMILARITY, "BarChart:values")
    assert sorted(got) == list(range(12))
    # each query number carries the similarity logged with it (time and data stayed together)
    assert {k: bar(v)[0] for k, v in got.items()} == {seqs[i]: float(i) for i in range(12)}


# ---- build traces -------------------------------------------------------------------------
def test_build_trace_round_trip(tmp_path, gallery):
    root, sources = gallery
    rng = np.random.default_rng(0)
    centres = np.array([[5, 0, 0, 0], [0, 5, 0, 0], [0, 0, 5, 0]], np.float32)
    labels = np.repeat([0, 1, 2], [10, 20, 30])
    desc = centres[labels] + rng.normal(0, 0.3, (60, 4)).astype(np.float32)
    out = tmp_path / "b.rrd"
    with BuildTracer(out, image_root=root, thumb_side=48) as tr:
        tr.log_descriptors(desc, labels, centroids=centres)
        tr.log_clusters([10, 20, 30], 0.667, 12.5, algorithm="kmeans++", k=3)
        tr.log_thumbnails(0, sources[:3])
        tr.log_thumbnails(2, [str(root / sources[3]), _textured(30, 90, 5), "deck3/missing.jpg"])
        tr.log_words_per_tree({0: 100, 2: 300, 1: 200})
        tr.log_stage_timings({"describe": 1200.0, "kmeans": 35.5, "vocabulary": 800.25})
        tr.log_report({"skipped": [], "k": 3})
        tr.log_text("all good")
    rec = Recording(out)
    assert [r.application_id for r in rec.recordings] == ["vforest-build"]
    ts = "build_step"
    pts = one_row(rec, bp.B_DESCRIPTORS, "Points2D:positions", ts)
    assert len(pts) == 60
    cls = one_row(rec, bp.B_DESCRIPTORS, "Points2D:class_ids", ts)
    assert list(cls) == list(labels)
    # PCA separates the three well-separated clusters: each label's points lie together
    pts = np.array(pts)
    means = np.array([pts[labels == c].mean(0) for c in range(3)])
    spread = max(np.linalg.norm(pts[labels == c] - means[c], axis=1).max() for c in range(3))
    assert min(np.linalg.norm(means[a] - means[b]) for a, b in ((0, 1), (0, 2), (1, 2))) > 2 * spread
    cen = np.array(one_row(rec, bp.B_CENTROIDS, "Points2D:positions", ts))
    np.testing.assert_allclose(cen, means, atol=0.5)  # centroids projected into the same plane
    np.testing.assert_array_equal(bar(one_row(rec, bp.B_SIZES, "BarChart:values", ts)), [10, 20, 30])
    assert one(one_row(rec, f"{bp.B_METRICS}/balance", "Scalars:scalars", ts)) == pytest.approx(0.667)
    assert one(one_row(rec, f"{bp.B_METRICS}/distortion", "Scalars:scalars", ts)) == pytest.approx(12.5)
    np.testing.assert_array_equal(bar(one_row(rec, bp.B_WORDS, "BarChart:values", ts)), [100, 200, 300])
    np.testing.assert_allclose(bar(one_row(rec, bp.B_STAGE_TIMINGS, "BarChart:values", ts)), [1200.0, 35.5, 800.25])
    assert one(one_row(rec, f"{bp.B_TIMINGS}/kmeans", "Scalars:scalars", ts)) == pytest.approx(35.5)
    m0 = jpeg(one_row(rec, f"{bp.B_THUMBS}/cluster_000/mosaic", "EncodedImage:blob", ts))
    m2 = jpeg(one_row(rec, f"{bp.B_THUMBS}/cluster_002/mosaic", "EncodedImage:blob", ts))
    assert m0.shape[:2] == (48, 3 * 48 + 2 * 4) and m2.shape[:2] == (48, 2 * 48 + 4)  # the missing one is skipped
    log = [one(c["TextLog:text"]) for t, c in rec.rows["/build/log"]]
    assert any("cluster 2: 1 thumbnail" in m for m in log) and "all good" in log
    summary = [one(c["TextDocument:text"]) for t, c in rec.rows["/build/summary"] if not t][0]
    assert "balance**: 0.667" in summary and "kmeans++" in summary and "min 100, max 300" in summary
    assert '"k": 3' in one(one_row(rec, f"{bp.B_SUMMARY}/report", "TextDocument:text", ts))
    assert {bp.B_DESCRIPTORS, bp.B_SIZES, bp.B_THUMBS, bp.B_STAGE_TIMINGS} <= rec.blueprint_origins


def one_row(rec, entity, column, timeline):
    got = rec.values(entity, column, timeline)
    assert len(got) == 1, (entity, column, got)
    return next(iter(got.values()))


def test_build_tracer_tolerates_missing_and_bad_pieces(tmp_path):
    out = tmp_path / "b.rrd"
    with BuildTracer(out) as tr:
        tr.log_descriptors(None)
        tr.log_descriptors(np.ones((3, 4)), labels=[0, 1])  # label count mismatch
        tr.log_descriptors(np.array([[np.nan, 1.0]]))  # NaN
        tr.log_descriptors(np.ones((5, 4)), labels=None, centroids=np.ones((2, 7)))  # no labels; bad centroids
        tr.log_clusters(None, balance=float("nan"), distortion=None)
        tr.log_thumbnails("x", ["a.jpg"])
        tr.log_thumbnails(1, [])
        tr.log_words_per_tree(None)
        tr.log_stage_timings(None)
        tr.log_stage_timings([1, 2])
        tr.log_report(None)
    tr.log_text("after close is ignored")
    rec = Recording(out)
    assert len(tr.warnings) == 6
    log = " ".join(one(c["TextLog:text"]) for t, c in rec.rows["/build/log"])
    for frag in ("2 labels for 3 descriptors", "NaN", "do not match", "balance is not a finite", "integer", "dict"):
        assert frag in log
    assert len(one_row(rec, bp.B_DESCRIPTORS, "Points2D:positions", "build_step")) == 5
    assert "after close" not in log


def test_words_per_tree_reads_vocabulary_trees(tmp_path):
    from vforest.format.model import VocabularyTree

    def tree(n_leaves):
        nodes = n_leaves + 1
        children = np.full((nodes, n_leaves), -1, np.int32)
        children[0] = np.arange(1, nodes)
        word = np.r_[-1, np.arange(n_leaves)].astype(np.int32)
        return VocabularyTree(n_leaves, 1, np.zeros((nodes, 128), np.float16), children, word)

    out = tmp_path / "b.rrd"
    with BuildTracer(out) as tr:
        tr.log_words_per_tree([tree(3), tree(5)])
    np.testing.assert_array_equal(bar(one_row(Recording(out), bp.B_WORDS, "BarChart:values", "build_step")), [3, 5])


# ---- the CLI: view ---------------------------------------------------------------------------
def _small_trace(path, sources):
    with QueryTracer(path) as tr:
        for i in range(2):
            tr.log_query(_textured(40, 40, i), _result(i, sources), centroid_similarity=[0.1, 0.2])
    return path


def test_view_never_spawns_when_not_interactive(tmp_path, gallery, monkeypatch, capsys):
    path = _small_trace(tmp_path / "q.rrd", gallery[1])
    monkeypatch.delenv("VFOREST_NO_VIEWER", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    from vforest.sdk.cli import main as vforest_main

    assert vforest_main(["view", str(path)]) == 0  # pytest's stdin/stdout are not a terminal
    text = capsys.readouterr().out
    assert "Rerun recording 'vforest-query'" in text and "2 queries" in text
    assert "not opening a viewer" in text and f"rerun {path}" in text and "python -m rerun" in text
    assert vcli.why_not_interactive() is not None
    monkeypatch.setenv("VFOREST_NO_VIEWER", "1")
    assert vcli.why_not_interactive() == "VFOREST_NO_VIEWER is set"
    assert vcli.main(["view", str(path), "--no-spawn"]) == 0
    assert "--no-spawn given" in capsys.readouterr().out


def test_view_message_when_no_viewer_is_installed(tmp_path, gallery, monkeypatch, capsys):
    path = _small_trace(tmp_path / "q.rrd", gallery[1])
    assert vcli.find_viewer() is not None  # rerun-sdk is installed in this environment
    monkeypatch.setenv("VFOREST_RERUN", str(tmp_path / "no-such-rerun"))
    assert vcli.find_viewer() is None
    assert vcli.main(["view", str(path)]) == 0
    text = capsys.readouterr().out
    assert "the Rerun viewer is not installed here" in text and f"rerun {path}" in text
    assert "pip install 'rerun-sdk==0.41.0'" in text and "2 queries" in text


def test_view_rejects_missing_and_foreign_files(tmp_path, capsys):
    from vforest.sdk.cli import main as vforest_main

    (tmp_path / "not.rrd").write_bytes(b"PK\x03\x04 zip, not a recording")
    with pytest.raises(vcli.ViewerError, match="not a Rerun recording"):
        vcli.main(["view", str(tmp_path / "not.rrd")])
    with pytest.raises(vcli.ViewerError, match="not found"):
        vcli.main(["view", str(tmp_path / "nope.rrd")])
    assert vforest_main(["view", str(tmp_path / "not.rrd")]) == 2
    assert "vforest view: error:" in capsys.readouterr().err
    (tmp_path / "trunc.rrd").write_bytes(b"RRF2\x00\x29")
    with pytest.raises(vcli.ViewerError, match="cannot read"):
        vcli.main(["view", str(tmp_path / "trunc.rrd")])


def test_trace_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(TraceError, match=r"\.rrd"):
        vcli.main(["trace", "b.vfb", "x.jpg", "-o", str(tmp_path / "q.txt")])
    with pytest.raises(TraceError, match="top-k"):
        vcli.main(["trace", "b.vfb", "x.jpg", "-o", str(tmp_path / "q.rrd"), "--top-k", "0"])
    assert vcli.main([]) == 2


@pytest.mark.parametrize("n,d", [(40, 6), (12, 300)])  # covariance route, Gram route
def test_pca_projection_matches_svd(n, d):
    from vforest.viewer._util import pca_2d

    rng = np.random.default_rng(1)
    x = rng.normal(size=(n, d)) * np.r_[5.0, 2.0, np.full(d - 2, 0.1)]  # two dominant axes
    x = x @ np.linalg.qr(rng.normal(size=(d, d)))[0]  # rotated away from the coordinate axes
    got = pca_2d(x.astype(np.float32))
    c = x - x.mean(0)
    u, sv, vt = np.linalg.svd(c, full_matrices=False)
    want = c @ vt[:2].T
    for j in range(2):  # equal up to the sign of each axis
        sign = np.sign(np.dot(got[:, j], want[:, j]))
        np.testing.assert_allclose(got[:, j], sign * want[:, j], rtol=1e-3, atol=1e-3 * sv[0])
    assert pca_2d(np.ones((5, 3))).tolist() == [[0.0, 0.0]] * 5  # no variance: all at the origin
