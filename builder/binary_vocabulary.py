"""Build side of binary vocabularies: hierarchical k-majority trees on packed bit descriptors.

k-majority (k-medians under Hamming distance, as DBoW2 and fbow train ORB vocabularies): assign
each descriptor to the nearest centre by Hamming distance, then set each centre bit to the
majority bit of its members.  Seeding is k-means++ (sampling by squared Hamming distance).

The tree grows level by level, and every node of a level is split *at the same time*: the
seeding draws, the assignments and the majority votes of all nodes run as one vectorised
numpy pass over the level's descriptors (grouped by node), not as one small k-means per node.
Deterministic for a seed.  The result is a :class:`~vforest.format.model.VocabularyTree` with
``kind == "binary"`` and ``uint8`` packed centres; descent is :mod:`vforest.sdk.binary_tree`.
"""

from __future__ import annotations

import numpy as np

from vforest.format.model import VocabularyTree
from vforest.sdk.binary_tree import as_words, hamming
from vforest.sdk.vocabulary import VocabularyError

__all__ = ["train_binary_tree"]

_CHUNK = 1 << 15  # descriptors per step of the chunked assignment / vote


def _assign(xw: np.ndarray, group: np.ndarray, cw: np.ndarray) -> np.ndarray:
    """Index of the nearest of its group's centres (``cw`` (G, B, words)) for every descriptor; ties -> lower."""
    labels = np.empty(xw.shape[0], np.int64)
    for s in range(0, xw.shape[0], _CHUNK):
        labels[s:s + _CHUNK] = np.argmin(hamming(cw[group[s:s + _CHUNK]], xw[s:s + _CHUNK, None, :]), axis=1)
    return labels


def _majority(x: np.ndarray, key: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """Majority bits of the rows of each key: (n_keys, n_bytes) packed centres and member counts.

    A bit is set when more than half of the members have it (a tie clears it, as DBoW2 does).  The
    per-key bit sums are a sparse one-hot (keys x rows) times the unpacked bits, in chunks: scipy's
    sparse product is one pass over the bits (np.add.at / reduceat over many short groups are
    much slower).
    """
    import scipy.sparse as sp

    n_bits = x.shape[1] * 8
    ones = np.zeros((n_keys, n_bits), np.float64)
    for s in range(0, x.shape[0], _CHUNK):
        k = key[s:s + _CHUNK]
        onehot = sp.csr_matrix((np.ones(k.size, np.float32), (k, np.arange(k.size))), shape=(n_keys, k.size))
        ones += onehot @ np.unpackbits(x[s:s + _CHUNK], axis=1).astype(np.float32)
    counts = np.bincount(key, minlength=n_keys)
    centre_bits = (2 * ones > counts[:, None]).astype(np.uint8)
    return np.packbits(centre_bits, axis=1), counts


def _seed(xw: np.ndarray, x: np.ndarray, starts: np.ndarray, sizes: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding of every group at once (descriptors sorted by group).  Returns (G, k, n_bytes)."""
    G = sizes.size
    group = np.repeat(np.arange(G), sizes)
    picks = np.empty((G, k), np.int64)
    picks[:, 0] = starts + np.minimum((rng.random(G) * sizes).astype(np.int64), sizes - 1)
    closest = hamming(xw, xw[picks[group, 0]]).astype(np.float64)
    for j in range(1, k):
        w = closest * closest
        cs = np.cumsum(w)
        before = np.where(starts > 0, cs[np.maximum(starts - 1, 0)], 0.0)
        total = cs[starts + sizes - 1] - before
        u = rng.random(G)
        target = before + u * total
        p = np.searchsorted(cs, target, side="right")
        p = np.clip(p, starts, starts + sizes - 1)
        flat = total <= 0  # all members equal the chosen centres: any member (will merge away)
        p[flat] = starts[flat] + np.minimum((u[flat] * sizes[flat]).astype(np.int64), sizes[flat] - 1)
        picks[:, j] = p
        closest = np.minimum(closest, hamming(xw, xw[p[group]]))
    return x[picks]


def train_binary_tree(
    descriptors: np.ndarray,
    branching: int,
    depth: int,
    *,
    seed: int = 0,
    max_train_descriptors: int = 200_000,
    n_iter: int = 10,
) -> VocabularyTree:
    """Hierarchical k-majority vocabulary tree on packed binary descriptors (e.g. ORB).

    ``descriptors`` (n, n_bytes) uint8; at most ``max_train_descriptors`` of them (a seeded uniform
    subset) are used.  As for the float tree (:func:`vforest.builder.vocabulary.train_vocabulary_tree`):
    a node with at least ``branching`` descriptors is split into up to ``branching`` children, down to
    ``depth`` levels; smaller nodes (or nodes whose members cannot be split in two) are leaves; nodes are
    numbered breadth first, words in node order.  ``n_iter`` k-majority rounds per level at most
    (fewer once no assignment changes).
    """
    x = np.asarray(descriptors)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise VocabularyError(f"binary descriptors must be a non-empty 2-D array (n, n_bytes), got shape {x.shape}")
    if x.dtype != np.uint8:
        raise VocabularyError(f"binary descriptors must be packed uint8 bits, got dtype {x.dtype}")
    from .vocabulary import training_sample

    x, rng = training_sample(x, branching, depth, max_train_descriptors, seed)
    x = np.ascontiguousarray(x)
    B = int(branching)
    n_bytes = x.shape[1]

    centres = [np.zeros((1, n_bytes), np.uint8)]
    children = [np.full((1, B), -1, np.int32)]
    n_nodes = 1
    # the level being split: node ids, and each descriptor's position in that list (descriptors sorted by it)
    level_nodes = np.array([0], np.int64)
    member = np.zeros(x.shape[0], np.int64)
    for level in range(depth):
        sizes = np.bincount(member, minlength=level_nodes.size)
        split = sizes >= B
        if not split.any():
            break
        keep = split[member]
        xs, gs = x[keep], member[keep]
        order = np.argsort(gs, kind="stable")
        xs, gs = xs[order], gs[order]
        # renumber the splitting nodes 0..G-1
        remap = np.cumsum(split) - 1
        g = remap[gs]
        nodes = level_nodes[split]
        G = nodes.size
        gsizes = sizes[split]
        gstarts = np.concatenate([[0], np.cumsum(gsizes)[:-1]])
        xw = as_words(xs)
        cent = _seed(xw, xs, gstarts, gsizes, B, rng)  # (G, B, n_bytes)
        labels = None
        for _ in range(n_iter):
            new_labels = _assign(xw, g, as_words(cent.reshape(G * B, n_bytes)).reshape(G, B, -1))
            if labels is not None and np.array_equal(new_labels, labels):
                break
            labels = new_labels
            packed, counts = _majority(xs, g * B + labels, G * B)
            packed = packed.reshape(G, B, n_bytes)
            counts = counts.reshape(G, B)
            filled = counts > 0
            cent = np.where(filled[:, :, None], packed, cent)  # an empty cluster keeps its centre
        labels = _assign(xw, g, as_words(cent.reshape(G * B, n_bytes)).reshape(G, B, -1))
        counts = np.bincount(g * B + labels, minlength=G * B).reshape(G, B)
        used = counts > 0
        splits = used.sum(axis=1) >= 2  # a node whose members all fall in one child stays a leaf
        used &= splits[:, None]
        # new node ids: breadth first, group by group, child slot by child slot
        new_ids = np.full((G, B), -1, np.int64)
        n_new = int(used.sum())
        new_ids[used] = n_nodes + np.arange(n_new)
        if n_new == 0:
            break
        # children rows of the split nodes: the used slots packed to the front, in slot order
        slot = np.cumsum(used, axis=1) - 1
        rows = np.full((G, B), -1, np.int32)
        gi, bi = np.nonzero(used)
        rows[gi, slot[gi, bi]] = new_ids[gi, bi]
        centres.append(cent[used])
        children.append(np.full((n_new, B), -1, np.int32))
        ch_all = np.concatenate(children)
        ch_all[nodes[splits]] = rows[splits]
        children = [ch_all]
        n_nodes += n_new
        # next level: each kept descriptor moves to its child (descriptors of unsplit nodes are dropped)
        child_of = new_ids[g, labels]
        stay = child_of >= 0
        level_nodes = np.arange(n_nodes - n_new, n_nodes, dtype=np.int64)
        x = xs[stay]
        member = child_of[stay] - (n_nodes - n_new)
    children_arr = np.concatenate(children).astype(np.int32)
    centres_arr = np.concatenate(centres).astype(np.uint8)
    is_leaf = (children_arr < 0).all(axis=1)
    node_word = np.full(n_nodes, -1, np.int32)
    node_word[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    return VocabularyTree(branching=B, depth=int(depth), centres=centres_arr, children=children_arr,
                          node_word=node_word, kind="binary")
