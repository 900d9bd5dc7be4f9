"""Binary vocabulary trees: Hamming distance on bit-packed descriptors, and the descent.

numpy only.  A binary tree is a :class:`vforest.format.model.VocabularyTree` with
``kind == "binary"``: the same flat node arrays as a float tree (node 0 = root, ``children``,
``node_word``), but each node's centre is a row of packed bits, ``uint8`` of shape
``(n_nodes, n_bytes)``, in OpenCV's ORB byte order.  The distance is the Hamming distance
(number of differing bits).  Descriptors are packed ``uint8`` rows of the same width.

* :func:`hamming` -- the one Hamming-distance implementation (builder and runtime).
* :func:`prepare_binary_tree` / :func:`quantize_binary` -- vectorised level-by-level descent.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PreparedBinaryTree", "prepare_binary_tree", "quantize_binary", "hamming", "as_words", "POPCOUNT"]

# Descriptors descend in chunks so one level's gathered (chunk, branching, words) block stays small.
_CHUNK = 8192
MAX_BYTES = 1 << 16


_LUT = np.array([bin(i).count("1") for i in range(256)], np.uint8)


def _row_sum(c: np.ndarray) -> np.ndarray:
    """Sum over the last (short) axis as uint32: unrolled adds, much faster than ``sum(axis=-1)`` here."""
    if c.shape[-1] > 64:
        return c.sum(axis=-1, dtype=np.uint32)
    out = c[..., 0].astype(np.uint32)
    for k in range(1, c.shape[-1]):
        out += c[..., k]
    return out


def popcount_lut(x: np.ndarray) -> np.ndarray:
    """Set bits of every element (any unsigned dtype) through a 256-entry table on its bytes: uint16."""
    x = np.ascontiguousarray(x)
    return _row_sum(_LUT[x.view(np.uint8).reshape(*x.shape, x.itemsize)]).astype(np.uint16)


def popcount_bitwise_count(x: np.ndarray) -> np.ndarray:
    return np.bitwise_count(x)


# np.bitwise_count (numpy >= 2) counts a whole uint64 word with one popcount instruction; the table
# needs a gather per byte, 8 per word (benchmarks/results/binary_tree.json has both measured).
POPCOUNT = "bitwise_count" if hasattr(np, "bitwise_count") else "lut"
_popcount = popcount_bitwise_count if POPCOUNT == "bitwise_count" else popcount_lut


def as_words(bits: np.ndarray) -> np.ndarray:
    """Packed ``uint8`` rows ``(..., n_bytes)`` viewed as ``uint64`` words when ``n_bytes % 8 == 0``.

    The XOR + popcount then runs on 8 bytes at a time; other widths stay ``uint8``.
    """
    a = np.ascontiguousarray(bits, dtype=np.uint8)
    if a.shape[-1] % 8 == 0 and a.shape[-1] > 0:
        return a.view(np.uint64)
    return a


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between word rows (see :func:`as_words`), broadcast over leading axes: uint32."""
    return _row_sum(_popcount(np.bitwise_xor(a, b)))


class PreparedBinaryTree:
    """Descent tables of a binary tree (see :func:`prepare_binary_tree`).

    Same attributes as :class:`vforest.sdk.vocabulary.PreparedTree` so the SDK's caches treat
    both alike.
    """

    __slots__ = ("blocks", "ch", "row", "node_word", "is_leaf", "n_bytes", "branching", "depth",
                 "n_words", "nbytes", "compact")

    kind = "binary"


def prepare_binary_tree(tree) -> PreparedBinaryTree:
    """Validate a binary tree and build its descent tables.

    ``blocks[r]`` (words, branching): the packed centres of internal row r's children, word-major so
    that one word of all children is one contiguous row; ``ch[r]`` the child node ids; ``row[node]`` a
    node's internal row (-1 for leaves).  A missing child slot holds a copy of the node's first real
    child (centre and id): it can only win a tie with that child and then leads to the same node, so
    the descent needs no mask.
    """
    from vforest.sdk.vocabulary import VocabularyError

    centres = np.asarray(tree.centres)
    children = np.asarray(tree.children)
    node_word = np.asarray(tree.node_word)
    if centres.ndim != 2 or children.ndim != 2 or node_word.ndim != 1:
        raise VocabularyError("corrupt binary vocabulary tree: centres must be 2-D, children 2-D, node_word 1-D")
    if centres.dtype != np.uint8:
        raise VocabularyError(f"corrupt binary vocabulary tree: node descriptors must be packed uint8 bits, got {centres.dtype}")
    if not 0 < centres.shape[1] <= MAX_BYTES:
        raise VocabularyError(f"corrupt binary vocabulary tree: node descriptors have {centres.shape[1]} bytes")
    n_nodes = centres.shape[0]
    if children.shape[0] != n_nodes or node_word.shape[0] != n_nodes or n_nodes == 0:
        raise VocabularyError(
            f"corrupt binary vocabulary tree: {n_nodes} centres, {children.shape[0]} children rows, "
            f"{node_word.shape[0]} node_word entries"
        )
    if children.size and (children.max() >= n_nodes or children.min() < -1):
        raise VocabularyError("corrupt binary vocabulary tree: child index out of range")
    is_leaf = node_word >= 0
    internal = np.nonzero(~is_leaf)[0]
    ch = children[internal].astype(np.int64)
    valid = ch >= 0
    if internal.size and not valid.any(axis=1).all():
        raise VocabularyError("corrupt binary vocabulary tree: an internal node has no children")
    row = np.full(n_nodes, -1, np.int64)
    row[internal] = np.arange(internal.size)
    first = np.argmax(valid, axis=1) if internal.size else np.zeros(0, np.int64)
    filled = np.where(valid, ch, ch[np.arange(internal.size), first][:, None]) if internal.size else ch
    words = as_words(centres)
    t = PreparedBinaryTree()
    t.blocks = np.ascontiguousarray(words[filled].transpose(0, 2, 1))  # (n_internal, words, branching)
    # int32 ids (the bundle stores them as int32): half the bytes of the cached descent tables
    t.ch, t.row, t.node_word, t.is_leaf = filled.astype(np.int32), row.astype(np.int32), node_word.astype(np.int32), is_leaf
    t.n_bytes = int(centres.shape[1])
    t.branching, t.depth = int(tree.branching), int(tree.depth)
    t.n_words = int(is_leaf.sum())
    t.nbytes = int(sum(a.nbytes for a in (t.blocks, t.ch, t.row, t.node_word, t.is_leaf)))
    t.compact = False
    return t


def quantize_binary(tree: PreparedBinaryTree, descriptors: np.ndarray) -> np.ndarray:
    """Word id of every packed descriptor: greedy descent to the child at the least Hamming distance.

    ``descriptors`` (n, n_bytes) uint8.  Ties go to the lower child slot.  Returns (n,) int32.
    """
    from vforest.sdk.vocabulary import VocabularyError

    x = np.asarray(descriptors)
    if x.ndim != 2:
        raise VocabularyError(f"binary descriptors must be 2-D (n, n_bytes), got shape {x.shape}")
    if x.dtype != np.uint8:
        raise VocabularyError(f"binary descriptors must be packed uint8 bits, got dtype {x.dtype}")
    if x.shape[1] != tree.n_bytes:
        raise VocabularyError(f"descriptor has {x.shape[1]} bytes, the binary tree's nodes have {tree.n_bytes}")
    n = x.shape[0]
    out = np.empty(n, np.int32)
    if n == 0:
        return out
    xw = as_words(x)
    n_words_row = tree.blocks.shape[1]
    for s in range(0, n, _CHUNK):
        q = xw[s:s + _CHUNK]
        node = np.zeros(q.shape[0], np.int64)
        active = np.arange(q.shape[0]) if not tree.is_leaf[0] else np.zeros(0, np.int64)
        for _ in range(tree.row.size + 1):  # a validated tree descends to higher node ids: it ends
            if not active.size:
                break
            r = tree.row[node[active]]
            one = r[0] == r[-1] and (r == r[0]).all()  # all at one node (always at the root): no gather
            blk = tree.blocks[r[:1]] if one else tree.blocks[r]  # (m or 1, words, branching)
            qa = q[active]
            if n_words_row <= 64:  # one word of every child at a time: contiguous (m, branching) rows
                d = _popcount(blk[:, 0, :] ^ qa[:, 0:1]).astype(np.uint32)
                for k in range(1, n_words_row):
                    d += _popcount(blk[:, k, :] ^ qa[:, k:k + 1])
            else:
                d = _popcount(blk ^ qa[:, :, None]).sum(axis=1, dtype=np.uint32)  # (m, branching)
            nxt = tree.ch[r, np.argmin(d, axis=1)]
            node[active] = nxt
            active = active[~tree.is_leaf[nxt]]
        else:
            raise VocabularyError("corrupt binary vocabulary tree: the descent does not reach a leaf (a cycle)")
        out[s:s + _CHUNK] = tree.node_word[node]
    return out
