"""Semantic checks of per-cluster arrays, shared by the writer and the reader.

Each check returns ``None`` when the arrays are consistent, else a short
description of the first problem.  They guarantee what the SDK relies on for
memory safety and termination: every index is in range, tree descent only
moves to higher node numbers, and the inverted file is a valid CSR.
"""

from __future__ import annotations

from typing import Optional

import numpy as np


def check_cluster_arrays(
    branching: int,
    centres: np.ndarray,
    children: np.ndarray,
    node_word: np.ndarray,
    n_words: int,
    idf: np.ndarray,
    offsets: np.ndarray,
    images: np.ndarray,
    weights: np.ndarray,
    norms_l1: np.ndarray,
    norms_l2: np.ndarray,
    image_count: int,
) -> Optional[str]:
    if centres.ndim != 2 or centres.shape[0] < 1:
        return f"tree centres: shape {centres.shape}, expected (n_nodes >= 1, descriptor_dim)"
    n_nodes = centres.shape[0]
    if branching < 1:
        return f"tree branching {branching} < 1"
    if children.shape != (n_nodes, branching):
        return f"tree children: shape {children.shape}, expected ({n_nodes}, {branching})"
    if node_word.shape != (n_nodes,):
        return f"tree node_word: shape {node_word.shape}, expected ({n_nodes},)"
    if n_nodes and children.size:
        rows = np.arange(n_nodes, dtype=np.int64)[:, None]
        ok = (children == -1) | ((children > rows) & (children < n_nodes))
        if not ok.all():
            i, j = np.argwhere(~ok)[0]
            return f"tree children[{i}, {j}] = {children[i, j]}: must be -1 or a node in ({i}, {n_nodes})"
    words = node_word[node_word >= 0]
    if (node_word < -1).any() or words.size != n_words or (words.size and int(words.max()) >= n_words):
        return f"tree node_word: values must be -1 or word ids 0..{n_words - 1} ({n_words} leaves)"
    if idf.shape != (n_words,):
        return f"idf: shape {idf.shape}, expected ({n_words},)"
    if offsets.shape != (n_words + 1,):
        return f"inverted offsets: shape {offsets.shape}, expected ({n_words + 1},)"
    nnz = images.shape[0] if images.ndim == 1 else -1
    if images.ndim != 1 or weights.shape != images.shape:
        return f"inverted images/weights: shapes {images.shape}/{weights.shape}, expected equal (nnz,)"
    if offsets[0] != 0 or offsets[-1] != nnz or (np.diff(offsets) < 0).any():
        return f"inverted offsets: must rise from 0 to nnz={nnz}"
    if nnz and int(images.max()) >= image_count:
        return f"inverted images: local image index {int(images.max())} >= image_count {image_count}"
    if norms_l1.shape != (image_count,) or norms_l2.shape != (image_count,):
        return f"image norms: shapes {norms_l1.shape}/{norms_l2.shape}, expected ({image_count},)"
    for name, arr in (("tree centres", centres), ("idf", idf), ("inverted weights", weights), ("norms_l1", norms_l1), ("norms_l2", norms_l2)):
        if not np.isfinite(arr).all():
            return f"{name}: contains NaN or infinity"
    return None


#: local-feature kind -> (descriptor layout, descriptor_dim) it must have.
LOCAL_FEATURE_KINDS = {"sift": ("float32", 128), "orb": ("bits-u8", 32)}
#: descriptor layout -> vocabulary tree kind and the dtype of its node centres in a bundle.
TREE_OF_LAYOUT = {"float32": ("float", "<f2"), "bits-u8": ("binary", "|u1")}


def check_local_config(lc) -> Optional[str]:
    """A :class:`~vforest.format.model.LocalFeatureConfig` that the SDK can extract exactly like the builder.

    The kind fixes the descriptor layout and width; an ORB config with SIFT settings (RootSIFT, a
    float layout, 128-D) is refused, and so is a SIFT config with a bit layout.
    """
    kind = lc.kind
    if kind not in LOCAL_FEATURE_KINDS:
        return f"local feature kind {kind!r} is not supported (known: {', '.join(LOCAL_FEATURE_KINDS)})"
    layout, dim = LOCAL_FEATURE_KINDS[kind]
    if lc.descriptor_layout != layout:
        return f"local feature kind {kind!r} has descriptor layout {layout!r}, the config says {lc.descriptor_layout!r}"
    if int(lc.descriptor_dim) != dim:
        return f"local feature kind {kind!r} has {dim}-column descriptors, the config says descriptor_dim={lc.descriptor_dim}"
    if kind == "orb" and lc.rootsift:
        return "an ORB config with a SIFT setting: rootsift=True applies to SIFT only (ORB descriptors are binary)"
    if not 1 <= int(lc.max_features) <= 100_000:
        return f"max_features={lc.max_features} outside 1..100000"
    if not 16 <= int(lc.max_side) <= 16384:
        return f"max_side={lc.max_side} outside 16..16384 pixels"
    if kind == "orb":
        if not (1.0 < float(lc.orb_scale_factor) <= 4.0):
            return f"orb_scale_factor={lc.orb_scale_factor} outside (1, 4]"
        if not 1 <= int(lc.orb_n_levels) <= 32:
            return f"orb_n_levels={lc.orb_n_levels} outside 1..32"
        if not 1 <= int(lc.orb_fast_threshold) <= 255:
            return f"orb_fast_threshold={lc.orb_fast_threshold} outside 1..255"
        if not 2 <= int(lc.orb_patch_size) <= 255 or not 0 <= int(lc.orb_edge_threshold) <= 255:
            return f"orb_patch_size={lc.orb_patch_size} / orb_edge_threshold={lc.orb_edge_threshold} outside 2..255 / 0..255"
    return None
