"""Method: vocabulary tree quantisation, tf-idf, inverted-file scoring, training."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.builder.vocabulary import build_cluster_index, train_vocabulary_tree
from vforest.format.model import ClusterIndex, InvertedFile, VocabularyTree
from vforest.sdk.vocabulary import VocabularyError, bow_vector, quantize, score_cluster


def random_tree(rng, branching, depth, dim=16, p_missing=0.25, p_early_leaf=0.2) -> VocabularyTree:
    """Random incomplete tree: missing children and leaves above full depth."""
    centres = [np.zeros(dim)]
    children = [[-1] * branching]
    level = [0]
    queue = [0]
    while queue:
        node = queue.pop(0)
        if level[node] >= depth or (node != 0 and rng.random() < p_early_leaf):
            continue
        slots = [j for j in range(branching) if rng.random() >= p_missing] or [int(rng.integers(branching))]
        for j in slots:
            child = len(centres)
            centres.append(rng.normal(size=dim))
            children.append([-1] * branching)
            level.append(level[node] + 1)
            children[node][j] = child
            queue.append(child)
    children = np.asarray(children, np.int32)
    is_leaf = (children < 0).all(axis=1)
    node_word = np.full(len(centres), -1, np.int32)
    node_word[is_leaf] = np.arange(is_leaf.sum())
    return VocabularyTree(branching, depth, np.asarray(centres).astype(np.float16), children, node_word)


def reference_quantize(tree: VocabularyTree, x: np.ndarray) -> np.ndarray:
    c = tree.centres.astype(np.float64)
    out = []
    for v in x.astype(np.float64):
        node = 0
        while tree.node_word[node] < 0:
            ch = [k for k in tree.children[node] if k >= 0]
            d = [np.sum((c[k] - v) ** 2) for k in ch]
            node = ch[int(np.argmin(d))]
        out.append(tree.node_word[node])
    return np.asarray(out)


def assert_same_words_up_to_ties(tree, x, got, want):
    """Equal word ids, except where two children are equidistant to within float error."""
    diff = np.nonzero(got != want)[0]
    assert diff.size <= max(1, x.shape[0] // 500), f"{diff.size} of {x.shape[0]} descriptors differ"
    c = tree.centres.astype(np.float64)
    leaf_of = {int(w): i for i, w in enumerate(tree.node_word) if w >= 0}
    for i in diff:  # the two leaves must be (almost) equally close
        a = np.sum((c[leaf_of[int(got[i])]] - x[i]) ** 2)
        b = np.sum((c[leaf_of[int(want[i])]] - x[i]) ** 2)
        assert abs(a - b) < 1e-3 * max(a, b, 1.0)


def _as(tree, layout):
    """The tree as quantize gets it: raw, or prepared in the fast or the compact layout."""
    from vforest.sdk.vocabulary import prepare_tree

    return tree if layout == "raw" else prepare_tree(tree, compact=(layout == "compact"))


@pytest.mark.parametrize("layout", ["raw", "fast", "compact"])
@pytest.mark.parametrize("branching,depth,seed", [(2, 5, 0), (3, 4, 1), (10, 3, 2), (10, 2, 3), (4, 1, 4)])
def test_quantize_matches_bruteforce_descent(branching, depth, seed, layout):
    rng = np.random.default_rng(seed)
    tree = random_tree(rng, branching, depth)
    x = rng.normal(size=(700, 16)).astype(np.float32)
    got = quantize(_as(tree, layout), x)
    assert got.dtype == np.int32 and got.shape == (700,)
    assert got.min() >= 0 and got.max() < tree.n_words
    assert_same_words_up_to_ties(tree, x, got, reference_quantize(tree, x))


@pytest.mark.parametrize("layout", ["raw", "fast", "compact"])
def test_quantize_incomplete_tree_with_early_leaves(layout):
    rng = np.random.default_rng(7)
    tree = random_tree(rng, 3, 4, p_missing=0.4, p_early_leaf=0.3)
    # node depths, to check the fixture really has leaves above full depth and missing children
    depth_of = np.zeros(tree.centres.shape[0], int)
    for node in range(tree.centres.shape[0]):
        for ch in tree.children[node]:
            if ch >= 0:
                depth_of[ch] = depth_of[node] + 1
    leaves = tree.node_word >= 0
    assert (depth_of[leaves] < tree.depth).any() and (depth_of[leaves] == tree.depth).any()
    assert ((tree.children < 0) & (tree.node_word < 0)[:, None]).any()
    x = rng.normal(size=(2000, 16)).astype(np.float32)
    words = quantize(_as(tree, layout), x)
    assert_same_words_up_to_ties(tree, x, words, reference_quantize(tree, x))
    assert len(np.unique(words)) > 1
    if layout != "raw":  # the layouts are the same arithmetic on the same float32 values
        assert np.array_equal(words, quantize(tree, x))


@pytest.mark.parametrize("compact", [False, True])
def test_corrupt_trees_are_vocabulary_errors(compact):
    from vforest.sdk.vocabulary import prepare_tree

    ch = np.array([[1, 2], [-1, -1], [-1, -1]], np.int32)
    nw = np.array([-1, 0, 1], np.int32)
    bad = {
        "dimension 0": VocabularyTree(2, 1, np.zeros((3, 0), np.float16), ch, nw),
        "not finite": VocabularyTree(2, 1, np.array([[0, 0], [np.inf, 0], [1, 1]], np.float16), ch, nw),
        "out of range": VocabularyTree(2, 1, np.zeros((3, 2), np.float16), np.array([[1, 5], [-1, -1], [-1, -1]], np.int32), nw),
        "no children": VocabularyTree(2, 1, np.zeros((3, 2), np.float16), np.full((3, 2), -1, np.int32), nw),
    }
    for what, tree in bad.items():
        with pytest.raises(VocabularyError, match=what):
            prepare_tree(tree, compact=compact)


def test_prepared_layouts_memory():
    from vforest.sdk.vocabulary import prepare_tree

    tree = random_tree(np.random.default_rng(3), 10, 3)
    fast, compact = prepare_tree(tree), prepare_tree(tree, compact=True)
    assert not fast.compact and compact.compact
    assert compact.tables.centres.nbytes == tree.centres.nbytes  # the float16 rows themselves
    assert fast.tables.centres.dtype == np.float32 and fast.tables.centres.nbytes >= 2 * tree.centres.nbytes - 4 * 16 * 10
    assert compact.nbytes < fast.nbytes
    assert compact.tables.centres.base is not None  # a view of the tree's own centres, not a copy
    assert np.shares_memory(compact.tables.centres, tree.centres)


def test_quantize_chunking_and_empty_and_errors():
    rng = np.random.default_rng(1)
    tree = random_tree(rng, 4, 3)
    x = rng.normal(size=(20000, 16)).astype(np.float32)  # > one internal chunk
    w = quantize(tree, x)
    assert np.array_equal(w[:300], quantize(tree, x[:300]))
    assert np.array_equal(w[-300:], quantize(tree, x[-300:]))
    assert quantize(tree, np.zeros((0, 16), np.float32)).shape == (0,)
    with pytest.raises(VocabularyError, match="descriptor dimension 15 != vocabulary dimension 16"):
        quantize(tree, np.zeros((3, 15), np.float32))
    with pytest.raises(VocabularyError, match="descriptors contain NaN or inf"):
        quantize(tree, np.full((2, 16), np.nan, np.float32))
    with pytest.raises(VocabularyError, match=r"descriptors must be a 2-D array \(n, 16\), got shape \(16,\)"):
        quantize(tree, np.zeros(16, np.float32))


def test_bow_vector_tfidf_values():
    idf = np.array([0.5, 1.0, 2.0, 0.0, 3.0], np.float32)
    ids, w = bow_vector(np.array([4, 1, 1, 2, 1, 3, 4, 4, 4, 4]), idf)
    assert ids.dtype == np.int32 and w.dtype == np.float32
    assert ids.tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(w, [3 / 10 * 1.0, 1 / 10 * 2.0, 0.0, 5 / 10 * 3.0], rtol=1e-6)
    e_ids, e_w = bow_vector(np.zeros(0, np.int32), idf)
    assert e_ids.size == 0 and e_w.size == 0
    with pytest.raises(VocabularyError):
        bow_vector(np.array([5]), idf)


def dense_tfidf(words_per_image, n_words):
    n = len(words_per_image)
    tf = np.zeros((n, n_words))
    for i, w in enumerate(words_per_image):
        if len(w):
            tf[i] = np.bincount(w, minlength=n_words) / len(w)
    df = (tf > 0).sum(axis=0)
    idf = np.where(df > 0, np.log(n / np.maximum(df, 1)), 0.0)
    return tf * idf, idf


def make_cluster_from_words(words_per_image, n_words, image_start=0):
    """ClusterIndex from word lists, through the real builder (tree = flat, n_words leaves)."""
    # A depth-1 tree whose leaves are one-hot centres: descriptor e_w quantises to word w.
    dim = n_words
    centres = np.vstack([np.zeros((1, dim)), np.eye(dim)]).astype(np.float16)
    children = np.full((n_words + 1, n_words), -1, np.int32)
    children[0] = np.arange(1, n_words + 1)
    node_word = np.concatenate([[-1], np.arange(n_words)]).astype(np.int32)
    tree = VocabularyTree(n_words, 1, centres, children, node_word)
    descs = [np.eye(dim, dtype=np.float32)[np.asarray(w, int)].reshape(-1, dim) for w in words_per_image]
    return build_cluster_index(tree, descs, image_start), tree


@pytest.mark.parametrize("metric", ["l1", "l2"])
def test_score_cluster_equals_dense_reference(metric):
    rng = np.random.default_rng(3)
    n_words, n_img = 40, 30
    words = [rng.integers(0, n_words, size=rng.integers(0, 25)) for _ in range(n_img)]
    words[4] = np.array([], int)  # an image without descriptors
    cluster, tree = make_cluster_from_words(words, n_words, image_start=100)
    D, idf = dense_tfidf(words, n_words)
    np.testing.assert_allclose(cluster.idf, idf, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cluster.image_norms_l1, D.sum(1), rtol=1e-5, atol=1e-6)
    for _ in range(5):
        qw = rng.integers(0, n_words, size=15)
        ids, w = bow_vector(qw, cluster.idf)
        q = np.zeros(n_words)
        q[ids] = w
        if metric == "l1":
            qn, Dn = q / q.sum(), D / np.where(D.sum(1, keepdims=True) > 0, D.sum(1, keepdims=True), 1)
            ref = 1 - 0.5 * np.abs(qn[None] - Dn).sum(1)  # DBoW2 formula, dense
            ref[D.sum(1) == 0] = 0
        else:
            nq = np.linalg.norm(q)
            nd = np.linalg.norm(D, axis=1)
            ref = (D @ q) / (nq * np.where(nd > 0, nd, 1))
        local, scores = score_cluster(cluster, ids, w, metric=metric)
        assert local.dtype == np.int64 and scores.dtype == np.float32
        assert np.all(np.diff(local) > 0)
        shares = np.nonzero(((D > 0) & (q[None] > 0)).any(1))[0]
        assert local.tolist() == shares.tolist()
        np.testing.assert_allclose(scores, ref[local], rtol=1e-4, atol=1e-6)
        # non-returned images score 0 in the dense reference
        others = np.setdiff1d(np.arange(n_img), local)
        np.testing.assert_allclose(ref[others], 0, atol=1e-6)


def test_score_cluster_rejects_bad_input_and_handles_empty():
    cluster, _ = make_cluster_from_words([[0, 1], [2, 3]], 4)
    loc, sc = score_cluster(cluster, np.zeros(0, np.int32), np.zeros(0, np.float32))
    assert loc.size == 0 and sc.size == 0
    with pytest.raises(VocabularyError):
        score_cluster(cluster, np.array([9]), np.array([1.0]))
    with pytest.raises(VocabularyError):
        score_cluster(cluster, np.array([0]), np.array([1.0]), metric="cosine")


def test_trained_tree_self_query_ranks_itself_first():
    rng = np.random.default_rng(0)
    # 40 "images", each a noisy set of descriptors around its own modes
    modes = rng.random((400, 32)).astype(np.float32)
    imgs = [modes[rng.choice(400, 60)] + 0.02 * rng.normal(size=(60, 32)).astype(np.float32) for _ in range(40)]
    tree = train_vocabulary_tree(np.concatenate(imgs), 5, 3, seed=0)
    assert tree.centres.dtype == np.float16
    assert tree.n_words > 25
    cluster = build_cluster_index(tree, imgs, image_start=0)
    for metric in ("l1", "l2"):
        for i in range(0, 40, 7):
            ids, w = bow_vector(quantize(tree, imgs[i]), cluster.idf)
            local, scores = score_cluster(cluster, ids, w, metric=metric)
            assert local[np.argmax(scores)] == i
            assert scores.max() == pytest.approx(1.0, abs=1e-4)


def test_training_is_deterministic_and_seed_matters():
    rng = np.random.default_rng(5)
    x = rng.random((3000, 16)).astype(np.float32)
    a = train_vocabulary_tree(x, 4, 3, seed=11, max_train_descriptors=2000)
    b = train_vocabulary_tree(x, 4, 3, seed=11, max_train_descriptors=2000)
    c = train_vocabulary_tree(x, 4, 3, seed=12, max_train_descriptors=2000)
    assert np.array_equal(a.centres, b.centres) and np.array_equal(a.children, b.children)
    assert np.array_equal(a.node_word, b.node_word)
    assert not (a.centres.shape == c.centres.shape and np.array_equal(a.centres, c.centres))


def test_small_nodes_become_leaves_and_tree_is_valid():
    rng = np.random.default_rng(2)
    x = rng.random((37, 8)).astype(np.float32)
    tree = train_vocabulary_tree(x, 10, 4, seed=0)
    # root splits 37 points into <= 10 children; children with < 10 points are leaves
    assert tree.n_words >= 2
    assert tree.children.shape == (tree.centres.shape[0], 10)
    internal = tree.node_word < 0
    assert (tree.children[internal] >= 0).any(axis=1).all()
    assert (tree.children[~internal] < 0).all()
    assert sorted(tree.node_word[~internal].tolist()) == list(range(tree.n_words))
    w = quantize(tree, x)
    assert np.array_equal(w, reference_quantize(tree, x))


def test_training_rejects_bad_parameters():
    x = np.random.default_rng(0).random((100, 8)).astype(np.float32)
    for kwargs in ({"branching": 1, "depth": 2}, {"branching": 10, "depth": 0}, {"branching": 10, "depth": 12}):
        with pytest.raises(VocabularyError):
            train_vocabulary_tree(x, **kwargs)
    with pytest.raises(VocabularyError):
        train_vocabulary_tree(np.zeros((0, 8), np.float32), 4, 2)


def test_build_cluster_index_empty_images_and_csr():
    rng = np.random.default_rng(4)
    x = rng.random((500, 8)).astype(np.float32)
    tree = train_vocabulary_tree(x, 4, 2, seed=0)
    imgs = [x[:100], np.zeros((0, 8), np.float32), x[100:300], x[300:]]
    c = build_cluster_index(tree, imgs, image_start=7)
    assert c.image_start == 7 and c.image_count == 4
    inv = c.inverted
    assert inv.offsets.shape == (tree.n_words + 1,) and inv.offsets[0] == 0 and np.all(np.diff(inv.offsets) >= 0)
    assert inv.offsets[-1] == inv.images.size == inv.weights.size
    assert inv.images.dtype == np.uint32 and inv.weights.dtype == np.float32
    assert 1 not in inv.images.tolist()  # the empty image has no postings
    assert c.image_norms_l1[1] == 0 and c.image_norms_l2[1] == 0
    assert np.isfinite(c.score_mean) and c.score_std > 0
