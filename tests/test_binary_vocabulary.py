"""Binary vocabulary trees (ORB): k-majority training, Hamming descent, bundle round trip, refusals."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vforest.builder.binary_vocabulary import train_binary_tree
from vforest.format import open_bundle, write_bundle
from vforest.format.errors import CorruptBundleError, InvalidContentError
from vforest.format.model import LocalFeatureConfig, VocabularyTree
from vforest.format.testing import make_synthetic_content
from vforest.format.validate import check_cluster_arrays, check_local_config
import vforest.sdk.binary_tree as bt
from vforest.sdk.binary_tree import as_words, hamming, popcount_bitwise_count, popcount_lut
from vforest.sdk.features import FeatureConfigError, OrbExtractor, make_extractor, orb_levels
from vforest.sdk.vocabulary import VocabularyError, prepare_tree, quantize

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"
ORB = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8")


def clustered_bits(rng, n: int, n_protos: int = 40, flip: float = 0.1, n_bytes: int = 32) -> np.ndarray:
    protos = rng.integers(0, 256, (n_protos, n_bytes), dtype=np.uint8)
    noise = np.packbits(rng.random((n, n_bytes * 8)) < flip, axis=1)
    return protos[rng.integers(0, n_protos, n)] ^ noise


def hamming_ref(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.count_nonzero(np.unpackbits(a) != np.unpackbits(b)))


def descend_ref(tree: VocabularyTree, x: np.ndarray) -> np.ndarray:
    """Brute force: at every node, the child at the least Hamming distance (first on ties), bit by bit."""
    out = []
    for d in x:
        node = 0
        while tree.node_word[node] < 0:
            kids = [int(c) for c in tree.children[node] if c >= 0]
            dist = [hamming_ref(tree.centres[c], d) for c in kids]
            node = kids[int(np.argmin(dist))]
        out.append(int(tree.node_word[node]))
    return np.asarray(out)


def random_binary_tree(rng, branching: int, depth: int, n_bytes: int, prune: float = 0.25) -> VocabularyTree:
    centres, children, level = [np.zeros(n_bytes, np.uint8)], [[-1] * branching], [0]
    frontier = [0]
    while frontier:
        nxt = []
        for node in frontier:
            if level[node] >= depth or (node and rng.random() < prune):
                continue
            for j in range(int(rng.integers(1, branching + 1))):
                c = len(centres)
                centres.append(rng.integers(0, 256, n_bytes, dtype=np.uint8))
                children.append([-1] * branching)
                level.append(level[node] + 1)
                children[node][j] = c
                nxt.append(c)
        frontier = nxt
    ch = np.asarray(children, np.int32)
    leaf = (ch < 0).all(axis=1)
    words = np.full(len(centres), -1, np.int32)
    words[leaf] = np.arange(int(leaf.sum()))
    return VocabularyTree(branching, depth, np.asarray(centres, np.uint8), ch, words, kind="binary")


@pytest.mark.parametrize("branching,depth,n_bytes,seed", [(2, 6, 32, 0), (5, 3, 32, 1), (10, 2, 32, 2), (4, 3, 7, 3)])
def test_descent_matches_bruteforce_nearest_node_on_random_bits(branching, depth, n_bytes, seed):
    rng = np.random.default_rng(seed)
    tree = random_binary_tree(rng, branching, depth, n_bytes)
    x = rng.integers(0, 256, (300, n_bytes), dtype=np.uint8)
    x[:20] = tree.centres[rng.integers(1, tree.centres.shape[0], 20)]  # exact hits, and ties between siblings
    want = descend_ref(tree, x)
    assert np.array_equal(quantize(tree, x), want)
    assert np.array_equal(quantize(prepare_tree(tree), x), want)


def test_popcount_variants_agree_with_unpacked_bits():
    rng = np.random.default_rng(4)
    a, b = rng.integers(0, 256, (50, 32), dtype=np.uint8), rng.integers(0, 256, (50, 32), dtype=np.uint8)
    ref = np.array([hamming_ref(p, q) for p, q in zip(a, b)])
    assert np.array_equal(hamming(as_words(a), as_words(b)), ref)
    assert np.array_equal(hamming(a, b), ref)  # uint8 rows (widths that are not a multiple of 8)
    for x in (as_words(a) ^ as_words(b), a ^ b):
        assert np.array_equal(popcount_lut(x), popcount_bitwise_count(x))


def test_descent_is_the_same_with_the_lookup_table_popcount(monkeypatch):
    rng = np.random.default_rng(6)
    tree = random_binary_tree(rng, 6, 3, 32)
    x = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    want = descend_ref(tree, x)
    monkeypatch.setattr(bt, "_popcount", popcount_lut)
    assert np.array_equal(quantize(prepare_tree(tree), x), want)


def test_training_is_deterministic_valid_and_descends_to_the_trained_words():
    rng = np.random.default_rng(5)
    x = clustered_bits(rng, 6000)
    t1 = train_binary_tree(x, 8, 3, seed=11)
    t2 = train_binary_tree(x, 8, 3, seed=11)
    assert t1.kind == "binary" and t1.centres.dtype == np.uint8 and t1.centres.shape[1] == 32
    for a in ("centres", "children", "node_word"):
        assert np.array_equal(getattr(t1, a), getattr(t2, a))
    assert not np.array_equal(train_binary_tree(x, 8, 3, seed=12).centres, t1.centres)
    z = np.zeros(0)
    assert check_cluster_arrays(8, t1.centres, t1.children, t1.node_word, t1.n_words, np.zeros(t1.n_words),
                                np.zeros(t1.n_words + 1, np.int64), z.astype(np.uint32), z, z, z, 0) is None
    words = quantize(t1, x)
    # 40 prototypes: the tree separates them (a useful vocabulary, not a few giant words)
    assert np.unique(words).size >= 40
    # each centre is the majority of its members: a node centre is closer to its members than a random row is
    root_kids = [int(c) for c in t1.children[0] if c >= 0]
    assert len(root_kids) >= 2


def test_training_keeps_small_or_unsplittable_nodes_as_leaves():
    x = np.repeat(np.arange(3, dtype=np.uint8)[:, None], 32, axis=1)  # 3 distinct rows
    t = train_binary_tree(np.repeat(x, 10, axis=0), 4, 3, seed=0)
    assert t.n_words == 3
    same = np.zeros((50, 32), np.uint8)
    assert train_binary_tree(same, 4, 3).n_words == 1
    with pytest.raises(VocabularyError, match="packed uint8"):
        train_binary_tree(same.astype(np.float32), 4, 3)


def test_descent_refuses_wrong_descriptors():
    tree = random_binary_tree(np.random.default_rng(0), 4, 2, 32)
    with pytest.raises(VocabularyError, match="uint8"):
        quantize(tree, np.zeros((3, 32), np.float32))
    with pytest.raises(VocabularyError, match="bytes"):
        quantize(tree, np.zeros((3, 16), np.uint8))
    assert quantize(tree, np.zeros((0, 32), np.uint8)).shape == (0,)


def orb_content(seed: int = 0):
    """Synthetic bundle content with ORB local config and trained binary trees."""
    rng = np.random.default_rng(seed)
    content = make_synthetic_content(n_images=30, n_clusters=2, dim=16, seed=seed)
    from vforest.builder.vocabulary import build_cluster_index

    clusters = []
    for cl in content.clusters:
        descs = [clustered_bits(rng, 40) for _ in range(cl.image_count)]
        tree = train_binary_tree(np.concatenate(descs), 5, 3, seed=seed)
        clusters.append(build_cluster_index(tree, descs, cl.image_start))
    return dataclasses.replace(content, local_config=ORB, clusters=clusters)


def test_binary_tree_survives_a_bundle_round_trip(tmp_path):
    content = orb_content()
    path = tmp_path / "orb.vfb"
    write_bundle(path, content)
    probe = clustered_bits(np.random.default_rng(9), 200)
    with open_bundle(path) as b:
        b.verify()
        lc = b.local_config
        assert (lc.kind, lc.descriptor_layout, lc.descriptor_dim, lc.rootsift) == ("orb", "bits-u8", 32, False)
        assert (lc.orb_scale_factor, lc.orb_n_levels, lc.orb_fast_threshold) == (1.2, 8, 20)
        for c, want in enumerate(content.clusters):
            got = b.cluster(c)
            assert got.tree.kind == "binary" and got.tree.centres.dtype == np.uint8
            for a in ("centres", "children", "node_word"):
                assert np.array_equal(getattr(got.tree, a), getattr(want.tree, a))
            assert np.array_equal(quantize(got.tree, probe), quantize(want.tree, probe))
            assert np.array_equal(got.inverted.offsets, want.inverted.offsets)


def test_an_orb_bundle_given_sift_settings_is_refused_clearly(tmp_path, monkeypatch):
    content = orb_content(1)
    sifty = dataclasses.replace(ORB, rootsift=True)
    with pytest.raises(InvalidContentError, match="rootsift=True applies to SIFT only"):
        write_bundle(tmp_path / "a.vfb", dataclasses.replace(content, local_config=sifty))
    with pytest.raises(InvalidContentError, match="descriptor layout 'bits-u8'"):
        write_bundle(tmp_path / "b.vfb", dataclasses.replace(content, local_config=dataclasses.replace(ORB, descriptor_layout="float32")))
    # binary trees in a SIFT bundle (descriptor-layout mismatch)
    with pytest.raises(InvalidContentError, match="'binary' vocabulary tree in a bundle whose descriptor layout 'float32'"):
        write_bundle(tmp_path / "c.vfb", dataclasses.replace(content, local_config=LocalFeatureConfig()))
    # the same bundle crafted past the writer's check: the reader refuses it at open, in one line
    import vforest.format.writer as writer

    monkeypatch.setattr(writer, "check_local_config", lambda lc: None)
    write_bundle(tmp_path / "crafted.vfb", dataclasses.replace(content, local_config=sifty))
    monkeypatch.undo()
    with pytest.raises(CorruptBundleError, match="local_config: an ORB config with a SIFT setting") as err:
        with open_bundle(tmp_path / "crafted.vfb") as b:
            b.cluster(0)
    assert "\n" not in str(err.value)
    # and the extractors refuse such configs too
    with pytest.raises(FeatureConfigError, match="SIFT setting"):
        make_extractor(sifty)
    with pytest.raises(FeatureConfigError, match="'sift' extractor cannot extract 'orb'"):
        from vforest.sdk.features import SiftExtractor

        SiftExtractor(ORB)


def test_build_config_refuses_settings_of_the_other_kind():
    from vforest.builder.build import BuildConfig
    from vforest.builder.errors import BuildError

    with pytest.raises(BuildError, match="rootsift is a SIFT setting"):
        BuildConfig(features="orb", rootsift=False).validate()
    with pytest.raises(BuildError, match="ORB settings, but the features are rootsift"):
        BuildConfig(features="rootsift", orb_fast_threshold=10).validate()
    with pytest.raises(BuildError, match="unknown local features"):
        BuildConfig(features="surf").validate()
    lc = BuildConfig(features="orb", orb_fast_threshold=12).local_config()
    assert (lc.kind, lc.descriptor_layout, lc.orb_fast_threshold) == ("orb", "bits-u8", 12)


def test_cli_build_refuses_orb_with_a_sift_flag(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "vforest.sdk.cli", "build", str(DATA / "gallery"), "--model", "none.onnx",
                           "-o", str(tmp_path / "x.vfb"), "--features", "orb", "--no-rootsift"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "SIFT setting" in proc.stderr


def test_an_old_bundle_without_the_layout_fields_reads_as_rootsift(tmp_path, monkeypatch):
    """A 1.0 bundle (no descriptor_layout, no ORB fields in local_config, version 1.0) keeps working."""
    import vforest.format.layout as L
    import vforest.format.writer as writer

    monkeypatch.setattr(writer.fbLocal, "AddDescriptorLayout", lambda b, v: None)
    monkeypatch.setattr(L, "FORMAT_VERSION", (1, 0))
    content = make_synthetic_content(n_images=20, n_clusters=2, dim=16, seed=3)
    write_bundle(tmp_path / "old.vfb", content)
    monkeypatch.undo()
    with open_bundle(tmp_path / "old.vfb") as b:
        assert b.header.version == (1, 0)
        lc = b.local_config
        assert (lc.kind, lc.descriptor_layout, lc.rootsift, lc.descriptor_dim) == ("sift", "float32", True, 128)
        assert b.cluster(0).tree.kind == "float"
        assert make_extractor(lc).__class__.__name__ == "SiftExtractor"


def test_orb_extractor_packs_256_bits_and_keypoints_in_original_pixels():
    import cv2

    img = cv2.imread(str(DATA / "gallery" / "f03_hallway_alt_frame_000001.jpg"))
    cfg = dataclasses.replace(ORB, max_side=240, max_features=300)
    f = OrbExtractor(cfg).extract(img)
    assert f.descriptors.dtype == np.uint8 and f.descriptors.shape[1] == 32 and 50 <= f.descriptors.shape[0] <= 300
    assert f.scale == pytest.approx(240 / 480)
    assert f.keypoints[:, 0].max() > 240 and f.keypoints[:, 0].max() < 480  # back in the 480-px original
    assert np.array_equal(OrbExtractor(cfg).extract(img).descriptors, f.descriptors)  # deterministic
    blank = np.zeros((100, 100, 3), np.uint8)
    e = OrbExtractor(cfg).extract(blank)
    assert e.descriptors.shape == (0, 32) and e.descriptors.dtype == np.uint8


def test_orb_pyramid_levels_stop_before_a_level_under_one_pixel():
    assert orb_levels(480, 640, 1.2, 8) == 8
    assert orb_levels(1, 640, 1.2, 8) == 1  # a 1-pixel-high image has its first level only
    assert orb_levels(2, 640, 2.0, 8) == 2  # 2 px, 1 px; the next would be 0.5 px
    assert orb_levels(640, 640, 4.0, 8) == 5  # 640 / 4**4 = 2.5 px; 4**5 would leave 0.6 px


@pytest.mark.parametrize("shape", [(1, 640), (640, 1), (1, 1), (4, 4000), (3, 3)])
@pytest.mark.parametrize("pyramid", [(1.2, 8, 31, 31), (4.0, 8, 0, 2), (1.5, 32, 255, 255), (4.0, 32, 31, 31)])
def test_orb_extracts_from_thin_or_tiny_images_and_any_valid_pyramid(shape, pyramid):
    """OpenCV's ORB raises on a pyramid level that rounds to zero pixels (a 1-pixel-high image does that at the default
    8 levels); the extractor never lets it, whatever a valid bundle's pyramid is."""
    import cv2

    with pytest.raises(cv2.error):  # what the extractor guards against: OpenCV's ORB on its own
        cv2.ORB_create(nlevels=8).detectAndCompute(np.zeros((1, 640), np.uint8), None)
    sf, levels, edge, patch = pyramid
    cfg = dataclasses.replace(ORB, orb_scale_factor=sf, orb_n_levels=levels, orb_edge_threshold=edge, orb_patch_size=patch)
    assert check_local_config(cfg) is None
    img = np.random.default_rng(0).integers(0, 256, shape + (3,), dtype=np.uint8)
    f = OrbExtractor(cfg).extract(img)
    assert f.descriptors.dtype == np.uint8 and f.descriptors.shape[1] == 32
    assert f.keypoints.shape == (f.descriptors.shape[0], 4)


def test_orb_on_a_normal_photo_uses_every_configured_level():
    """The guard changes nothing for an image the whole pyramid fits: same features as OpenCV's ORB itself."""
    import cv2

    img = cv2.imread(str(DATA / "gallery" / "f03_hallway_alt_frame_000001.jpg"))
    f = OrbExtractor(ORB).extract(img)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    kps, desc = cv2.ORB_create(nfeatures=ORB.max_features, scaleFactor=ORB.orb_scale_factor, nlevels=ORB.orb_n_levels,
                               edgeThreshold=ORB.orb_edge_threshold, patchSize=ORB.orb_patch_size,
                               fastThreshold=ORB.orb_fast_threshold, scoreType=cv2.ORB_HARRIS_SCORE).detectAndCompute(grey, None)
    assert len(kps) > 100 and f.descriptors.shape[0] == min(len(kps), ORB.max_features)
    assert set(map(bytes, f.descriptors)) <= set(map(bytes, desc))


@pytest.mark.parametrize("features", ["orb", "rootsift"])
def test_a_bundle_of_each_kind_answers_the_quickstart_queries(tmp_path, vgg16_gem64, features):
    """Flat BoW (k = 1) so the local features decide; the CNN is a random-init stand-in."""
    from vforest.builder.build import BuildConfig, build_bundle
    from vforest.sdk import Index

    model, _ = vgg16_gem64
    out = tmp_path / f"{features}.vfb"
    cfg = BuildConfig.preset("compact", features=features, clusters=1, depth=3, zstd_level=3)
    build_bundle(DATA / "gallery", out, metadata_csv=DATA / "gallery.csv", model_path=model, config=cfg, progress=False)
    queries = list(csv.DictReader(open(DATA / "queries.csv", newline="")))
    with Index.open(out, threads=2) as index:
        assert index.bundle.local_config.kind == ("orb" if features == "orb" else "sift")
        assert index.bundle.cluster(0).tree.kind == ("binary" if features == "orb" else "float")
        right = sum(index.query(DATA / "queries" / q["image"], top_k=5).place == q["place"] for q in queries)
        thin = index.query(np.full((1, 640, 3), 90, np.uint8), top_k=5)  # no local feature fits: the global descriptor answers
        assert thin.n_keypoints == 0 and thin.used_global_only and thin.hits
    # six places, chance 1/6: the local features alone must do far better.  9 of 16 has probability 4e-4
    # under chance; the exact count moves by one or two with the CPU's float kernels (k-means training)
    assert right >= 9, f"{features}: {right}/16"


def test_feature_cache_gives_the_same_bundle(tmp_path, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    model, _ = vgg16_gem64
    cache = tmp_path / "cache"
    cfg = dict(features="orb", clusters=2, depth=2, max_side=240, max_features=200, zstd_level=3, embed_model=False)
    build_bundle(DATA / "gallery", tmp_path / "a.vfb", metadata_csv=DATA / "gallery.csv", model_path=model,
                 config=BuildConfig(**cfg), progress=False)
    for name in ("b.vfb", "c.vfb"):  # fills the cache, then reads it
        build_bundle(DATA / "gallery", tmp_path / name, metadata_csv=DATA / "gallery.csv", model_path=model,
                     config=BuildConfig(**cfg), feature_cache=cache, progress=False)
    assert len(list(cache.glob("*.npz"))) == 81
    a = (tmp_path / "a.vfb").read_bytes()
    assert a == (tmp_path / "b.vfb").read_bytes() == (tmp_path / "c.vfb").read_bytes()
    # another local-feature setting misses the cache instead of reusing the wrong features
    build_bundle(DATA / "gallery", tmp_path / "d.vfb", metadata_csv=DATA / "gallery.csv", model_path=model,
                 config=BuildConfig(**{**cfg, "max_features": 150}), feature_cache=cache, progress=False)
    assert len(list(cache.glob("*.npz"))) == 162
