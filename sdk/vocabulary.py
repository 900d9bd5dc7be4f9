"""Vocabulary-tree runtime: quantisation, bag-of-words vectors, inverted-file scoring.

numpy only.  The tree layout is the one of :class:`vforest.format.model.VocabularyTree`
(flat node arrays, node 0 = root, ``children[i, j] == -1`` for a missing child,
``node_word[i] >= 0`` for leaves, leaves may sit above ``depth``).

* :func:`quantize` -- vectorised level-by-level descent of all descriptors at once; a binary
  tree (``kind == "binary"``, packed bits, Hamming) descends in :mod:`vforest.sdk.binary_tree`.
* :func:`bow_vector` -- tf-idf bag of words of one image (tf = count / words in the image).
* :func:`score_cluster` -- score a query BoW against one cluster through its inverted
  file only (cost proportional to the postings of the query's words, never a dense pass).
"""

from __future__ import annotations

import numpy as np

from vforest.format.model import ClusterIndex, VocabularyTree
from vforest.sdk.binary_tree import PreparedBinaryTree, prepare_binary_tree, quantize_binary

__all__ = ["VocabularyError", "PreparedTree", "prepare_tree", "quantize", "bow_vector", "score_cluster", "METRICS",
           "TREE_KINDS", "tree_kind"]

METRICS = ("l1", "l2")
TREE_KINDS = ("float", "binary")

# Descriptors are descended in chunks so the per-level (chunk, branching, dim) gather stays small
# (4096 x 10 x 128 x (2 + 4) B = 31 MB) whatever the number of descriptors.
_CHUNK = 4096


_CACHE_VERSION = 3


class VocabularyError(ValueError):
    """Bad input to the vocabulary runtime (shape, dtype, NaN, corrupt tree)."""


def _widen_cv2(a: np.ndarray) -> np.ndarray:
    import cv2

    flat = np.ascontiguousarray(a).reshape(-1, a.shape[-1])
    return np.asarray(cv2.add(flat, 0.0, dtype=cv2.CV_32F)).reshape(a.shape)


def _pick_widen():
    """float16 -> float32 for the gathered child blocks.

    numpy's cast is scalar code; OpenCV converts with SIMD, several times faster, so gathering
    float16 and widening costs about what gathering a float32 copy does, and a cached tree needs
    no float32 copy of its centres.  Used only after checking,
    on this machine's OpenCV, that it is exact (x + 0 in float32 is x) for every float16 bit
    pattern class that occurs (normal, subnormal, zero, large).
    """
    probe = np.array([[0.0, -0.0, 1.0, -2.5, 6.1e-5, 5.96e-8, 65504.0, -3.14159, 0.1, 1e-3, 255.0, 0.5]], np.float16)
    probe = np.repeat(probe, 3, axis=0)
    try:
        got = _widen_cv2(probe)
        if got.dtype == np.float32 and got.shape == probe.shape and np.array_equal(got, probe.astype(np.float32)):
            return _widen_cv2
    except Exception:  # noqa: BLE001 - an OpenCV without float16 arithmetic: numpy it is
        pass
    return lambda a: a.astype(np.float32)


_widen = _pick_widen()


class _Tables:
    """Validated descent tables of one tree (see :func:`_build_tables`)."""

    __slots__ = ("centres", "cn", "ch", "row", "node_word", "is_leaf", "dim", "compact", "nbytes", "node_dtype")

    def children_of(self, r):
        """float32 centres of the children of internal row(s) ``r``: shape (*r.shape, branching, dim)."""
        if not self.compact:
            return self.centres[r]
        ids = self.ch[r]
        return _widen(self.centres[ids].view(self.node_dtype).reshape(*ids.shape, self.dim))


def _build_tables(tree: VocabularyTree, compact: bool) -> _Tables:
    """Validate a tree and build what the descent needs.

    ``ch[r]`` (branching,) child node ids of internal node r (missing children point at node 0
    and are masked by an infinite norm), ``cn[r]`` the children's squared norms (float32, inf
    where missing), ``row[node]`` maps a node to its internal row (-1 for leaves).  The centres:

    * ``compact=False``: float32 blocks ``(n_internal, branching, dim)`` of each internal node's
      children (zero where missing), so a level gathers one contiguous block per descriptor.
      Fastest descent; costs a float32 copy of the centres (5.6 MB for 10^4 words x 128-D).
    * ``compact=True``: the tree's own array (float16 in a bundle, not copied), viewed as one
      opaque item per row so a gather copies whole rows; each level widens only the gathered
      block to float32.  Half the memory, for a slightly slower descent (the widening per level).
    """
    centres = np.asarray(tree.centres)
    children = np.asarray(tree.children)
    node_word = np.asarray(tree.node_word)
    if centres.ndim != 2 or children.ndim != 2 or node_word.ndim != 1:
        raise VocabularyError("corrupt vocabulary tree: centres must be 2-D, children 2-D, node_word 1-D")
    if centres.shape[1] == 0:
        raise VocabularyError("corrupt vocabulary tree: node centres have dimension 0")
    if centres.dtype not in (np.float16, np.float32):
        centres = centres.astype(np.float32)
    centres = np.ascontiguousarray(centres)  # a bundle's array already is: no copy
    n_nodes = centres.shape[0]
    if children.shape[0] != n_nodes or node_word.shape[0] != n_nodes or n_nodes == 0:
        raise VocabularyError(
            f"corrupt vocabulary tree: {n_nodes} centres, {children.shape[0]} children rows, "
            f"{node_word.shape[0]} node_word entries"
        )
    if children.size and (children.max() >= n_nodes or children.min() < -1):
        raise VocabularyError("corrupt vocabulary tree: child index out of range")
    is_leaf = node_word >= 0
    internal = np.nonzero(~is_leaf)[0]
    ch = children[internal].astype(np.int64)
    valid = ch >= 0
    if internal.size and not valid.any(axis=1).all():
        raise VocabularyError("corrupt vocabulary tree: an internal node has no children")
    row = np.full(n_nodes, -1, np.int64)
    row[internal] = np.arange(internal.size)
    filled = np.where(valid, ch, 0)
    t = _Tables()
    if compact:
        norms = np.empty(n_nodes, np.float32)
        for s in range(0, n_nodes, 8192):  # widen in slices: no full float32 copy, even transiently
            c = _widen(centres[s:s + 8192])
            norms[s:s + 8192] = np.einsum("nd,nd->n", c, c)
        t.centres = centres.view(np.dtype((np.void, centres.shape[1] * centres.itemsize))).reshape(-1)
    else:
        # widen once (numpy's float16 cast is the slow part), then one gather of whole child blocks
        c32 = _widen(centres) if centres.dtype != np.float32 else centres
        norms = np.einsum("nd,nd->n", c32, c32)
        t.centres = c32[filled]
        t.centres[~valid] = 0.0
        del c32
    if not np.isfinite(norms).all():
        raise VocabularyError("corrupt vocabulary tree: a node centre is not finite")
    t.cn = np.where(valid, norms[filled], np.float32(np.inf)).astype(np.float32)
    t.ch, t.row, t.node_word, t.is_leaf = filled, row, node_word.astype(np.int32), is_leaf
    t.dim, t.compact = int(centres.shape[1]), bool(compact)
    t.node_dtype = centres.dtype
    t.nbytes = int(sum(a.nbytes for a in (t.centres, t.cn, t.ch, t.row, t.node_word, t.is_leaf)))
    return t


def _tree_cache(tree: VocabularyTree) -> _Tables:
    """Fast (``compact=False``) tables of a raw tree, cached on the tree object."""
    key = (_CACHE_VERSION, id(tree.centres), id(tree.children), id(tree.node_word))
    cached = tree.__dict__.get("_vforest_quantize_cache")
    if cached is not None and cached[0] == key:
        return cached[1]
    value = _build_tables(tree, compact=False)
    tree.__dict__["_vforest_quantize_cache"] = (key, value)
    return value


class PreparedTree:
    """What :func:`quantize` needs of a tree, and nothing else (see :func:`prepare_tree`).

    It does not reference the tree's decoded node centres unless ``compact`` (then it *is* them,
    reinterpreted), so a cache of prepared trees never holds the float16 centres and a float32
    copy of them at once.
    """

    __slots__ = ("tables", "branching", "depth", "n_words", "nbytes", "compact")

    def __init__(self, tables: _Tables, branching: int, depth: int) -> None:
        self.tables = tables
        self.branching = int(branching)
        self.depth = int(depth)
        self.n_words = int(tables.is_leaf.sum())
        self.nbytes = tables.nbytes
        self.compact = tables.compact


def prepare_tree(tree: "VocabularyTree | PreparedTree | PreparedBinaryTree", *, compact: bool = False):
    """Validate a vocabulary tree and build its descent tables (see :func:`_build_tables`).

    ``compact=True`` keeps the centres at their stored precision (half the memory of the default
    float32 blocks, a slightly slower descent, identical words).  A binary tree
    (``tree.kind == "binary"``) gets :func:`vforest.sdk.binary_tree.prepare_binary_tree` (its packed
    bits are already compact; ``compact`` does not apply)."""
    if isinstance(tree, (PreparedTree, PreparedBinaryTree)):
        return tree
    kind = tree_kind(tree)
    if kind == "binary":
        return prepare_binary_tree(tree)
    return PreparedTree(_build_tables(tree, compact=compact), tree.branching, tree.depth)


def tree_kind(tree) -> str:
    """``"float"`` (L2 on float centres) or ``"binary"`` (Hamming on packed bits) of a tree or prepared tree."""
    if isinstance(tree, PreparedBinaryTree):
        return "binary"
    if isinstance(tree, PreparedTree):
        return "float"
    kind = getattr(tree, "kind", "float") or "float"
    if kind not in TREE_KINDS:
        raise VocabularyError(f"unknown vocabulary tree kind {kind!r}; expected one of {TREE_KINDS}")
    return kind


def _binary_cache(tree: VocabularyTree) -> PreparedBinaryTree:
    key = (_CACHE_VERSION, "binary", id(tree.centres), id(tree.children), id(tree.node_word))
    cached = tree.__dict__.get("_vforest_quantize_cache")
    if cached is not None and cached[0] == key:
        return cached[1]
    value = prepare_binary_tree(tree)
    tree.__dict__["_vforest_quantize_cache"] = (key, value)
    return value


def quantize(tree: "VocabularyTree | PreparedTree", descriptors: np.ndarray) -> np.ndarray:
    """Word id of every descriptor: greedy descent to the nearest child (squared L2) per level.

    Parameters
    ----------
    tree : VocabularyTree or PreparedTree
        Flat tree (see module docstring); centres may be float16.
    descriptors : (n, dim) float array
        ``dim`` must equal the tree's centre dimension.  ``n == 0`` is allowed.

    Returns
    -------
    (n,) int32 word ids in ``[0, tree.n_words)``.

    All descriptors descend together: at each level the centres of the current node's
    children are gathered for every descriptor still at an internal node (shape
    ``(m, branching, dim)``) and the nearest valid child (``children != -1``) is taken.
    Descriptors that reach a leaf above full depth stop there.  Ties go to the lowest
    child slot.
    """
    if tree_kind(tree) == "binary":
        return quantize_binary(tree if isinstance(tree, PreparedBinaryTree) else _binary_cache(tree), descriptors)
    tb = tree.tables if isinstance(tree, PreparedTree) else _tree_cache(tree)
    cn, ch_tab, row, node_word, is_leaf, dim = tb.cn, tb.ch, tb.row, tb.node_word, tb.is_leaf, tb.dim
    children_of = tb.children_of
    x = np.asarray(descriptors)
    if x.ndim != 2:
        raise VocabularyError(f"descriptors must be a 2-D array (n, {dim}), got shape {x.shape}")
    if x.shape[1] != dim:
        raise VocabularyError(f"descriptor dimension {x.shape[1]} != vocabulary dimension {dim}")
    if x.dtype.kind not in "fiu":
        raise VocabularyError(f"descriptors must be numeric, got dtype {x.dtype}")
    x = np.asarray(x, dtype=np.float32)
    n = x.shape[0]
    out = np.empty(n, dtype=np.int32)
    if n == 0:
        return out
    if not np.isfinite(x).all():
        raise VocabularyError("descriptors contain NaN or inf")
    max_steps = max(int(tree.depth), 1) * 4 + 16
    for s in range(0, n, _CHUNK):
        xc = x[s:s + _CHUNK]
        node = np.zeros(xc.shape[0], dtype=np.int64)
        active = np.nonzero(~is_leaf[node])[0]
        steps = 0
        while active.size:
            if steps >= max_steps:  # deeper than any sane tree: a cycle
                raise VocabularyError("corrupt vocabulary tree: descent does not terminate")
            r = row[node[active]]
            xa = xc[active] if active.size != xc.shape[0] else xc
            # |x - c|^2 - |x|^2 = |c|^2 - 2 x.c  (|x|^2 is the same for all children)
            if r[0] == r[-1] and (r == r[0]).all():  # all at one node (always at the root)
                cc = children_of(r[0])
                d = cn[r[0]][None, :] - 2.0 * (xa @ cc.T)
                best = np.argmin(d, axis=1)
                node[active] = ch_tab[r[0]][best]
            else:
                cc = children_of(r)  # (m, branching, dim) float32
                d = cn[r] - 2.0 * np.matmul(cc, xa[:, :, None])[:, :, 0]
                best = np.argmin(d, axis=1)
                node[active] = ch_tab[r, best]
            active = active[~is_leaf[node[active]]]
            steps += 1
        out[s:s + _CHUNK] = node_word[node]
    return out


def bow_vector(words: np.ndarray, idf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tf-idf bag of words of one image.

    ``words``: (n,) word ids of the image's descriptors (output of :func:`quantize`).
    ``idf``: (n_words,) idf of the vocabulary.  Returns ``(word_ids, weights)``:
    word_ids int32 sorted unique, weights float32 = (count / n) * idf[word].
    An empty ``words`` gives two empty arrays.  Words with idf 0 are kept (weight 0).
    """
    w = np.asarray(words)
    idf = np.asarray(idf)
    if w.ndim != 1:
        raise VocabularyError(f"words must be 1-D, got shape {w.shape}")
    if w.size == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.float32)
    if w.dtype.kind not in "iu":
        raise VocabularyError(f"words must be integers, got dtype {w.dtype}")
    if w.min() < 0 or w.max() >= idf.shape[0]:
        raise VocabularyError(f"word id out of range [0, {idf.shape[0]})")
    ids, counts = np.unique(w, return_counts=True)
    weights = (counts.astype(np.float64) / w.size) * idf[ids].astype(np.float64)
    return ids.astype(np.int32), weights.astype(np.float32)


def _gather_postings(cluster: ClusterIndex, word_ids: np.ndarray, weights: np.ndarray):
    """Concatenated postings of the query words: (local image, db weight, query weight)."""
    inv = cluster.inverted
    offsets = np.asarray(inv.offsets)
    n_words = offsets.shape[0] - 1
    if word_ids.size and (word_ids.min() < 0 or word_ids.max() >= n_words):
        raise VocabularyError(f"query word id out of range [0, {n_words})")
    starts = offsets[word_ids].astype(np.int64)
    lengths = offsets[word_ids + 1].astype(np.int64) - starts
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32)
    # idx = concatenation of ranges [start_k, start_k + len_k)
    cum = np.cumsum(lengths)
    idx = np.arange(total, dtype=np.int64) + np.repeat(starts - (cum - lengths), lengths)
    imgs = np.asarray(inv.images)[idx].astype(np.int64)
    dw = np.asarray(inv.weights)[idx].astype(np.float32)
    qw = np.repeat(weights, lengths)
    return imgs, dw, qw


def score_cluster(
    cluster: ClusterIndex,
    word_ids: np.ndarray,
    weights: np.ndarray,
    metric: str = "l1",
    image_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Score a query bag of words against every image of one cluster via its inverted file.

    ``image_mask`` (optional, (image_count,) bool by cluster-local index): a filter's per-cluster
    bitmap; postings of images outside it are dropped before scoring.

    Parameters
    ----------
    cluster : ClusterIndex
    word_ids, weights : output of :func:`bow_vector` with ``cluster.idf``.
    metric : "l1" (default) | "l2"
        * "l1": DBoW2 / Nister-Stewenius normalised L1 score
          ``s = 1 - 0.5 * | q/|q|_1 - d/|d|_1 |_1 = sum_common min(q_i/|q|_1, d_i/|d|_1)``, in [0, 1].
          This is the paper's score (the L1 distance between the L1-normalised TF-IDF vectors of query
          and image, eq. 10) mapped to a similarity: ``s = 1 - dist / 2``, so the ranking is the same.
        * "l2": cosine similarity ``q.d / (|q|_2 |d|_2)``, in [0, 1].

    Returns
    -------
    (local_image_idx int64 ascending, scores float32): only images that share at least
    one word of positive weight with the query (zero-weight postings are not stored).
    Local indices are cluster-local; global = ``cluster.image_start + local``.
    """
    if metric not in METRICS:
        raise VocabularyError(f"unknown metric {metric!r}; expected one of {METRICS}")
    word_ids = np.asarray(word_ids)
    weights = np.asarray(weights, dtype=np.float32)
    if word_ids.ndim != 1 or weights.shape != word_ids.shape:
        raise VocabularyError(f"word_ids and weights must be 1-D of equal length, got {word_ids.shape} and {weights.shape}")
    empty = (np.zeros(0, np.int64), np.zeros(0, np.float32))
    if word_ids.size == 0:
        return empty
    if word_ids.dtype.kind not in "iu":
        raise VocabularyError(f"word_ids must be integers, got dtype {word_ids.dtype}")
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise VocabularyError("query weights must be finite and non-negative")
    keep = weights > 0
    word_ids = word_ids[keep].astype(np.int64)
    weights = weights[keep]
    if metric == "l1":
        qn = float(weights.sum(dtype=np.float64))
    else:
        qn = float(np.sqrt(np.square(weights, dtype=np.float64).sum()))
    if qn <= 0:
        return empty
    imgs, dw, qw = _gather_postings(cluster, word_ids, weights)
    if image_mask is not None and imgs.size:
        if image_mask.shape != (int(cluster.image_count),):
            raise VocabularyError(f"image_mask: shape {image_mask.shape}, expected ({int(cluster.image_count)},)")
        keep = image_mask[imgs]
        imgs, dw, qw = imgs[keep], dw[keep], qw[keep]
    if imgs.size == 0:
        return empty
    count = int(cluster.image_count)
    if metric == "l1":
        norms = np.asarray(cluster.image_norms_l1, dtype=np.float32)[imgs]
        with np.errstate(divide="ignore", invalid="ignore"):
            dn = np.where(norms > 0, dw / norms, 0.0)
        contrib = np.minimum(qw / np.float32(qn), dn)
    else:
        norms = np.asarray(cluster.image_norms_l2, dtype=np.float32)[imgs]
        with np.errstate(divide="ignore", invalid="ignore"):
            dn = np.where(norms > 0, dw / norms, 0.0)
        contrib = (qw / np.float32(qn)) * dn
    sums = np.bincount(imgs, weights=contrib, minlength=count)
    hit = np.bincount(imgs, minlength=count) > 0
    local = np.nonzero(hit)[0].astype(np.int64)
    return local, sums[local].astype(np.float32)
