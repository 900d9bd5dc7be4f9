"""Boundary redundancy (format 1.5): guests chosen by the router's neighbours, a fitted knee, and queries that
find an image through a cluster that hosts it, never listing it twice."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from vforest.builder.redundancy import guest_lists, hosts_of, knee
from vforest.sdk import Index

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"


def _queries():
    return [DATA / "queries" / r["image"] for r in csv.DictReader(open(DATA / "queries.csv", newline=""))]


def test_guests_are_the_neighbours_filed_elsewhere():
    image_cluster = np.array([0, 0, 1, 1, 2])
    neighbours = np.array([[1, 2], [0, 4], [3, 0], [2, 1], [3, 0]])
    g = guest_lists(neighbours, 1, image_cluster, 3)
    # image 4 (cluster 2) has neighbour 3 (cluster 1); everyone else's first neighbour shares its cluster
    assert [x.tolist() for x in g] == [[], [4], []]
    g2 = guest_lists(neighbours, 2, image_cluster, 3)
    assert [x.tolist() for x in g2] == [[2, 3, 4], [0, 4], [1]]
    for c, x in enumerate(g2):
        assert not np.any(image_cluster[x] == c)  # never a guest in its own cluster
    hosts = hosts_of(g2, 5)
    assert [h.tolist() for h in hosts] == [[1], [2], [0], [0], [0, 1]]
    assert [x.tolist() for x in guest_lists(neighbours, 0, image_cluster, 3)] == [[], [], []]


def test_knee_is_where_gains_stop_paying():
    assert knee([(0, 0.90), (10, 0.95), (20, 0.96), (40, 0.965)]) == 1
    assert knee([(0, 0.5), (1, 0.5), (2, 0.5)]) == 0  # nothing to gain: no redundancy
    assert knee([(0, 0.5), (10, 0.6), (20, 0.7), (30, 0.8)]) == 0  # a straight line has no knee


@pytest.fixture(scope="module")
def redundant(tmp_path_factory, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    model, _ = vgg16_gem64
    out = tmp_path_factory.mktemp("redundancy") / "site.vfb"
    cfg = BuildConfig.preset("compact", clusters=3, depth=3, zstd_level=3, self_test_queries=60, redundancy=3)
    report = build_bundle(DATA / "gallery", out, metadata_csv=DATA / "gallery.csv", model_path=model, config=cfg, progress=False)
    return out, report


def test_the_build_stores_guests_and_reports_the_curve(redundant):
    out, report = redundant
    red = report.routing["redundancy"]
    assert red["neighbours"] == 3 and red["guests"] > 0
    assert [c["neighbours"] for c in red["curve"]] == [0, 3]
    assert red["curve"][1]["reach_at_1"] >= red["curve"][0]["reach_at_1"]  # holding more never reaches less
    assert "redundancy  " in report.summary()
    with Index.open(out) as index:
        b = index.bundle
        total = 0
        for c in range(b.n_clusters):
            info, g = b.cluster_info(c), b.cluster(c).guests
            if g is None:
                continue
            total += g.count
            imgs = np.asarray(g.images, np.int64)
            assert np.all(np.diff(imgs) > 0)
            assert not np.any((imgs >= info.image_start) & (imgs < info.image_start + info.image_count))
            assert b.guest_geometry(c) is not None
        assert total == red["guests"]
        check = json.loads(index.routing.self_check_json)
        assert check["reach_at_1"] == pytest.approx(red["curve"][1]["reach_at_1"])


def test_redundant_images_never_appear_twice(redundant):
    with Index.open(redundant[0]) as index:
        for path in _queries():
            res = index.query(path, visit=index.n_clusters, top_k=index.n_images)
            ids = [h.image_index for h in res.hits]
            assert len(ids) == len(set(ids)), path.name


def test_a_guest_is_found_and_verified_where_it_is_hosted(redundant):
    with Index.open(redundant[0]) as index:
        b = index.bundle
        hosted = {}
        for c in range(b.n_clusters):
            g = b.cluster(c).guests
            for i in ([] if g is None else np.asarray(g.images).tolist()):
                hosted.setdefault(i, set()).add(c)
        seen_guest = verified_guest = 0
        for path in _queries():
            res = index.query(path, visit=1, top_k=20)
            (c,) = res.clusters_visited
            for h in res.hits:
                if index.image(h.image_index).cluster != c:
                    assert c in hosted[h.image_index]  # only a guest of the visited cluster is returned from it
                    seen_guest += 1
                    verified_guest += int((h.inliers or 0) > 0)
        assert seen_guest > 0
        assert verified_guest > 0  # checked with its record in the host's words


def test_no_redundancy_writes_no_guests(tmp_path, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    model, _ = vgg16_gem64
    out = tmp_path / "plain.vfb"
    cfg = BuildConfig.preset("compact", clusters=3, depth=3, zstd_level=3, self_test_queries=0, redundancy=0)
    report = build_bundle(DATA / "gallery", out, metadata_csv=DATA / "gallery.csv", model_path=model, config=cfg, progress=False)
    assert "redundancy" not in report.routing
    with Index.open(out) as index:
        assert all(index.bundle.cluster(c).guests is None for c in range(index.n_clusters))
        assert all(index.bundle.cluster_info(c).guest_count == 0 for c in range(index.n_clusters))


@pytest.mark.parametrize("bad", ["-1", "65", "lots"])
def test_redundancy_flag_refuses_bad_values(bad, capsys):
    from vforest.builder.build import _parser

    with pytest.raises(SystemExit):
        _parser().parse_args(["IMAGES", "--model", "m.onnx", "-o", "out.vfb", "--redundancy", bad])
    assert "redundancy" in capsys.readouterr().err


def test_no_frame_to_measure_reach_on_means_no_guests():
    from vforest.builder.redundancy import fit_redundancy

    image_cluster = np.array([0, 0, 1, 1])
    neighbours = np.array([[2, 1], [3, 0], [0, 3], [1, 2]])
    fit, guests = fit_redundancy(lambda hosts: None, neighbours, image_cluster, 2)  # every place has one image
    assert fit.neighbours == 0 and fit.curve == [] and "no held-out frame" in fit.rule
    assert all(len(g) == 0 for g in guests)


def test_merge_scores_an_image_by_its_own_cluster_when_both_were_visited():
    from vforest.sdk.query import ClusterHits
    from vforest.sdk.scoring import hybrid_merge

    words = np.zeros(0, np.int32)
    # cluster 0 owns images 0..3 and hosts image 5 (scored high there); cluster 1 owns 4..7
    host = ClusterHits(cluster=0, image_indices=np.array([0, 1, 5]), scores=np.array([0.1, 0.2, 0.9]), image_count=5,
                       query_words=words, postings=3, slots=np.array([0, 1, 4]), member_hits=2)
    home = ClusterHits(cluster=1, image_indices=np.array([4, 5]), scores=np.array([0.3, 0.05]), image_count=4,
                       query_words=words, postings=2)
    dummy = np.zeros((8, 4), np.float32)
    idx, merged = hybrid_merge([host, home], dummy[0], dummy, global_weight=0.0)
    assert sorted(idx.tolist()) == [0, 1, 4, 5]  # once each
    both = dict(zip(idx.tolist(), merged.tolist()))
    assert idx[0] != 5 and both[5] < both[4]  # its own cluster's low score, not the host's high one
    # with its own cluster not visited, the host's entry stands
    idx2, _ = hybrid_merge([host], dummy[0], dummy, global_weight=0.0)
    assert idx2[0] == 5


def test_an_orb_bundle_hosts_guests_in_its_binary_trees(tmp_path, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    model, _ = vgg16_gem64
    out = tmp_path / "orb.vfb"
    cfg = BuildConfig.preset("compact", clusters=3, depth=3, zstd_level=3, self_test_queries=0, redundancy=2,
                             features="orb")
    report = build_bundle(DATA / "gallery", out, metadata_csv=DATA / "gallery.csv", model_path=model, config=cfg, progress=False)
    assert report.routing["redundancy"]["guests"] > 0
    with Index.open(out) as index:
        assert index.bundle.local_config.kind == "orb" and index.bundle.n_guests == report.routing["redundancy"]["guests"]
        for path in _queries()[:6]:
            res = index.query(path, visit=index.n_clusters, top_k=index.n_images)
            ids = [h.image_index for h in res.hits]
            assert len(ids) == len(set(ids)) and res.place is not None
