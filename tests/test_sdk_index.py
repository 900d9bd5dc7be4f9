"""vforest.sdk.Index against a real bundle on disk built from real images.

The bundle: ukbench_subset (56 images, 14 objects x 4 views) when present, else
synthetic textured images in groups of 4; real SIFT, the method's vocabulary trees and
inverted files, a tiny real ONNX CNN, written by vforest.format.write_bundle.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest

import test_sdk_helpers as H
import vforest.sdk.index as I
from conftest import data_root
from vforest.format import BundleIOError, ForeignFileError, write_bundle
from vforest.sdk import (
    Hit,
    ImageError,
    Index,
    IndexClosedError,
    MissingModelError,
    ModelMismatchError,
    QueryError,
    QueryResult,
    QueryTracer,
)


@pytest.fixture(scope="module")
def built(tmp_path_factory, vgg16_gem64):
    root = data_root() / "ukbench_subset"
    return H.builder_bundle(tmp_path_factory.mktemp("sdk"), root if root.is_dir() else None, vgg16_gem64[0], clusters=3)


@pytest.fixture(scope="module")
def data(built):
    """(image paths, image ids, places) of the database, in file order."""
    path, images_dir, rows = built
    imgs = [str(Path(images_dir) / name) for name, _ in rows]
    ids = [Path(name).stem for name, _ in rows]
    places = [place for _, place in rows]
    return imgs, ids, places


@pytest.fixture(scope="module")
def bundle_path(built):
    return built[0]


@pytest.fixture(scope="module")
def index(bundle_path):
    with Index.open(bundle_path, threads=2) as idx:
        yield idx


def test_open_facts(index, data):
    imgs, ids, places = data
    assert index.n_images == len(imgs)
    assert index.n_clusters == 3
    assert sorted(index.image(i).image_id for i in range(index.n_images)) == sorted(ids)
    assert "images" in repr(index)


def test_database_image_returns_itself_at_rank_1(index, data):
    imgs, ids, places = data
    for i in range(0, len(imgs), 3):
        res = index.query(imgs[i], top_k=5)
        assert isinstance(res, QueryResult)
        assert res.hits[0].image_id == ids[i], (i, [h.image_id for h in res.hits])
        assert res.hits[0].rank == 1
        assert res.place == places[i]
        assert 0.0 <= res.confidence <= 1.0
        own = index.image(res.hits[0].image_index).cluster  # the cluster the bundle files the image under
        assert res.hits[0].cluster == own and own in res.clusters_visited, (own, res.hits[0].cluster, res.clusters_visited)
        assert not res.used_global_only and res.global_only_reason is None
        assert res.n_keypoints > 0


def test_group_members_rank_high(index, data):
    """UKBench score (group members in the top 4, max 4) searching all clusters."""
    imgs, ids, places = data
    total = 0
    for i in range(len(imgs)):
        res = index.query(imgs[i], top_k=4, visit=index.n_clusters)
        total += sum(h.place == places[i] for h in res.hits)
    score = total / len(imgs)
    assert score >= 3.0, score


def test_hits_are_well_formed(index, data):
    imgs, ids, places = data
    res = index.query(imgs[5], top_k=7, visit=2)
    assert 1 <= len(res.hits) <= 7
    assert [h.rank for h in res.hits] == list(range(1, len(res.hits) + 1))
    scores = [h.score for h in res.hits]
    assert scores == sorted(scores, reverse=True)
    assert len({h.image_index for h in res.hits}) == len(res.hits)
    for h in res.hits:
        assert isinstance(h, Hit)
        rec = index.image(h.image_index)
        assert (h.image_id, h.place, h.cluster, h.source) == (rec.image_id, rec.place, rec.cluster, rec.source)
        assert h.cluster in res.clusters_visited
        assert h.position is not None and len(h.position) == 3 and h.heading is not None
    assert abs(sum(res.votes.values()) - 1.0) < 1e-6
    if res.calibrated:  # the bundle's fitted probability that the answer is right
        assert 0.0 <= res.confidence <= 1.0 and res.verified is not None
    else:
        assert res.confidence == pytest.approx(res.votes[res.place])
    for stage in ("decode_resize", "cnn", "local_features", "routing", "descent", "scoring", "merge", "verify", "total"):
        assert res.timings[stage] >= 0.0
    assert res.timings["total"] >= res.timings["local_features"] + res.timings["cnn"]
    d = res.to_dict()
    json.dumps(d)
    assert d["hits"][0]["image_id"] == res.hits[0].image_id
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.place = "elsewhere"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.hits[0].score = 0.0  # type: ignore[misc]


def _routing_order(index, image):
    """Cluster order by centroid distance, computed independently of the Index."""
    g = index._describer.describe(image)
    c = np.asarray(index.bundle.decomposition.centroids, np.float32)
    return list(np.argsort(np.linalg.norm(c - g[None], axis=1), kind="stable"))


def test_exclude_removes_images_from_hits_and_vote(index, data):
    imgs, ids, places = data
    res = index.query(imgs[6], top_k=5)
    me = res.hits[0].image_index
    assert res.hits[0].image_id == ids[6]
    res2 = index.query(imgs[6], top_k=5, exclude={me})
    assert me not in [h.image_index for h in res2.hits]
    assert [h.image_index for h in res2.hits][:4] == [h.image_index for h in res.hits][1:5]
    everything = index.query(imgs[6], top_k=5, exclude=range(index.n_images))
    assert everything.hits == () and everything.place is None
    for bad in ([-1], [index.n_images], ["x"], 5):
        with pytest.raises(QueryError):
            index.query(imgs[6], exclude=bad)


def test_visit_and_budget_decide_the_clusters_searched(index, data):
    imgs, ids, places = data
    img = imgs[9]
    order = _routing_order(index, img)
    r0 = index.query(img)  # default: the 3 nearest clusters, clipped to k
    assert list(r0.clusters_visited) == order[: min(3, len(order))]
    r1 = index.query(img, visit=1)
    assert r1.clusters_visited == (order[0],)
    r2 = index.query(img, visit=2)
    assert list(r2.clusters_visited) == order[:2]
    r3 = index.query(img, visit=99)  # clipped to k
    assert list(r3.clusters_visited) == order
    rb = index.query(img, budget_ms=60_000)  # a budget alone: every cluster that fits
    assert list(rb.clusters_visited) == order and not rb.budget_exhausted
    rb2 = index.query(img, budget_ms=60_000, visit=2)
    assert list(rb2.clusters_visited) == order[:2] and not rb2.budget_exhausted
    assert r1.hits[0].image_id == r2.hits[0].image_id == r3.hits[0].image_id == ids[9]


def test_query_is_search_of_describe(index, data):
    imgs, ids, places = data
    features = index.describe(imgs[4])
    assert features.n_keypoints > 0 and features.global_descriptor.shape == (index.bundle.global_config.dim,)
    assert set(features.timings) == {"decode_resize", "cnn", "local_features"}
    for visit in (1, 2, index.n_clusters):
        a = index.query(imgs[4], visit=visit, top_k=6)
        b = index.search(features, visit=visit, top_k=6)
        assert [(h.image_index, h.score) for h in a.hits] == [(h.image_index, h.score) for h in b.hits]
        assert a.clusters_visited == b.clusters_visited and a.votes == b.votes
    bow_only = index.search(features, visit=1, global_weight=0.0)  # one cluster: its raw BoW order
    assert bow_only.hits[0].image_id == ids[4]
    with pytest.raises(QueryError):
        index.search(imgs[4])  # an image is not features
    with pytest.raises(QueryError):
        index.search(features, global_weight=-1.0)
    with pytest.raises(TypeError):
        index.query(imgs[4], 5)  # every argument after the image is keyword-only


def test_more_clusters_never_lower_self_recall(index, data):
    imgs, ids, places = data
    sample = range(0, len(imgs), 6)
    for l in (1, 2, 3):
        ok = sum(index.query(imgs[i], visit=l).hits[0].image_id == ids[i] for i in sample)
        assert ok == len(sample), (l, ok)


def test_bad_query_arguments(index, data):
    img = data[0][0]
    for kw in (
        dict(top_k=0), dict(top_k=-1), dict(top_k=2.5), dict(visit=0), dict(visit=-2), dict(visit=True),
        dict(budget_ms=0), dict(budget_ms=-5), dict(budget_ms=float("nan")), dict(metric="cosine"),
    ):
        with pytest.raises(QueryError):
            index.query(img, **kw)
    assert issubclass(QueryError, ValueError)


def test_budget_mode_returns_by_its_deadline(index, data):
    imgs, ids, places = data
    # a budget already spent after CNN + SIFT: global ranking inside the first cluster
    r = index.query(imgs[2], budget_ms=0.01)
    assert r.budget_exhausted and r.used_global_only
    assert "budget" in r.global_only_reason
    assert len(r.clusters_visited) == 1 and r.hits
    assert all(h.cluster == r.clusters_visited[0] for h in r.hits)
    # a generous budget: everything is visited
    r = index.query(imgs[2], budget_ms=120_000)
    assert not r.budget_exhausted and len(r.clusters_visited) == index.n_clusters
    # a budget between the two: always returns a searched answer quickly, with a consistent flag
    for budget in (1.0, 50.0, 400.0):
        r = index.query(imgs[3], budget_ms=budget)
        assert r.hits and 1 <= len(r.clusters_visited) <= index.n_clusters
        # the flag: the deadline cut the visit short, or verification (before it began, or midway)
        verification_cut = (r.verification.budget_exhausted if r.verification is not None
                            else "budget was spent before verification" in (r.verification_reason or ""))
        assert r.budget_exhausted == (len(r.clusters_visited) < index.n_clusters or verification_cut)
        assert len(set(r.clusters_visited)) == len(r.clusters_visited)  # each cluster searched at most once
        assert r.budget_ms == budget
    cm = index.cost_model()
    assert cm["a_ms"] >= 0 and cm["b_ms_per_posting"] >= 0


def test_no_keypoints_gives_global_answer(index, data):
    grey = np.full((240, 320), 128, np.uint8)
    r = index.query(grey, top_k=3)
    assert r.n_keypoints == 0
    assert r.used_global_only and "keypoint" in r.global_only_reason
    assert len(r.hits) == 3 and r.place is not None
    assert all(h.cluster in r.clusters_visited for h in r.hits)
    # the global ranking is by descriptor distance: the first hit is the nearest database descriptor
    g = index._describer.describe(grey)
    c = r.clusters_visited[0]
    members = [i for i in range(index.n_images) if index.image(i).cluster == c]
    db = np.asarray(index.bundle.image_descriptors, np.float32)[members]
    assert r.hits[0].image_index == members[int(np.argmin(np.linalg.norm(db - g[None], axis=1)))]
    r2 = index.query(grey, visit=index.n_clusters)
    assert r2.used_global_only and len(r2.clusters_visited) == index.n_clusters


def test_image_input_forms_agree(index, data):
    imgs, ids, places = data
    bgr = cv2.imread(imgs[4]) if isinstance(imgs[4], str) else imgs[4]
    ref = index.query(imgs[4])
    same = [
        index.query(bgr),
        index.query(bgr.astype(np.uint16) * 257),  # 16-bit -> same 8-bit image
        index.query(cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)),
    ]
    for r in same:
        assert [h.image_index for h in r.hits] == [h.image_index for h in ref.hits]
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    for r in (index.query(grey), index.query(grey[:, :, None]),
              index.query(cv2.resize(bgr, None, fx=1.7, fy=1.7))):
        assert r.hits and r.hits[0].place == places[4]


def test_bad_inputs_raise_image_error(index, tmp_path):
    empty_file = tmp_path / "empty.jpg"
    empty_file.write_bytes(b"")
    text_file = tmp_path / "notes.jpg"
    text_file.write_text("not an image at all")
    truncated = tmp_path / "trunc.jpg"
    ok, buf = cv2.imencode(".jpg", np.zeros((50, 50, 3), np.uint8))
    truncated.write_bytes(buf.tobytes()[:20])
    for bad in (
        np.zeros((0, 0), np.uint8), np.zeros((0, 10, 3), np.uint8), np.zeros((10, 10, 2), np.uint8),
        np.zeros((5, 5), np.int64), str(empty_file), str(text_file), str(truncated), str(tmp_path / "missing.png"),
        [1, 2, 3], None,
    ):
        with pytest.raises(ImageError):
            index.query(bad)
    assert issubclass(ImageError, ValueError)


def test_metric_l2(index, data):
    imgs, ids, places = data
    for i in (0, 7, 13):
        r = index.query(imgs[i], metric="l2")
        assert r.metric == "l2" and r.hits[0].image_id == ids[i]


def test_thread_safety_matches_serial(index, data):
    imgs, ids, places = data
    jobs = [(imgs[i % len(imgs)], {"visit": 1 + i % 3}) for i in range(0, len(imgs), 4)]
    serial = [index.query(im, **kw) for im, kw in jobs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        parallel = list(pool.map(lambda job: index.query(job[0], **job[1]), jobs))
    for a, b in zip(serial, parallel):
        assert [(h.image_index, h.score) for h in a.hits] == [(h.image_index, h.score) for h in b.hits]
        assert (a.place, a.confidence, a.clusters_visited) == (b.place, b.confidence, b.clusters_visited)
    batch = index.query_batch([im for im, _ in jobs[:4]], top_k=3)
    batch_mt = index.query_batch([im for im, _ in jobs[:4]], top_k=3, workers=3)
    for r, r2, (im, _) in zip(batch, batch_mt, jobs[:4]):
        ref = index.query(im, top_k=3)
        assert [h.image_index for h in r.hits] == [h.image_index for h in ref.hits] == [h.image_index for h in r2.hits]


def test_small_cache_threads_agree(bundle_path, data):
    """A cluster cache smaller than one cluster: every query decodes; threads still agree."""
    imgs, ids, places = data
    with Index.open(bundle_path, cache_bytes=1) as idx:
        serial = [idx.query(imgs[i], visit=3).hits[0].image_index for i in range(0, len(imgs), 12)]
        with ThreadPoolExecutor(max_workers=3) as pool:
            par = list(pool.map(lambda i: idx.query(imgs[i], visit=3).hits[0].image_index, range(0, len(imgs), 12)))
    assert serial == par


def test_cluster_cache_keeps_prepared_trees_and_gives_the_same_answers(bundle_path, data, index):
    """Cached clusters hold prepared descent tables; a cache hit (fast layout) answers exactly like a
    fresh decode with the compact layout (cap of 1 byte)."""
    from vforest.sdk.vocabulary import PreparedTree

    imgs, _, _ = data
    picks = list(range(0, len(imgs), 9))
    with Index.open(bundle_path, cache_bytes=1) as cold, Index.open(bundle_path, cache_bytes=256 << 20) as warm:
        for _ in range(2):
            for i in picks:
                a, b = cold.query(imgs[i], visit=3), warm.query(imgs[i], visit=3)
                assert [(h.image_index, h.score) for h in a.hits] == [(h.image_index, h.score) for h in b.hits]
        st = warm.cache_stats()
        assert 1 <= st["entries"] <= warm.n_clusters and st["hits"] > st["misses"] > 0
        assert st["bytes"] <= st["cap"]
        entries = [cl for cl, _ in warm._clusters._d.values()]
        assert entries and all(isinstance(cl.tree, PreparedTree) for cl in entries)
        assert not hasattr(entries[0].tree, "centres")
        assert cold.cache_stats()["entries"] == 0 and cold.cache_stats()["hits"] == 0
        # the whole bundle fits the big cap in the fast float32 layout; the 1-byte cap gets the compact one
        assert st["compact_trees"] is False and cold.cache_stats()["compact_trees"] is True
        # verification's decoded geometric records keep within the cap too (they had a fixed 32 MiB of their own)
        assert cold._geometry is not None and cold._geometry._size == 0 < warm._geometry._size <= 32 << 20


@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_cached_postings_are_narrowed_and_score_exactly_like_the_readers(tmp_path, kind):
    """The cache keeps int32 offsets and uint16 image slots (members and guests); scoring a cached cluster gives the
    same images and scores as scoring the reader's own int64 / uint32 arrays."""
    from vforest.format.testing import make_synthetic_content
    from vforest.sdk.index import _ClusterCache
    from vforest.sdk.vocabulary import bow_vector, score_cluster

    p = tmp_path / f"{kind}.vfb"
    write_bundle(p, make_synthetic_content(n_images=40, n_clusters=3, dim=8, seed=5, branching=4, depth=3, words_per_image=30,
                                           guests=4, local_kind=kind), zstd_level=3)
    from vforest.format import open_bundle

    rng = np.random.default_rng(0)
    with open_bundle(p) as b:
        cache = _ClusterCache(b, 256 << 20)
        for c in range(b.n_clusters):
            raw, cached = b.cluster(c), cache.get(c)
            assert raw.inverted.offsets.dtype == np.int64 and raw.inverted.images.dtype == np.uint32
            assert cached.inverted.offsets.dtype == np.int32 and cached.inverted.images.dtype == np.uint16
            assert cached.guests is not None and cached.guests.inverted.images.dtype == np.uint16
            for _ in range(5):
                words = rng.integers(0, raw.tree.n_words, size=60)
                ids, w = bow_vector(words, raw.idf)
                for metric in ("l1", "l2"):
                    a, b_ = score_cluster(raw, ids, w, metric), score_cluster(cached, ids, w, metric)
                    assert np.array_equal(a[0], b_[0]) and np.array_equal(a[1], b_[1])
                    ga = score_cluster(I._guest_view(raw), ids, w, metric)
                    gb = score_cluster(I._guest_view(cached), ids, w, metric)
                    assert np.array_equal(ga[0], gb[0]) and np.array_equal(ga[1], gb[1]) and ga[0].size
            postings = lambda cl: sum(a.nbytes for inv in (cl.inverted, cl.guests.inverted) for a in (inv.offsets, inv.images))  # noqa: E731
            assert postings(cached) < 0.6 * postings(raw)


class CollectingTracer:
    """A real (minimal) implementation of the QueryTracer protocol."""

    def __init__(self):
        self.calls = []
        self.lock = threading.Lock()

    def log_query(self, image_bgr, result, *, keypoints, centroid_similarity, index):
        with self.lock:
            self.calls.append((image_bgr.shape, result, keypoints.copy(), np.asarray(centroid_similarity), index))


def test_tracer_protocol(index, data):
    imgs, ids, places = data
    tr = CollectingTracer()
    assert isinstance(tr, QueryTracer)
    res = index.query(imgs[1], visit=2, tracer=tr)
    assert len(tr.calls) == 1
    shape, r, kps, sims, idx = tr.calls[0]
    assert r is res and idx is index and len(shape) == 3 and shape[2] == 3
    assert kps.ndim == 2 and kps.shape[1] == 4 and kps.shape[0] == res.n_keypoints > 0
    assert kps[:, 0].max() <= shape[1] and kps[:, 1].max() <= shape[0]  # original-image pixels
    assert sims.shape == (index.n_clusters,) and int(np.argmax(sims)) == res.clusters_visited[0]


def test_model_checks(tmp_path, data, bundle_path):
    imgs, ids, places = data
    content = H.build_content(imgs[:16], ids[:16], places[:16], k=2, embed_model=False)
    path = tmp_path / "nomodel.vfb"
    write_bundle(path, content, zstd_level=1)
    with pytest.raises(MissingModelError, match="no embedded ONNX model"):
        Index.open(path)
    good = tmp_path / "model.onnx"
    good.write_bytes(H.tiny_onnx_model(seed=0))
    other = tmp_path / "other.onnx"
    other.write_bytes(H.tiny_onnx_model(seed=1))
    with pytest.raises(ModelMismatchError, match="not the model this bundle was built with"):
        Index.open(path, model_path=other)
    with pytest.raises(ModelMismatchError):  # an external model also overrides an embedded one
        Index.open(bundle_path, model_path=other)
    with pytest.raises(MissingModelError, match="not found"):
        Index.open(path, model_path=tmp_path / "nope.onnx")
    with Index.open(path, model_path=good) as idx:
        assert idx.query(imgs[3]).hits[0].image_id == ids[3]
    with pytest.raises(QueryError):
        Index.open(path, model_path=good, threads=0)


def test_bad_bundles_and_closed(tmp_path, bundle_path, data):
    junk = tmp_path / "junk.vfb"
    junk.write_bytes(b"definitely not a bundle" * 10)
    with pytest.raises(ForeignFileError, match="junk.vfb: not a vforest bundle"):
        Index.open(junk)
    with pytest.raises(BundleIOError, match="missing.vfb: no such file$"):
        Index.open(tmp_path / "missing.vfb")
    idx = Index.open(bundle_path)
    idx.close()
    idx.close()  # idempotent
    with pytest.raises(IndexClosedError):
        idx.query(data[0][0])
