"""``--depth auto``: the vocabulary depth from the gallery itself.

One flat tree per candidate depth is trained on the whole gallery's local descriptors and indexed with the
builder's own ``index_from_words``; every held-out gallery frame (``sample_held_out``: images whose place has
another image) is then scored against the rest with the SDK's ``quantize`` / ``bow_vector`` / ``score_cluster``,
the functions a query runs (its words come from the one quantisation the index is built from).  A deeper
tree is taken only when its held-out frames beat the shallower tree's beyond chance: with ``b`` frames right
only at the deeper depth and ``c`` right only at the shallower, ``b - c > 2 sqrt(b + c)`` (a paired sign test,
about 2.3 % one-sided).  Without held-out frames, the shallowest
candidate.

Candidates per descriptor layout: binary (ORB) nodes are 32 bytes, so depth 5 (up to 10^5 words per tree) stays
small; float (SIFT) nodes are 128 floats, 16x larger, so RootSIFT keeps depth 4.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import BuildError
from .metrics import wins_beyond_chance

DEPTH_CANDIDATES = {"bits-u8": (4, 5), "float32": (4,)}
#: The most words (branching ** depth) a build's tree may have: a typo such as depth 12 fails before any work.
MAX_WORDS_PER_TREE = 4_000_000


def candidate_depths(layout: str, branching: int) -> tuple[int, ...]:
    """The ``--depth auto`` candidates for ``layout`` whose trees fit :data:`MAX_WORDS_PER_TREE` words at ``branching``."""
    return tuple(d for d in DEPTH_CANDIDATES.get(layout, (4,)) if branching ** d <= MAX_WORDS_PER_TREE)


def deepest_fitting(branching: int) -> int:
    """The largest depth whose tree fits :data:`MAX_WORDS_PER_TREE` words at ``branching`` (>= 2)."""
    depth = 0
    while branching ** (depth + 1) <= MAX_WORDS_PER_TREE:
        depth += 1
    return depth


def held_out_r1(cluster, image_words: Sequence[np.ndarray], places: Sequence[str], held_out: Sequence[int]) -> np.ndarray:
    """(len(held_out),) bool: whether each held-out image's best BoW match, itself left out, shows its place.
    ``image_words[i]``: the words of image i's descriptors in ``cluster``'s tree (the ones it was indexed with)."""
    from vforest.sdk.vocabulary import bow_vector, score_cluster

    right = np.zeros(len(held_out), bool)
    for j, i in enumerate(held_out):
        words = image_words[int(i)]
        if words.size == 0:
            continue
        word_ids, weights = bow_vector(words, cluster.idf)
        local, raw = score_cluster(cluster, word_ids, weights)
        local, raw = np.asarray(local, np.int64), np.asarray(raw, np.float64)
        keep = local != int(i)
        if keep.any():
            local, raw = local[keep], raw[keep]
            best = local[np.lexsort((local, -raw))[0]]
            right[j] = places[int(best)] == places[int(i)]
    return right


def choose_depth(descriptors: Sequence[np.ndarray], places: Sequence[str], held_out: Sequence[int], *,
                 local_config, branching: int, seed: int, max_train_descriptors: int) -> tuple[int, dict]:
    """(depth, report) for one gallery; ``descriptors[i]`` are image i's local descriptors (in the order of
    ``places``), ``local_config`` the bundle's :class:`~vforest.format.model.LocalFeatureConfig`."""
    from vforest.sdk.vocabulary import quantize

    from .vocabulary import index_from_words, tree_trainer

    layout = local_config.descriptor_layout
    candidates = candidate_depths(layout, branching)
    if not candidates:  # BuildConfig.validate refuses this first
        raise BuildError(f"no candidate depth fits {MAX_WORDS_PER_TREE} words per tree at branching {branching}")
    report: dict = {"candidates": list(candidates), "held_out": int(len(held_out))}
    if len(candidates) == 1:
        dropped = [d for d in DEPTH_CANDIDATES.get(layout, (4,)) if d not in candidates]
        why = (f"depth {', '.join(map(str, dropped))} would give over {MAX_WORDS_PER_TREE:,} words per tree at branching "
               f"{branching}" if dropped else f"for {layout} descriptors")
        report["rule"] = f"depth {candidates[0]}: the only candidate ({why})"
        return candidates[0], report
    if len(held_out) == 0:
        report["rule"] = f"depth {candidates[0]}: no held-out frame has another image of its place to measure on"
        return candidates[0], report
    train = tree_trainer(local_config)
    nonempty = [d for d in descriptors if d.shape[0]]
    if not nonempty:
        report["rule"] = f"depth {candidates[0]}: the gallery has no local descriptors"
        return candidates[0], report
    pool = np.concatenate(nonempty)
    counts = np.array([d.shape[0] for d in descriptors], np.int64)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    right = {}
    for depth in candidates:
        tree = train(pool, branching, depth, seed=int(seed), max_train_descriptors=int(max_train_descriptors))
        words = quantize(tree, pool)  # once: the index and the held-out queries share them
        image_words = [words[bounds[i]:bounds[i + 1]] for i in range(len(descriptors))]
        right[depth] = held_out_r1(index_from_words(tree, words, counts, 0), image_words, places, held_out)
    report["self_test_r1"] = {str(d): round(float(r.mean()), 4) for d, r in right.items()}
    chosen = candidates[0]
    for deeper in candidates[1:]:
        if wins_beyond_chance(right[chosen], right[deeper]):
            chosen = deeper
    report["rule"] = (f"depth {chosen}: held-out R@1 " + ", ".join(f"{r.mean():.3f} at {d}" for d, r in right.items())
                      + f" over {len(held_out)} frames (a deeper tree only when it wins beyond chance)")
    return chosen, report
