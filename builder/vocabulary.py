"""Build side of the vocabulary: hierarchical k-means trees and per-cluster tf-idf indexes.

* :func:`train_vocabulary_tree` -- Nister-Stewenius hierarchical k-means (own vectorised
  numpy Lloyd iterations with k-means++ seeding; deterministic for a seed).
* :func:`build_cluster_index` -- quantise a cluster's images, idf, inverted file (CSR) and
  norms.
"""

from __future__ import annotations

import contextlib
from collections import deque

import numpy as np

from vforest.format.geometry import make_cluster_geometry
from vforest.format.model import ClusterIndex, InvertedFile, VocabularyTree
from vforest.sdk.vocabulary import VocabularyError, quantize

__all__ = ["train_vocabulary_tree", "build_cluster_index", "kmeans", "bow_blind_reason"]

# Hard cap on the number of tree nodes (branching ** depth leaves), so a typo such as
# depth=12 fails clearly instead of trying to allocate terabytes.
MAX_NODES = 5_000_000


def _sqdist(x: np.ndarray, c: np.ndarray, x2: np.ndarray) -> np.ndarray:
    d = x2[:, None] - 2.0 * (x @ c.T) + np.einsum("kd,kd->k", c, c)[None, :]
    np.maximum(d, 0.0, out=d)
    return d


def _one_blas_thread():
    """BLAS limited to one thread: the products with few centres below are memory-bound, so threads
    gain little, and their spin-waiting on a busy 2-core machine made tree training many times slower."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # no threadpoolctl: the library's default threads
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, *, n_iter: int = 20, tol: float = 1e-4):
    """Lloyd k-means with k-means++ seeding.  Returns (centres (k', dim) float32, labels).

    ``k' <= k``: clusters that end up empty are dropped.  ``x`` float32 (n, dim), n >= k.
    """
    with _one_blas_thread():
        return _lloyd(x, k, rng, n_iter, tol)


def _lloyd(x: np.ndarray, k: int, rng: np.random.Generator, n_iter: int, tol: float):
    n = x.shape[0]
    x2 = np.einsum("nd,nd->n", x, x)
    # k-means++ seeding (one candidate per step; vectorised distance updates)
    centres = np.empty((k, x.shape[1]), np.float32)
    first = int(rng.integers(n))
    centres[0] = x[first]
    closest = np.maximum(x2 - 2.0 * (x @ centres[0]) + x2[first], 0.0)
    for j in range(1, k):
        total = float(closest.sum())
        if total <= 0:
            idx = int(rng.integers(n))
        else:
            idx = int(np.searchsorted(np.cumsum(closest, dtype=np.float64), rng.random() * total))
            idx = min(idx, n - 1)
        centres[j] = x[idx]
        closest = np.minimum(closest, np.maximum(x2 - 2.0 * (x @ centres[j]) + x2[idx], 0.0))
    labels = np.zeros(n, np.int64)
    for it in range(n_iter):
        d = _sqdist(x, centres, x2)
        labels = np.argmin(d, axis=1)
        counts = np.bincount(labels, minlength=k)
        onehot = np.zeros((n, k), np.float32)
        onehot[np.arange(n), labels] = 1.0
        sums = (onehot.T @ x).astype(np.float64)
        new = centres.copy()
        nz = counts > 0
        new[nz] = (sums[nz] / counts[nz, None]).astype(np.float32)
        if (~nz).any():  # re-seed empty clusters at the points farthest from their centre
            far = np.argsort(-d[np.arange(n), labels], kind="stable")
            for slot, p in zip(np.nonzero(~nz)[0], far):
                new[slot] = x[p]
        shift = float(np.square(new - centres).sum())
        centres = new
        if shift <= tol * (float(np.square(centres).sum()) + 1e-12) and nz.all():
            break
    d = _sqdist(x, centres, x2)
    labels = np.argmin(d, axis=1)
    used = np.unique(labels)
    remap = np.full(k, -1, np.int64)
    remap[used] = np.arange(used.size)
    return centres[used], remap[labels]


def training_sample(x: np.ndarray, branching, depth, max_train_descriptors: int, seed: int):
    """Check a tree's shape parameters and draw the seeded training subset: (descriptors, rng).

    Shared by the float (hierarchical k-means) and binary (k-majority) trees."""
    if not (isinstance(branching, (int, np.integer)) and branching >= 2):
        raise VocabularyError(f"branching must be an integer >= 2, got {branching!r}")
    if not (isinstance(depth, (int, np.integer)) and depth >= 1):
        raise VocabularyError(f"depth must be an integer >= 1, got {depth!r}")
    if sum(branching ** level for level in range(depth + 1)) > MAX_NODES:
        raise VocabularyError(f"tree too large: branching={branching} depth={depth} exceeds {MAX_NODES} nodes")
    if max_train_descriptors < 1:
        raise VocabularyError("max_train_descriptors must be >= 1")
    rng = np.random.default_rng(seed)
    if x.shape[0] > max_train_descriptors:
        x = x[np.sort(rng.choice(x.shape[0], size=max_train_descriptors, replace=False))]
    return x, rng


def train_vocabulary_tree(
    descriptors: np.ndarray,
    branching: int,
    depth: int,
    *,
    seed: int = 0,
    max_train_descriptors: int = 200_000,
) -> VocabularyTree:
    """Hierarchical k-means vocabulary tree (Nister & Stewenius 2006).

    ``descriptors`` (n, dim) float; at most ``max_train_descriptors`` of them (a uniform
    random subset for ``seed``) are used.  Every node with at least ``branching``
    descriptors is split by k-means into up to ``branching`` children, down to
    ``depth`` levels; nodes with fewer descriptors than ``branching`` (or at full depth)
    become leaves.  Nodes are numbered breadth first; words are numbered in node order.
    Deterministic for a given seed and input.  Centres are stored as float16.
    """
    x = np.asarray(descriptors)
    if x.ndim != 2 or x.shape[0] == 0:
        raise VocabularyError(f"descriptors must be a non-empty 2-D array, got shape {x.shape}")
    x, rng = training_sample(x, branching, depth, max_train_descriptors, seed)
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(x).all():
        raise VocabularyError("descriptors contain NaN or inf")
    dim = x.shape[1]
    centres = [np.zeros(dim, np.float32)]
    children: list[list[int]] = [[-1] * branching]
    level = [0]
    members: dict[int, np.ndarray] = {0: np.arange(x.shape[0])}
    queue = deque([0])
    while queue:
        node = queue.popleft()
        idx = members.pop(node)
        if level[node] >= depth or idx.size < branching:
            continue
        sub = x[idx]
        # too few distinct points for k-means: keep as leaf
        node_rng = np.random.default_rng([seed, node])
        c, labels = kmeans(sub, branching, node_rng)
        if c.shape[0] < 2:
            continue
        for j in range(c.shape[0]):
            child = len(centres)
            centres.append(c[j])
            children.append([-1] * branching)
            level.append(level[node] + 1)
            children[node][j] = child
            members[child] = idx[labels == j]
            queue.append(child)
    children_arr = np.asarray(children, np.int32)
    is_leaf = (children_arr < 0).all(axis=1)
    node_word = np.full(len(centres), -1, np.int32)
    node_word[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    return VocabularyTree(
        branching=int(branching),
        depth=int(depth),
        centres=np.asarray(centres, np.float32).astype(np.float16),
        children=children_arr,
        node_word=node_word,
    )


def tree_trainer(local_config):
    """The tree trainer for a bundle's descriptor layout: float k-means, or binary k-majority (Hamming)."""
    if local_config.descriptor_layout == "bits-u8":
        from .binary_vocabulary import train_binary_tree

        return train_binary_tree
    return train_vocabulary_tree


def index_from_words(tree: VocabularyTree, words: np.ndarray, counts: np.ndarray, image_start: int,
                     idf: np.ndarray | None = None) -> ClusterIndex:
    """tf-idf vectors, CSR inverted file and norms of one cluster from quantised descriptors.

    ``words``: word id of every descriptor, images concatenated in order; ``counts[i]``:
    how many of them belong to cluster-local image i (may be 0).  No calibration.  Also
    used by ``benchmarks/eval_scale.py`` to index synthetic word streams.  ``idf``: weight by this
    (n_words,) idf instead of the images' own (a cluster's guests are weighted by their host's idf).
    """
    counts = np.asarray(counts, np.int64)
    words = np.asarray(words).astype(np.int64)
    n_img = int(counts.size)
    n_words = tree.n_words
    if int(counts.sum()) != words.size:
        raise VocabularyError(f"{words.size} words but image counts add up to {int(counts.sum())}")
    img_of = np.repeat(np.arange(n_img, dtype=np.int64), counts)
    key = words * n_img + img_of  # sorted keys: by word, then image
    ukey, kcount = np.unique(key, return_counts=True)
    w_of = ukey // n_img
    i_of = ukey % n_img
    if idf is None:
        docfreq = np.bincount(w_of, minlength=n_words)
        with np.errstate(divide="ignore"):
            idf = np.where(docfreq > 0, np.log(n_img / np.maximum(docfreq, 1)), 0.0)
    idf = np.asarray(idf, np.float64)
    tf = kcount / counts[i_of].astype(np.float64)
    wts = tf * idf[w_of]
    keep = wts > 0
    w_of, i_of, wts = w_of[keep], i_of[keep], wts[keep]
    offsets = np.zeros(n_words + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(w_of, minlength=n_words))
    l1 = np.bincount(i_of, weights=wts, minlength=n_img)
    l2 = np.sqrt(np.bincount(i_of, weights=wts * wts, minlength=n_img))
    return ClusterIndex(
        tree=tree,
        idf=idf.astype(np.float32),
        inverted=InvertedFile(offsets=offsets, images=i_of.astype(np.uint32), weights=wts.astype(np.float32)),
        image_start=int(image_start),
        image_count=n_img,
        image_norms_l1=l1.astype(np.float32),
        image_norms_l2=l2.astype(np.float32),
    )


def build_cluster_index(
    tree: VocabularyTree,
    image_descriptors: list[np.ndarray],
    image_start: int,
    *,
    keypoints: list[np.ndarray] | None = None,
    units_per_pixel: int = 8,
    idf: np.ndarray | None = None,
) -> ClusterIndex:
    """tf-idf index of one cluster's images (``idf``: weight by this one, e.g. a host's for its guests).

    ``image_descriptors[i]``: (n_i, dim) descriptors of cluster-local image i (n_i may be 0).
    idf[w] = log(N / N_w) with N_w the number of images containing word w (0 when N_w = 0).
    The inverted file holds, per word, the images with a positive weight tf*idf (postings
    of zero-weight words are omitted: they cannot contribute to any score), sorted by
    image.  Norms are of the full tf-idf vectors.  ``score_mean``/``score_std`` keep their
    neutral values 0 and 1: no query reads them (SPEC.md).  ``keypoints[i]`` ((n_i, >=2) x, y in the
    feature image's pixels): also attach the cluster's geometric record
    (:func:`vforest.format.geometry.make_cluster_geometry`), from the same quantisation.
    """
    n_img = len(image_descriptors)
    n_words = tree.n_words
    if n_img == 0:
        raise VocabularyError("a cluster needs at least one image")
    counts = np.asarray([np.asarray(d).shape[0] if np.asarray(d).ndim == 2 else -1 for d in image_descriptors])
    if (counts < 0).any():
        raise VocabularyError("every image's descriptors must be a 2-D array (n_i, dim)")
    dtype = np.uint8 if getattr(tree, "kind", "float") == "binary" else np.float32  # packed bits stay bits
    nonempty = [np.asarray(d, dtype) for d in image_descriptors if np.asarray(d).shape[0] > 0]
    allx = np.concatenate(nonempty) if nonempty else np.zeros((0, tree.centres.shape[1]), dtype)
    words = quantize(tree, allx)
    cluster = index_from_words(tree, words, counts, image_start, idf=idf)
    if keypoints is not None:
        if len(keypoints) != n_img:
            raise VocabularyError(f"{len(keypoints)} keypoint arrays for {n_img} images")
        bounds = np.concatenate([[0], np.cumsum(counts)])
        cluster.geometry = make_cluster_geometry(
            keypoints, [words[bounds[i]:bounds[i + 1]] for i in range(n_img)], units_per_pixel=units_per_pixel
        )
    return cluster


def bow_blind_reason(cluster: ClusterIndex) -> str | None:
    """Why bag-of-words cannot rank images inside ``cluster`` (None when it can), as words after "the cluster":
    idf = ln(N / N_w) is 0 for every word of a one-image cluster and for a word in every image, which has no postings."""
    if cluster.image_count < 2:
        return "holds one image"
    if cluster.inverted.images.size == 0:  # (or none of its images has local descriptors)
        return "has every visual word in all of its images"
    return None
