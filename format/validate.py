"""The bundle's invariants, one implementation each, shared by the writer, the reader and ``inspect``.

Each check returns ``None`` when the values are consistent, else a short description of the
first problem (the caller adds the path and raises its own error type).  Together they
guarantee what the SDK relies on: every size is bounded before anything is allocated, every
index is in range, tree descent terminates within ``depth`` levels, the inverted file is a
valid CSR whose norms match its postings, dimensions agree (so numpy never broadcasts), and
every statistic the search divides by or compares is finite.  SPEC.md §8 lists them.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

#: Widest vocabulary tree a bundle may declare.  A query gathers (descriptors, branching, dim)
#: child centres per level, so this bounds the descent's working memory and time.
MAX_BRANCHING = 64
#: Deepest vocabulary tree (levels below the root).
MAX_DEPTH = 32
#: Upper bounds of LocalFeatureConfig.max_features and max_side (the kinds: LOCAL_FEATURE_KINDS below).
MAX_LOCAL_FEATURES = 1 << 20
MAX_LOCAL_SIDE = 1 << 15
MAX_CNN_INPUT = 4096
#: Largest global descriptor (model output or after whitening); VGG16 pool5 flattened is 25,088.
MAX_GLOBAL_DIM = 1 << 16
#: Largest embedded ONNX model (the exported networks are tens of megabytes); bounds the time to hash it.
MAX_EMBEDDED_MODEL_BYTES = 512 << 20
DISTANCES = ("l1", "l2")
CNN_INPUTS = ("frame", "feature_image")  # GlobalDescriptorConfig.cnn_input (format 1.6)
#: Longest image_id, place or source string.
MAX_IMAGE_STRING_BYTES = 4096


def _finite(x: float) -> bool:
    return math.isfinite(float(x))


# ------------------------------------------------------------------ metadata (checked at open)
def check_model_descriptor(input_size: int, output_dim: int, mean: Sequence[float], std: Sequence[float], gem_p: float) -> Optional[str]:
    if not 1 <= input_size <= MAX_CNN_INPUT:
        return f"input_size {input_size} outside 1..{MAX_CNN_INPUT}"
    if not 1 <= output_dim <= MAX_GLOBAL_DIM:
        return f"output_dim {output_dim} outside 1..{MAX_GLOBAL_DIM}"
    if len(mean) != 3 or len(std) != 3:
        return f"mean/std have {len(mean)}/{len(std)} values, expected 3"
    if not all(_finite(v) for v in (*mean, *std, gem_p)):
        return "mean, std or gem_p is not finite"
    if min(std) <= 0:
        return f"std {tuple(std)} must be positive (the input is divided by it)"
    return None


def check_distance(name: str, value: str) -> Optional[str]:
    return None if value in DISTANCES else f"{name} {value!r} is not one of {', '.join(DISTANCES)}"


def check_cnn_input(value: str) -> Optional[str]:
    return None if value in CNN_INPUTS else f"cnn_input {value[:40]!r} is not one of {', '.join(CNN_INPUTS)} (a newer builder's?)"


def full_tree_nodes(branching: int, depth: int, cap: int = 1 << 62) -> int:
    """Nodes of a complete tree (1 + b + ... + b^depth), saturating at ``cap``."""
    total, level = 0, 1
    for _ in range(depth + 1):
        total += level
        if total >= cap:
            return cap
        level *= branching
    return total


def check_cluster_counts(branching: int, depth: int, n_nodes: int, n_words: int, nnz: int, image_count: int,
                         score_mean: float, score_std: float) -> Optional[str]:
    """What a cluster's metadata declares must describe a possible tree and inverted file.

    Every internal node has at least two children, so a tree has fewer internal nodes than
    leaves: ``n_words <= n_nodes <= 2 * n_words - 1``; no image holds a word twice:
    ``nnz <= image_count * n_words``.
    """
    if not 1 <= branching <= MAX_BRANCHING:
        return f"tree branching {branching} outside 1..{MAX_BRANCHING}"
    if depth > MAX_DEPTH:
        return f"tree depth {depth} over {MAX_DEPTH}"
    if n_words < 1:
        return "tree has no words"
    if not n_words <= n_nodes <= 2 * n_words - 1:
        return f"tree of {n_nodes} nodes cannot have {n_words} leaves (need n_words <= n_nodes <= 2 * n_words - 1)"
    if n_nodes > full_tree_nodes(branching, depth):
        return f"tree of {n_nodes} nodes is larger than a complete tree of branching {branching} and depth {depth}"
    if nnz > image_count * n_words:
        return f"{nnz} postings for {image_count} images x {n_words} words"
    if not (_finite(score_mean) and _finite(score_std)) or score_std <= 0:
        return f"score calibration (score_mean {score_mean}, score_std {score_std}) must be finite with score_std > 0"
    return None


def cluster_layout(n_nodes: int, n_words: int, nnz: int, branching: int, image_count: int, descriptor_dim: int,
                   centres_dtype: str = "<f2") -> dict[str, tuple[str, tuple[int, ...]]]:
    """dtype and shape of each section of a cluster, from its declared counts (SPEC.md §3); the centres'
    dtype is the local-feature layout's (``TREE_OF_LAYOUT``: float16, or packed bits for binary trees)."""
    return {
        "tree.centres": (centres_dtype, (n_nodes, descriptor_dim)),
        "tree.children": ("<i4", (n_nodes, branching)),
        "tree.node_word": ("<i4", (n_nodes,)),
        "idf": ("<f4", (n_words,)),
        "inverted.offsets": ("<i8", (n_words + 1,)),
        "inverted.images": ("<u4", (nnz,)),
        "inverted.weights": ("<f4", (nnz,)),
        "norms_l1": ("<f4", (image_count,)),
        "norms_l2": ("<f4", (image_count,)),
    }


def check_guest_counts(nnz: int, guest_count: int, n_words: int) -> Optional[str]:
    """A cluster's guests (format 1.5) declare at most one posting per guest and word of the host's tree."""
    if nnz > guest_count * n_words:
        return f"{nnz} postings for {guest_count} guests x {n_words} words"
    return None


def guest_layout(n_words: int, guest_count: int, nnz: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """dtype and shape of each section of a cluster's guests (format 1.5, SPEC.md §3.7), from the host's word
    count, the guest count and the guests' postings."""
    return {
        "guests.images": ("<u4", (guest_count,)),
        "guests.inverted.offsets": ("<i8", (n_words + 1,)),
        "guests.inverted.images": ("<u4", (nnz,)),
        "guests.inverted.weights": ("<f4", (nnz,)),
        "guests.norms_l1": ("<f4", (guest_count,)),
        "guests.norms_l2": ("<f4", (guest_count,)),
    }


def descent_table_bytes(n_nodes: int, n_words: int, branching: int, descriptor_dim: int) -> int:
    """Bytes the SDK derives from a tree to descend it (sdk/vocabulary.py, fast layout): float32
    child blocks, child norms and ids per internal node, per-node maps, a transient float32 copy."""
    internal = max(n_nodes - n_words, 0)
    return internal * branching * (4 * descriptor_dim + 12) + n_nodes * (4 * descriptor_dim + 17)


def check_partition(starts: Sequence[int], counts: Sequence[int], n_images: int) -> Optional[str]:
    """Cluster image ranges ``[start, start + count)`` partition ``0..n_images-1``: no overlap, no gap."""
    for c, (s, n) in enumerate(zip(starts, counts)):
        if s > n_images or n > n_images - s:
            return f"cluster {c}: image range [{s}, {s + n}) outside 0..{n_images}"
    st = np.asarray(starts, dtype=np.int64)
    ct = np.asarray(counts, dtype=np.int64)
    keep = ct > 0
    idx = np.flatnonzero(keep)
    order = idx[np.argsort(st[keep], kind="stable")]
    pos = 0
    for c in order:
        s, n = int(st[c]), int(ct[c])
        if s != pos:
            what = "overlaps the previous range" if s < pos else f"leaves images {pos}..{s - 1} in no cluster"
            return f"cluster image ranges do not partition the {n_images} images: cluster {int(c)} [{s}, {s + n}) {what}"
        pos = s + n
    if pos != n_images:
        return f"cluster image ranges do not partition the {n_images} images: they cover 0..{pos}"
    return None


def check_image_clusters(cluster_column: np.ndarray, starts: Sequence[int], counts: Sequence[int]) -> Optional[str]:
    """``Images.cluster[i] == c`` for every image in cluster ``c``'s range (ranges already partition)."""
    expected = np.empty(cluster_column.shape[0], dtype=np.int64)
    for c, (s, n) in enumerate(zip(starts, counts)):
        expected[s : s + n] = c
    bad = np.flatnonzero(cluster_column != expected)
    if bad.size:
        i = int(bad[0])
        return f"image {i} lies in cluster {int(expected[i])}'s range but records cluster {int(cluster_column[i])}"
    return None


def check_image_columns(flags: np.ndarray, position: np.ndarray, heading: np.ndarray, string_offsets: np.ndarray, pool: np.ndarray) -> Optional[str]:
    off = string_offsets
    if off.size and (int(off[0]) != 0 or int(off[-1]) > pool.size or (off[1:] < off[:-1]).any()):
        return f"string offsets do not rise from 0 within the {pool.size}-byte string pool"
    if off.size > 1 and int((off[1:] - off[:-1]).max()) > MAX_IMAGE_STRING_BYTES:
        return f"an image string is longer than {MAX_IMAGE_STRING_BYTES} bytes"
    # every string valid UTF-8 = the pool is, and no string starts inside a character
    try:
        pool.tobytes().decode("utf-8")
    except UnicodeDecodeError:
        return "the string pool is not valid UTF-8"
    inner = off[off < pool.size].astype(np.int64)
    if inner.size and ((pool[inner] & 0xC0) == 0x80).any():
        return "a string offset splits a UTF-8 character"
    has_pos = (flags & 1) != 0
    if has_pos.any() and not np.isfinite(position[has_pos]).all():
        return "an image position is not finite"
    has_head = (flags & 2) != 0
    if has_head.any() and not np.isfinite(heading[has_head]).all():
        return "an image heading is not finite"
    return None


def check_finite(name: str, arr: np.ndarray, chunk: int = 1 << 22) -> Optional[str]:
    """``arr`` holds no NaN or infinity (scanned in chunks: no full-size temporary)."""
    flat = arr.reshape(-1)
    for s in range(0, flat.size, chunk):
        if not np.isfinite(flat[s : s + chunk]).all():
            return f"{name}: contains NaN or infinity"
    return None


# ------------------------------------------------------------------ decoded cluster arrays
def check_tree(branching: int, depth: Optional[int], centres: np.ndarray, children: np.ndarray, node_word: np.ndarray, n_words: int) -> Optional[str]:
    """A rooted tree in node order: node 0 the root, every other node exactly one parent with a
    lower number, leaves (``node_word >= 0``) without children, internal nodes with >= 2, word ids
    a permutation of ``0..n_words-1``, and no leaf deeper than ``depth``."""
    if centres.ndim != 2 or centres.shape[0] < 1:
        return f"tree centres: shape {centres.shape}, expected (n_nodes >= 1, descriptor_dim)"
    n_nodes = centres.shape[0]
    if branching < 1:
        return f"tree branching {branching} < 1"
    if children.shape != (n_nodes, branching):
        return f"tree children: shape {children.shape}, expected ({n_nodes}, {branching})"
    if node_word.shape != (n_nodes,):
        return f"tree node_word: shape {node_word.shape}, expected ({n_nodes},)"
    rows = np.arange(n_nodes, dtype=np.int64)[:, None]
    valid = children != -1
    ok = ~valid | ((children > rows) & (children < n_nodes))
    if not ok.all():
        i, j = np.argwhere(~ok)[0]
        return f"tree children[{i}, {j}] = {children[i, j]}: must be -1 or a node in ({i}, {n_nodes})"
    parents = np.bincount(children[valid], minlength=n_nodes)
    if n_nodes > 1 and (bad := np.flatnonzero(parents[1:] != 1)).size:
        j = int(bad[0]) + 1
        return f"tree node {j} has {int(parents[j])} parents, expected 1"
    words = node_word[node_word >= 0]
    if (node_word < -1).any() or words.size != n_words or (words.size and (int(words.max()) >= n_words or (np.bincount(words, minlength=n_words) != 1).any())):
        return f"tree node_word: values must be -1 or each word id 0..{n_words - 1} exactly once ({n_words} leaves)"
    n_children = valid.sum(axis=1)
    leaf = node_word >= 0
    if (n_children[leaf] > 0).any():
        return f"tree leaf {int(np.flatnonzero(leaf & (n_children > 0))[0])} has children"
    if (n_children[~leaf] < 2).any():
        return f"tree internal node {int(np.flatnonzero(~leaf & (n_children < 2))[0])} has fewer than 2 children"
    if depth is not None:
        frontier = np.zeros(1, dtype=np.int64)
        for level in range(min(depth, MAX_DEPTH) + 1):
            kids = children[frontier]
            frontier = kids[kids >= 0].astype(np.int64)
            if not frontier.size:
                break
            if level >= depth:
                return f"tree has nodes below its declared depth {depth}"
    return None


def check_postings(n_words: int, idf: np.ndarray, offsets: np.ndarray, images: np.ndarray, weights: np.ndarray,
                   norms_l1: np.ndarray, norms_l2: np.ndarray, image_count: int) -> Optional[str]:
    """An inverted file over ``image_count`` local images of a tree of ``n_words`` words, with its images' norms:
    CSR offsets rising from 0 to nnz, local indices ``< image_count`` and strictly rising within a word, weights
    finite, non-negative and at most their word's ``idf`` (tf <= 1), norms the L1/L2 norms of each image's
    postings.  Used for a cluster's own images and for its guests (format 1.5: guest-local indices, the host's
    idf; the caller's message names which)."""
    if offsets.shape != (n_words + 1,):
        return f"inverted offsets: shape {offsets.shape}, expected ({n_words + 1},)"
    nnz = images.shape[0] if images.ndim == 1 else -1
    if images.ndim != 1 or weights.shape != images.shape:
        return f"inverted images/weights: shapes {images.shape}/{weights.shape}, expected equal (nnz,)"
    if offsets[0] != 0 or offsets[-1] != nnz or (np.diff(offsets) < 0).any():
        return f"inverted offsets: must rise from 0 to nnz={nnz}"
    if nnz and int(images.max()) >= image_count:
        return f"inverted images: local image index {int(images.max())} >= image_count {image_count}"
    if nnz > 1:
        rising = np.diff(images.astype(np.int64)) > 0
        starts = offsets[1:-1]
        rising[starts[(starts > 0) & (starts < nnz)] - 1] = True  # a new word may start anywhere
        if not rising.all():
            return f"inverted images: a word lists an image twice or out of order"
    if norms_l1.shape != (image_count,) or norms_l2.shape != (image_count,):
        return f"image norms: shapes {norms_l1.shape}/{norms_l2.shape}, expected ({image_count},)"
    for name, arr in (("inverted weights", weights), ("norms_l1", norms_l1), ("norms_l2", norms_l2)):
        problem = check_finite(name, arr)
        if problem:
            return problem
    if (weights < 0).any() or (norms_l1 < 0).any() or (norms_l2 < 0).any():
        return f"inverted weights and image norms must be non-negative"
    df = np.diff(offsets)
    if nnz and (weights > np.repeat(idf, df) * (1 + 1e-4) + 1e-7).any():
        return f"inverted weights: a weight exceeds its word's idf (tf > 1)"
    w = weights.astype(np.float64)
    l1 = np.bincount(images, weights=w, minlength=image_count)
    l2 = np.sqrt(np.bincount(images, weights=w * w, minlength=image_count))
    for name, stored, want in (("norms_l1", norms_l1, l1), ("norms_l2", norms_l2, l2)):
        if not np.allclose(stored, want, rtol=1e-3, atol=1e-6):
            i = int(np.flatnonzero(~np.isclose(stored, want, rtol=1e-3, atol=1e-6))[0])
            return f"{name}[{i}] = {float(stored[i]):.6g}, but the image's postings give {float(want[i]):.6g}"
    return None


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
    depth: Optional[int] = None,
) -> Optional[str]:
    """Every invariant of one cluster's decoded arrays (tree, idf, inverted file, norms)."""
    problem = check_tree(branching, depth, centres, children, node_word, n_words)
    if problem:
        return problem
    if idf.shape != (n_words,):
        return f"idf: shape {idf.shape}, expected ({n_words},)"
    for name, arr in (("tree centres", centres), ("idf", idf)):
        problem = check_finite(name, arr)
        if problem:
            return problem
    if (idf < 0).any():
        return "idf must be non-negative"
    problem = check_postings(n_words, idf, offsets, images, weights, norms_l1, norms_l2, image_count)
    if problem:
        return problem
    # idf[w] = log(image_count / images holding w); a word in every image has idf 0 and may keep or drop its
    # postings, a word with postings in no image has idf 0.  A posting's weight is tf * idf with tf in (0, 1].
    df = np.diff(offsets)
    with np.errstate(divide="ignore"):
        want = np.where(df > 0, np.log(max(image_count, 1) / np.maximum(df, 1)), 0.0)
    if not np.allclose(idf, want, rtol=1e-4, atol=1e-5):
        j = int(np.flatnonzero(~np.isclose(idf, want, rtol=1e-4, atol=1e-5))[0])
        return f"idf[{j}] = {float(idf[j]):.6g}, but {int(df[j])} of {image_count} images hold the word (idf {float(want[j]):.6g})"
    return None


def check_guest_images(images: np.ndarray, image_start: int, image_count: int, n_images: int) -> Optional[str]:
    """A cluster's guests (format 1.5): at least one, global indices strictly increasing, ``< n_images``, none
    inside the host's own range ``[image_start, image_start + image_count)``."""
    g = np.asarray(images)
    if g.ndim != 1 or g.shape[0] < 1:
        return f"guest images: shape {g.shape}, expected (g >= 1,)"
    if g.shape[0] > n_images - image_count:
        return f"{g.shape[0]} guests, but only {n_images - image_count} images lie outside the cluster"
    gi = g.astype(np.int64)
    if (gi < 0).any() or int(gi.max()) >= n_images:
        return f"guest image {int(gi.max()) if int(gi.max()) >= n_images else int(gi.min())} outside 0..{n_images - 1}"
    if g.shape[0] > 1 and (np.diff(gi) <= 0).any():
        j = int(np.flatnonzero(np.diff(gi) <= 0)[0])
        return f"guest images not strictly increasing (guest {j + 1}: {int(gi[j + 1])} after {int(gi[j])})"
    inside = (gi >= image_start) & (gi < image_start + image_count)
    if inside.any():
        return f"guest image {int(gi[inside][0])} lies inside the cluster's own range [{image_start}, {image_start + image_count})"
    return None


#: Local feature kinds the SDK extracts -> (descriptor layout, descriptor_dim) they must have.
LOCAL_FEATURE_KINDS = {"sift": ("float32", 128), "orb": ("bits-u8", 32)}
#: descriptor layout -> vocabulary tree kind and the dtype of its node centres in a bundle.
TREE_OF_LAYOUT = {"float32": ("float", "<f2"), "bits-u8": ("binary", "|u1")}


#: Most scale-space views a local-feature config may ask for (format 1.4).
MAX_VIEWS = 4


def check_view_scales(scales: Sequence[float]) -> Optional[str]:
    """At most ``MAX_VIEWS`` scales, each finite and in (0, 1], the first 1.0, strictly decreasing (or none)."""
    if len(scales) > MAX_VIEWS:
        return f"view_scales has {len(scales)} views, at most {MAX_VIEWS}"
    vals = [float(v) for v in scales]
    shown = ", ".join(f"{v:g}" for v in vals)
    if not all(math.isfinite(v) and 0.0 < v <= 1.0 for v in vals):
        return f"view_scales ({shown}): every scale must be finite and in (0, 1]"
    if vals and vals[0] != 1.0:
        return f"view_scales ({shown}): the first view must be 1.0 (the image resized to max_side)"
    if any(b >= a for a, b in zip(vals, vals[1:])):
        return f"view_scales ({shown}): scales must be strictly decreasing"
    return None


def check_local_config(lc) -> Optional[str]:
    """A :class:`~vforest.format.model.LocalFeatureConfig` that the SDK can extract exactly like the builder.

    The kind fixes the descriptor layout and width; an ORB config with SIFT settings (RootSIFT, a
    float layout, 128-D) is refused, and so is a SIFT config with a bit layout; so are view scales
    outside :func:`check_view_scales`'s bounds, and any view scales on ORB.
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
    if not 1 <= int(lc.max_features) <= MAX_LOCAL_FEATURES:
        return f"max_features={lc.max_features} outside 1..{MAX_LOCAL_FEATURES}"
    if not 16 <= int(lc.max_side) <= MAX_LOCAL_SIDE:
        return f"max_side={lc.max_side} outside 16..{MAX_LOCAL_SIDE} pixels"
    views = tuple(getattr(lc, "view_scales", ()) or ())
    problem = check_view_scales(views)
    if problem:
        return problem
    if kind == "orb" and views:
        return "view_scales is a SIFT setting; ORB builds its own pyramid (orb_n_levels, orb_scale_factor)"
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


# ------------------------------------------------------------------ routing (format 1.2, SPEC.md §3.5)
#: Routers a bundle may name (model.ROUTERS) and aggregate kinds the SDK computes.
AGGREGATE_KINDS = ("vlad",)
MAX_AGGREGATE_WORDS = 4096
MAX_AGGREGATE_INPUT_DIM = 1024
MAX_AGGREGATE_DIM = 4096
#: Largest VLAD vector before projection (n_words * input_dim).
MAX_AGGREGATE_INPUT = 1 << 20
#: Largest projection (dim * n_words * input_dim elements): bounds its decoded float16 and float32 copies.
MAX_PROJECTION_ELEMENTS = 1 << 24
#: Longest self_check_json string.
MAX_SELF_CHECK_BYTES = 1 << 16


def aggregate_input_dim(descriptor_layout: str, descriptor_dim: int) -> int:
    """Width of a local descriptor as the aggregate reads it: floats, or the bits of packed bytes."""
    return 8 * int(descriptor_dim) if descriptor_layout == "bits-u8" else int(descriptor_dim)


MAX_AUTO_IMAGES = 1 << 20


def check_routing(router: str, auto_images: int, auto_max_visit: int, self_check_bytes: int, n_clusters: int) -> Optional[str]:
    from .model import ROUTERS

    if router not in ROUTERS:
        return f"router {router!r} is not one of {', '.join(ROUTERS)}"
    if not 1 <= auto_images <= MAX_AUTO_IMAGES:
        return f"auto_images {auto_images} outside 1..{MAX_AUTO_IMAGES}"
    if not 1 <= auto_max_visit <= n_clusters:
        return f"auto_max_visit {auto_max_visit} outside 1..{n_clusters} (n_clusters)"
    if self_check_bytes > MAX_SELF_CHECK_BYTES:
        return f"self_check_json of {self_check_bytes} bytes, over {MAX_SELF_CHECK_BYTES}"
    return None


def check_aggregate(kind: str, n_words: int, input_dim: int, dim: int, want_input_dim: int) -> Optional[str]:
    """The declared sizes of a local aggregate: known kind, each size bounded, input width the local features'."""
    if kind not in AGGREGATE_KINDS:
        return f"aggregate kind {kind!r} is not one of {', '.join(AGGREGATE_KINDS)}"
    if not 1 <= n_words <= MAX_AGGREGATE_WORDS:
        return f"aggregate n_words {n_words} outside 1..{MAX_AGGREGATE_WORDS}"
    if not 1 <= input_dim <= MAX_AGGREGATE_INPUT_DIM:
        return f"aggregate input_dim {input_dim} outside 1..{MAX_AGGREGATE_INPUT_DIM}"
    if not 1 <= dim <= MAX_AGGREGATE_DIM:
        return f"aggregate dim {dim} outside 1..{MAX_AGGREGATE_DIM}"
    if n_words * input_dim > MAX_AGGREGATE_INPUT:
        return f"aggregate n_words x input_dim = {n_words * input_dim}, over {MAX_AGGREGATE_INPUT}"
    if dim * n_words * input_dim > MAX_PROJECTION_ELEMENTS:
        return f"aggregate projection of {dim} x {n_words * input_dim} elements, over {MAX_PROJECTION_ELEMENTS}"
    if input_dim != want_input_dim:
        return f"aggregate input_dim {input_dim} != {want_input_dim}, the local descriptors' width"
    return None


def aggregate_layout(n_words: int, input_dim: int, dim: int, n_images: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """dtype and shape of each section of a local aggregate, from its declared sizes."""
    return {
        "codebook": ("<f4", (n_words, input_dim)),
        "projection_mean": ("<f4", (n_words * input_dim,)),
        "projection": ("<f2", (dim, n_words * input_dim)),
        "image_descriptors": ("<f2", (n_images, dim)),
    }
