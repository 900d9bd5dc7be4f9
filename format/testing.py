"""Synthetic, valid bundle content for tests (no builder, no images needed).

``make_synthetic_content`` returns a :class:`BundleContent` with realistic
shapes: k-means-like centroids, contiguous per-cluster image ranges, genuine
vocabulary trees (node 0 = root, some branches stop early), tf-idf inverted
files in CSR form consistent with the norms, and per-image metadata.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .model import (
    VerificationModel,
    BundleContent,
    ClusterGuests,
    ClusterIndex,
    Decomposition,
    GlobalDescriptorConfig,
    Hierarchy,
    ImageRecord,
    InvertedFile,
    LocalAggregate,
    LocalFeatureConfig,
    ModelDescriptor,
    Routing,
    VocabularyTree,
)


def make_tree(rng: np.random.Generator, branching: int, depth: int, descriptor_dim: int = 128, prune: float = 0.15,
              kind: str = "float") -> VocabularyTree:
    """A vocabulary tree in breadth-first order; each non-root node stops early with probability ``prune``.
    ``kind`` "binary": ORB-style centres of ``descriptor_dim`` random bytes (packed bits)."""
    binary = kind == "binary"
    centres: list[np.ndarray] = [np.zeros(descriptor_dim, dtype=np.uint8 if binary else np.float32)]
    children: list[list[int]] = [[-1] * branching]
    node_word: list[int] = [-1]
    level = [(0, 0)]  # (node, depth of node)
    n_words = 0
    while level:
        nxt = []
        for node, d in level:
            if d == depth or (node != 0 and rng.random() < prune):
                node_word[node] = n_words
                n_words += 1
                continue
            for j in range(branching):
                c = len(centres)
                if binary:
                    centres.append(rng.integers(0, 256, descriptor_dim, dtype=np.uint8))
                else:
                    v = np.abs(rng.standard_normal(descriptor_dim)).astype(np.float32)
                    centres.append(np.sqrt(v / v.sum()))  # RootSIFT-like: non-negative, unit L2
                children.append([-1] * branching)
                node_word.append(-1)
                children[node][j] = c
                nxt.append((c, d + 1))
        level = nxt
    return VocabularyTree(
        branching=branching,
        depth=depth,
        centres=np.asarray(centres, dtype=np.uint8 if binary else np.float16),
        children=np.asarray(children, dtype=np.int32),
        node_word=np.asarray(node_word, dtype=np.int32),
        kind=kind,
    )


def make_cluster(rng: np.random.Generator, tree: VocabularyTree, image_start: int, image_count: int, words_per_image: int) -> ClusterIndex:
    """TF-IDF inverted file over random bags of words (Zipf-like word frequencies)."""
    n_words = tree.n_words
    p = 1.0 / np.arange(1, n_words + 1) ** 0.8
    p = rng.permutation(p / p.sum())
    bags = [rng.choice(n_words, size=max(1, int(rng.integers(words_per_image // 2, words_per_image + 1))), p=p) for _ in range(image_count)]
    df = np.zeros(n_words, dtype=np.int64)
    for bag in bags:
        df[np.unique(bag)] += 1
    idf = np.where(df > 0, np.log(max(image_count, 1) / np.maximum(df, 1)), 0.0).astype(np.float32)
    post_w: list[list[int]] = [[] for _ in range(n_words)]
    post_v: list[list[float]] = [[] for _ in range(n_words)]
    l1 = np.zeros(image_count, dtype=np.float32)
    l2 = np.zeros(image_count, dtype=np.float32)
    for i, bag in enumerate(bags):
        w, cnt = np.unique(bag, return_counts=True)
        vals = cnt / len(bag) * idf[w]
        l1[i] = np.abs(vals).sum()
        l2[i] = np.sqrt((vals**2).sum())
        for word, v in zip(w.tolist(), vals.tolist()):
            post_w[word].append(i)
            post_v[word].append(v)
    offsets = np.zeros(n_words + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(x) for x in post_w])
    images = np.asarray([i for x in post_w for i in x], dtype=np.uint32)
    weights = np.asarray([v for x in post_v for v in x], dtype=np.float32)
    return ClusterIndex(
        tree=tree,
        idf=idf,
        inverted=InvertedFile(offsets=offsets, images=images, weights=weights),
        image_start=image_start,
        image_count=image_count,
        image_norms_l1=l1,
        image_norms_l2=l2,
        score_mean=float(rng.uniform(0.01, 0.1)),
        score_std=float(rng.uniform(0.01, 0.05)),
    )


def make_guests(rng: np.random.Generator, host: ClusterIndex, images: np.ndarray, words_per_image: int, *,
                geometry: bool = True, block_images: int = 2) -> ClusterGuests:
    """A host cluster's record of guests ``images`` (format 1.5): random bags of the host's words weighted by the
    host's idf (postings of zero-weight words omitted, as the builder does), norms of those postings, and, with
    ``geometry``, random keypoints carrying the same words."""
    n_words, g = host.tree.n_words, int(len(images))
    idf = np.asarray(host.idf, np.float64)
    rows, cols, vals = [], [], []
    l1 = np.zeros(g, np.float32)
    l2 = np.zeros(g, np.float32)
    bags = []
    for j in range(g):
        bag = rng.integers(0, n_words, size=int(rng.integers(1, words_per_image + 1)))
        bags.append(bag)
        w, cnt = np.unique(bag, return_counts=True)
        v = cnt / len(bag) * idf[w]
        keep = v > 0
        rows += w[keep].tolist()
        cols += [j] * int(keep.sum())
        vals += v[keep].tolist()
        l1[j] = np.abs(v[keep]).sum()
        l2[j] = np.sqrt((v[keep] ** 2).sum())
    order = np.lexsort((np.asarray(cols, np.int64), np.asarray(rows, np.int64)))
    words_of = np.asarray(rows, np.int64)[order]
    offsets = np.zeros(n_words + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(words_of, minlength=n_words))
    inv = InvertedFile(offsets=offsets, images=np.asarray(cols, np.uint32)[order], weights=np.asarray(vals, np.float32)[order])
    geo = None
    if geometry:
        from .geometry import make_cluster_geometry

        kps = [rng.uniform(0, 640, size=(len(bag), 2)).astype(np.float32) for bag in bags]
        geo = make_cluster_geometry(kps, bags, units_per_pixel=8, block_images=block_images)
    return ClusterGuests(images=np.asarray(images, np.uint32), inverted=inv, image_norms_l1=l1, image_norms_l2=l2, geometry=geo)


def add_guests(content: BundleContent, per_cluster: int = 3, seed: int = 0, words_per_image: int = 20) -> BundleContent:
    """Give every cluster up to ``per_cluster`` guests (format 1.5): the images just outside its range on either
    side (its boundary neighbours in bundle order), with geometry when the cluster has one.  In place; returns it."""
    rng = np.random.default_rng([seed, 15])
    n = len(content.images)
    for cl in content.clusters:
        lo, hi = int(cl.image_start), int(cl.image_start + cl.image_count)
        near = sorted(set(range(max(0, lo - per_cluster), lo)) | set(range(hi, min(n, hi + per_cluster))))
        near = near[:per_cluster] if len(near) > per_cluster else near
        cl.guests = make_guests(rng, cl, np.asarray(near, np.int64), words_per_image, geometry=cl.geometry is not None) if near else None
    return content


def make_routing(n_images: int, n_clusters: int, seed: int = 0, *, input_dim: int = 128, n_words: int = 8, dim: int = 16,
                 router: str = "images") -> Routing:
    """A small valid Routing with a VLAD aggregate: random codebook and projection, unit-norm image rows (every
    fifth image without local features: a zero row), deterministic given ``seed``.  Not fitted to anything."""
    rng = np.random.default_rng([seed, 12])
    codebook = np.abs(rng.standard_normal((n_words, input_dim))).astype(np.float32)
    codebook = np.sqrt(codebook / codebook.sum(axis=1, keepdims=True))  # RootSIFT-like rows
    d = n_words * input_dim
    proj = (rng.standard_normal((dim, d)) / np.sqrt(d)).astype(np.float32)
    desc = rng.standard_normal((n_images, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    desc[::5] = 0.0
    agg = LocalAggregate(kind="vlad", codebook=codebook, projection_mean=(0.01 * rng.standard_normal(d)).astype(np.float32),
                         projection=proj, image_descriptors=desc.astype(np.float16))
    check = {"queries": 40, "reach_at_1": 0.9, "r_at_1": 0.85, "synthetic": True}
    return Routing(router=router, aggregate=agg, auto_images=3, auto_max_visit=min(2, n_clusters),
                   self_check_json=json.dumps(check, sort_keys=True))


def make_hierarchy(n_images: int, walk_frames: int = 4) -> Hierarchy:
    """A valid two-level hierarchy (deck, area) for the synthetic images: ``place{i // 4}`` is area i // 4 of deck
    (i // 4) % 2; every ``walk_frames`` consecutive images are one walk; area 0 is transit.  Reliability and the
    walk evidence exponent are not their defaults, so FlatBuffers stores them (and a fuzzer can reach them)."""
    areas = [i // 4 for i in range(n_images)]
    decks = tuple(sorted({str(a % 2) for a in areas}))
    area_values = tuple(sorted({f"area{a:05d}" for a in areas}))
    iv = np.array([[decks.index(str(a % 2)), area_values.index(f"area{a:05d}")] for a in areas], np.uint32).reshape(n_images, 2)
    flags = np.array([1 if a == 0 else 0 for a in areas], np.uint8)
    n_walks = (n_images + walk_frames - 1) // walk_frames
    walk = np.stack([np.arange(n_images) // walk_frames, np.arange(n_images) % walk_frames], axis=1).astype(np.int32)
    return Hierarchy(("deck", "area"), (decks, area_values), iv, flags, tuple(f"walk{w:03d}" for w in range(n_walks)), walk,
                     (0.3, 0.7), walk_evidence_exponent=0.5)


def _aggregate_width(local: LocalFeatureConfig) -> int:
    from vforest.sdk.aggregate import input_dim_of  # the runtime's rule: bit rows are unpacked to 0/1 floats

    return input_dim_of(local.descriptor_layout, local.descriptor_dim)


def make_synthetic_content(
    n_images: int = 40,
    n_clusters: int = 3,
    dim: int = 64,
    seed: int = 0,
    *,
    branching: int = 4,
    depth: int = 3,
    words_per_image: int = 60,
    onnx_model: Optional[bytes] = b"\x08\x07synthetic-onnx-placeholder",
    whitening: bool = True,
    random_init: bool = True,
    geometry: bool = True,
    routing: bool = False,
    hierarchy: bool = False,
    guests: int = 0,
    local_kind: str = "sift",
) -> BundleContent:
    """A valid, deterministic (given ``seed``) BundleContent.

    ``onnx_model`` is embedded verbatim (its sha256 goes into the model
    descriptor); it is not a runnable model unless you pass real ONNX bytes.
    ``routing`` adds a format 1.2 :func:`make_routing` (SIFT-width aggregate); ``hierarchy`` a
    :func:`make_hierarchy` (format 1.3 fields set); ``guests`` gives every cluster up to that many guests
    (format 1.5, :func:`add_guests`).  ``local_kind`` "orb": ORB local features (format 1.4 binary trees of packed
    bits, a bit-width aggregate), with a small ORB border and patch so that images of a few dozen pixels have keypoints.
    """
    if n_clusters < 1 or n_images < n_clusters:
        raise ValueError("need n_clusters >= 1 and n_images >= n_clusters")
    if local_kind not in ("sift", "orb"):
        raise ValueError(f"local_kind must be 'sift' or 'orb', got {local_kind!r}")
    orb = local_kind == "orb"
    rng = np.random.default_rng(seed)
    out_dim = dim * 2 if whitening else dim
    # cluster sizes: every cluster non-empty, otherwise random
    cuts = np.sort(rng.choice(np.arange(1, n_images), size=n_clusters - 1, replace=False)) if n_clusters > 1 else np.array([], dtype=int)
    bounds = np.concatenate([[0], cuts, [n_images]]).astype(np.int64)
    sizes = np.diff(bounds)
    centroids = rng.standard_normal((n_clusters, dim)).astype(np.float32)
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    labels = np.repeat(np.arange(n_clusters), sizes)
    desc = centroids[labels] + 0.3 * rng.standard_normal((n_images, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    distortion = float(((desc - centroids[labels]) ** 2).sum())
    local = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8",
                               orb_edge_threshold=8, orb_patch_size=8) if orb else LocalFeatureConfig()
    tree_kw = {"descriptor_dim": local.descriptor_dim, "kind": "binary"} if orb else {}
    clusters = [
        make_cluster(rng, make_tree(rng, branching, depth, **tree_kw), int(bounds[c]), int(sizes[c]), words_per_image)
        for c in range(n_clusters)
    ]
    if geometry:  # format >= 1.1: a geometric record per image (random positions, words of the cluster's tree)
        from .geometry import make_cluster_geometry

        for cl in clusters:
            n_feat = rng.integers(0, 2 * words_per_image, size=cl.image_count)
            n_feat[::7] = 0  # some images without features
            kps = [rng.uniform(0, 640, size=(int(m), 2)).astype(np.float32) for m in n_feat]
            wds = [rng.integers(0, cl.tree.n_words, size=int(m)) for m in n_feat]
            cl.geometry = make_cluster_geometry(kps, wds, units_per_pixel=8, block_images=3)
    images = []
    for i in range(n_images):
        has_pos = i % 5 != 4
        images.append(
            ImageRecord(
                image_id=f"img{i:06d}",
                place=f"place{i // 4:05d}",
                source=f"cluster{labels[i]}/img_{i:06d}.jpg",
                cluster=int(labels[i]),
                position=(float(i), float(2 * i) * 0.5, 1.5) if has_pos else None,
                heading=float((37 * i) % 360) if i % 3 else None,
            )
        )
    model = ModelDescriptor(
        architecture="efficientnet-lite0",
        weights=f"random-init:seed={seed}" if random_init else "imagenet:" + "ab" * 32,
        input_size=224,
        mean=(123.675, 116.28, 103.53),
        std=(58.395, 57.12, 57.375),
        pooling="gem",
        output_dim=out_dim,
        quantization="int8-qdq-per-channel",
        onnx_sha256=hashlib.sha256(onnx_model).hexdigest() if onnx_model is not None else "",
    )
    gc = GlobalDescriptorConfig(
        preset="compact" if whitening else "paper",
        distance="l2" if whitening else "l1",
        l2_normalize=True,
        dim=dim,
        whitening_mean=rng.standard_normal(out_dim).astype(np.float32) if whitening else None,
        whitening_matrix=rng.standard_normal((dim, out_dim)).astype(np.float32) if whitening else None,
    )
    content = BundleContent(
        producer="vforest-format synthetic 0.1.0",
        created_unix=1_700_000_000 + seed,
        model=model,
        global_config=gc,
        local_config=local,
        decomposition=Decomposition(
            algorithm="kmeans++",
            k=n_clusters,
            distance="l2",
            centroids=centroids,
            cluster_sizes=sizes.astype(np.int64),
            balance=float(n_images / (n_clusters * sizes.max())),
            distortion=distortion,
            seed=seed,
        ),
        clusters=clusters,
        images=images,
        image_descriptors=desc.astype(np.float16),
        onnx_model=onnx_model,
        build_report_json=json.dumps({"synthetic": True, "seed": seed, "n_images": n_images}, sort_keys=True),
        verification=VerificationModel(
            geometric_model="homography", threshold_px=3.0, top_n=10,
            fusion_features=("merged", "inliers"), fusion_coefficients=(-1.0, 0.5, 0.25),
            confidence_features=("probability",), confidence_coefficients=(-2.0, 4.0), report_json='{"synthetic": true}',
        ) if geometry else None,
        routing=make_routing(n_images, n_clusters, seed, input_dim=_aggregate_width(local)) if routing else None,
        hierarchy=make_hierarchy(n_images) if hierarchy else None,
    )
    return add_guests(content, guests, seed) if guests else content


# --------------------------------------------------------------------------- hostile bundles
# Tools to take a bundle file apart and put it back with every checksum recomputed, so tests and
# the fuzzer (format/fuzz.py) reach the semantic checks instead of stopping at a CRC.

#: FlatBuffers layout of vforest.fbs: table -> [(field, slot, kind)]; kind is a struct format for
#: scalars, "str" for strings, "vec" for scalar vectors, a table name, or "[Table]" for a vector of tables.
SCHEMA: dict[str, list[tuple[str, int, str]]] = {
    "Bundle": [("format_major", 0, "<H"), ("format_minor", 1, "<H"), ("producer", 2, "str"), ("created_unix", 3, "<q"),
               ("model", 4, "ModelDescriptor"), ("global_config", 5, "GlobalDescriptorConfig"),
               ("local_config", 6, "LocalFeatureConfig"), ("decomposition", 7, "Decomposition"), ("clusters", 8, "[Cluster]"),
               ("images", 9, "Images"), ("image_descriptors_section", 10, "<i"), ("build_report_json", 11, "str"),
               ("hierarchy", 13, "Hierarchy"), ("routing", 14, "Routing")],
    "Hierarchy": [("levels", 0, "[HierarchyLevel]"), ("image_values_section", 1, "<i"), ("image_flags_section", 2, "<i"),
                  ("walk_offsets_section", 3, "<i"), ("walk_data_section", 4, "<i"), ("image_walk_section", 5, "<i"),
                  ("walk_evidence_exponent", 6, "<d")],
    "HierarchyLevel": [("name", 0, "str"), ("value_offsets_section", 1, "<i"), ("value_data_section", 2, "<i"),
                       ("reliability", 3, "<d")],
    "Routing": [("router", 0, "str"), ("aggregate", 1, "LocalAggregate"), ("auto_images", 2, "<I"), ("auto_max_visit", 3, "<I"),
                ("self_check_json", 4, "str")],
    "LocalAggregate": [("kind", 0, "str"), ("n_words", 1, "<I"), ("input_dim", 2, "<I"), ("dim", 3, "<I"),
                       ("codebook_section", 4, "<i"), ("projection_mean_section", 5, "<i"), ("projection_section", 6, "<i"),
                       ("image_descriptors_section", 7, "<i")],
    "ModelDescriptor": [("architecture", 0, "str"), ("weights", 1, "str"), ("input_size", 2, "<I"), ("mean", 3, "vec<d"),
                        ("std", 4, "vec<d"), ("pooling", 5, "str"), ("output_dim", 6, "<I"), ("quantization", 7, "str"),
                        ("onnx_sha256", 8, "str"), ("input_name", 9, "str"), ("output_name", 10, "str"), ("gem_p", 11, "<d"),
                        ("onnx_section", 12, "<i")],
    "GlobalDescriptorConfig": [("preset", 0, "str"), ("distance", 1, "str"), ("l2_normalize", 2, "<B"), ("dim", 3, "<I"),
                               ("whitening_mean_section", 4, "<i"), ("whitening_matrix_section", 5, "<i"), ("cnn_input", 6, "str")],
    "LocalFeatureConfig": [("kind", 0, "str"), ("max_features", 1, "<I"), ("max_side", 2, "<I"), ("rootsift", 3, "<B"),
                           ("descriptor_dim", 4, "<I"), ("view_scales", 11, "vec<d")],
    "Decomposition": [("algorithm", 0, "str"), ("k", 1, "<I"), ("distance", 2, "str"), ("centroids_section", 3, "<i"),
                      ("cluster_sizes_section", 4, "<i"), ("balance", 5, "<d"), ("distortion", 6, "<d"), ("seed", 7, "<q")],
    "VocabularyTree": [("branching", 0, "<I"), ("depth", 1, "<I"), ("n_nodes", 2, "<I"), ("n_words", 3, "<I"),
                       ("centres_section", 4, "<i"), ("children_section", 5, "<i"), ("node_word_section", 6, "<i")],
    "InvertedFile": [("nnz", 0, "<Q"), ("offsets_section", 1, "<i"), ("images_section", 2, "<i"), ("weights_section", 3, "<i")],
    "Cluster": [("image_start", 0, "<Q"), ("image_count", 1, "<Q"), ("tree", 2, "VocabularyTree"), ("idf_section", 3, "<i"),
                ("inverted", 4, "InvertedFile"), ("norms_l1_section", 5, "<i"), ("norms_l2_section", 6, "<i"),
                ("score_mean", 7, "<d"), ("score_std", 8, "<d"), ("guests", 10, "ClusterGuests")],
    "ClusterGuests": [("images_section", 0, "<i"), ("inverted", 1, "InvertedFile"), ("norms_l1_section", 2, "<i"),
                      ("norms_l2_section", 3, "<i"), ("geometry", 4, "ClusterGeometry")],
    "ClusterGeometry": [("layout", 0, "<H"), ("units_per_pixel", 1, "<I"), ("n_features", 2, "<Q"), ("block_images", 3, "<I"),
                        ("counts_section", 4, "<i"), ("points_sections", 5, "vec<i"), ("words_sections", 6, "vec<i")],
    "Images": [("count", 0, "<Q"), ("cluster_section", 1, "<i"), ("flags_section", 2, "<i"), ("position_section", 3, "<i"),
               ("heading_section", 4, "<i"), ("string_offsets_section", 5, "<i"), ("string_data_section", 6, "<i")],
}


@dataclass(frozen=True)
class MetaField:
    """A field present in the metadata buffer: ``path`` like ``clusters/1/tree/branching``."""

    path: str
    kind: str  # struct format ("<I", ...), "str" or "vec<d"
    pos: int  # absolute byte position of the scalar / of the string or vector length prefix


def zstd_rle_frame(n: int, byte: int = 0, *, body: Optional[bytes] = None) -> bytes:
    """A zstd frame declaring ``n`` content bytes, made of RLE blocks of ``byte`` (the densest frame zstd has).

    With ``body`` the frame header is followed by ``body`` instead of the blocks (a frame that
    declares ``n`` bytes but is broken after its header).  Built by hand so a test can declare
    gigabytes in kilobytes without compressing them.
    """
    import struct

    head = struct.pack("<IBB", 0xFD2FB528, 0b11000000, 0x50) + struct.pack("<Q", n)  # 8-byte FCS, 1 MiB window
    if body is not None:
        return head + body
    block = 1 << 17
    full, rest = divmod(n, block)
    rle = lambda size, last: ((size << 3) | (1 << 1) | last).to_bytes(3, "little") + bytes([byte])  # noqa: E731
    if rest or not full:
        return head + rle(block, 0) * full + rle(rest, 1)
    return head + rle(block, 0) * (full - 1) + rle(block, 1)


class BundleParts:
    """A bundle file taken apart: metadata buffer, section entries and stored payloads.

    Edit ``meta`` (through :meth:`set_field`), entries and payloads (through :meth:`set_array` or
    :meth:`set_stored`), then :meth:`to_bytes` lays the file out again as the writer does and
    recomputes every section CRC and the header CRC.  Nothing is validated: this makes hostile
    bundles on purpose.
    """

    def __init__(self, data: bytes) -> None:
        from . import layout as L

        h = L.HEADER_STRUCT.unpack(data[: L.HEADER_SIZE])
        mo, ml, to, tl, n = h[7], h[8], h[9], h[10], h[11]
        self.version = (h[2], h[3])
        self.meta = bytearray(data[mo : mo + ml])
        self.entries = np.frombuffer(data[to : to + tl], dtype=L.SECTION_DTYPE, count=n).copy()
        self.payloads = [bytes(data[int(e["offset"]) : int(e["offset"]) + int(e["length"])]) for e in self.entries]

    @classmethod
    def read(cls, path) -> "BundleParts":
        with open(path, "rb") as f:
            return cls(f.read())

    def copy(self) -> "BundleParts":
        other = object.__new__(BundleParts)
        other.version, other.meta, other.entries, other.payloads = self.version, bytearray(self.meta), self.entries.copy(), list(self.payloads)
        return other

    # ---------------------------------------------------------------- sections
    def index(self, name: str) -> int:
        hits = np.flatnonzero(self.entries["name"] == name.encode())
        if not hits.size:
            raise KeyError(name)
        return int(hits[0])

    def name(self, i: int) -> str:
        return bytes(self.entries["name"][i]).decode("utf-8", "replace")

    def array(self, i: int, max_bytes: int = 64 << 20) -> np.ndarray:
        """Section ``i`` decoded as the section table describes it (a writable copy); ValueError over ``max_bytes``."""
        import zstandard

        from . import layout as L

        e = self.entries[i]
        if int(e["uncompressed_length"]) > max_bytes:
            raise ValueError(f"section {i} declares {int(e['uncompressed_length'])} bytes, over {max_bytes}")
        raw = self.payloads[i]
        if int(e["codec"]) == L.CODEC_ZSTD:
            raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=int(e["uncompressed_length"]))
        shape = tuple(int(x) for x in e["shape"][: int(e["ndim"])])
        return np.frombuffer(raw, dtype=L.DTYPE_CODES[int(e["dtype"])]).reshape(shape).copy()

    def set_array(self, i: int, arr: np.ndarray, *, codec: Optional[str] = None) -> None:
        """Replace section ``i`` with ``arr`` (its dtype and shape), keeping the codec unless told."""
        import zstandard

        from . import layout as L

        arr = np.ascontiguousarray(arr)
        raw = arr.tobytes()
        c = (L.CODEC_ZSTD if codec == "zstd" else L.CODEC_RAW) if codec else int(self.entries[i]["codec"])
        stored = zstandard.ZstdCompressor(level=3, write_content_size=True).compress(raw) if c == L.CODEC_ZSTD else raw
        self.set_stored(i, stored, codec=c, uncompressed_length=len(raw), dtype=arr.dtype.str, shape=arr.shape)

    def set_stored(self, i: int, stored: bytes, *, codec: int, uncompressed_length: int, dtype: str, shape: tuple[int, ...]) -> None:
        """Replace section ``i``'s stored bytes and declared layout verbatim."""
        from . import layout as L

        e = self.entries[i]
        e["codec"], e["uncompressed_length"] = codec, uncompressed_length
        e["dtype"], e["ndim"] = L.DTYPE_TO_CODE[np.dtype(dtype).str], len(shape)
        e["shape"] = list(shape) + [0] * (L.MAX_NDIM - len(shape))
        self.payloads[i] = bytes(stored)

    # ---------------------------------------------------------------- metadata
    def fields(self) -> list[MetaField]:
        """Every scalar, string and scalar vector present in the metadata (absent = schema default, not editable)."""
        import flatbuffers

        buf = bytes(self.meta)
        out: list[MetaField] = []

        def walk(tab: "flatbuffers.table.Table", tname: str, prefix: str) -> None:
            for fname, slot, kind in SCHEMA[tname]:
                o = tab.Offset(4 + 2 * slot)
                if not o:
                    continue
                p = tab.Pos + o
                path = prefix + fname
                if kind in ("str",) or kind.startswith("vec"):
                    out.append(MetaField(path, kind, tab.Indirect(p)))
                elif kind.startswith("["):
                    start, n = tab.Vector(o), tab.VectorLen(o)
                    for j in range(min(n, 4096)):
                        walk(flatbuffers.table.Table(buf, tab.Indirect(start + 4 * j)), kind[1:-1], f"{path}/{j}/")
                elif kind in SCHEMA:
                    walk(flatbuffers.table.Table(buf, tab.Indirect(p)), kind, path + "/")
                else:
                    out.append(MetaField(path, kind, p))

        root = flatbuffers.table.Table(buf, int.from_bytes(buf[:4], "little"))
        walk(root, "Bundle", "")
        return out

    def field(self, path: str) -> MetaField:
        for f in self.fields():
            if f.path == path:
                return f
        raise KeyError(f"{path} is not present in the metadata")

    def get_field(self, path: str):
        import struct

        f = self.field(path)
        if f.kind == "str":
            n = int.from_bytes(self.meta[f.pos : f.pos + 4], "little")
            return bytes(self.meta[f.pos + 4 : f.pos + 4 + n])
        if f.kind.startswith("vec"):
            n = int.from_bytes(self.meta[f.pos : f.pos + 4], "little")
            return list(struct.unpack_from(f"<{n}{f.kind[4:]}", self.meta, f.pos + 4))
        return struct.unpack_from(f.kind, self.meta, f.pos)[0]

    def set_field(self, path: str, value) -> None:
        """Overwrite a present field in place: a scalar, a string of the same byte length, or a vector's values."""
        import struct

        f = self.field(path)
        if f.kind == "str":
            n = int.from_bytes(self.meta[f.pos : f.pos + 4], "little")
            value = bytes(value)
            if len(value) != n:
                raise ValueError(f"{path}: a string of {n} bytes can only be replaced by {n} bytes")
            self.meta[f.pos + 4 : f.pos + 4 + n] = value
        elif f.kind.startswith("vec"):
            n = int.from_bytes(self.meta[f.pos : f.pos + 4], "little")
            vals = list(value)[:n] + [0] * max(0, n - len(list(value)))
            struct.pack_into(f"<{n}{f.kind[4:]}", self.meta, f.pos + 4, *vals)
        else:
            struct.pack_into(f.kind, self.meta, f.pos, value)

    # ---------------------------------------------------------------- bytes
    def to_bytes(self) -> bytes:
        """The file, laid out as the writer does, with every section CRC and the header CRC recomputed."""
        import zlib

        from . import layout as L

        meta = bytes(self.meta)
        tab = self.entries.copy()
        table_off = L.align(L.HEADER_SIZE + len(meta))
        pos = L.align(table_off + len(tab) * L.SECTION_ENTRY_SIZE)
        for i, payload in enumerate(self.payloads):
            pos = L.align(pos)
            tab[i]["offset"], tab[i]["length"], tab[i]["crc32"] = pos, len(payload), zlib.crc32(payload)
            pos += len(payload)
        file_size = L.align(pos)
        table = tab.tobytes()
        head = L.HEADER_STRUCT.pack(L.MAGIC, L.FILE_IDENTIFIER, self.version[0], self.version[1], L.HEADER_SIZE, 0, file_size,
                                    L.HEADER_SIZE, len(meta), table_off, len(table), len(tab), L.SECTION_ENTRY_SIZE, b"", 0)[: L.HEADER_CRC_OFFSET]
        crc = zlib.crc32(table, zlib.crc32(meta, zlib.crc32(head)))
        out = bytearray(file_size)
        out[: L.HEADER_SIZE] = head + crc.to_bytes(4, "little")
        out[L.HEADER_SIZE : L.HEADER_SIZE + len(meta)] = meta
        out[table_off : table_off + len(table)] = table
        for i, payload in enumerate(self.payloads):
            o = int(tab[i]["offset"])
            out[o : o + len(payload)] = payload
        return bytes(out)

    def write(self, path) -> None:
        with open(path, "wb") as f:
            f.write(self.to_bytes())


def tiny_onnx_model(seed: int = 0, input_size: int = 32, output_dim: int = 32) -> bytes:
    """A small random-init conv net, (N,3,S,S) -> conv(S/8)/(S/8) -> relu -> global average pool -> (N, output_dim).

    Real ONNX (needs the ``onnx`` package, a build dependency), so a synthetic bundle can be
    opened and queried by the SDK.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    k = max(1, input_size // 8)
    w = (rng.standard_normal((output_dim, 3, k, k)) * 0.2).astype(np.float32)
    b = (rng.standard_normal(output_dim) * 0.1).astype(np.float32)
    nodes = [
        helper.make_node("Conv", ["image", "W", "B"], ["c"], strides=[k, k], kernel_shape=[k, k]),
        helper.make_node("Relu", ["c"], ["r"]),
        helper.make_node("GlobalAveragePool", ["r"], ["p"]),
        helper.make_node("Flatten", ["p"], ["descriptor"], axis=1),
    ]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, input_size, input_size])],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", output_dim])],
        initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], producer_name="vforest-format-testing")
    model.ir_version = 8
    return model.SerializeToString()


def make_queryable_content(n_images: int = 24, n_clusters: int = 3, dim: int = 16, seed: int = 0, **kw) -> BundleContent:
    """Synthetic content with a real embedded ONNX model, so ``vforest.sdk.Index`` can open and query it."""
    onnx_bytes = tiny_onnx_model(seed, input_size=32, output_dim=2 * dim)
    c = make_synthetic_content(n_images, n_clusters, dim, seed, onnx_model=onnx_bytes, whitening=True, **kw)
    c.model.input_size = 32
    c.model.quantization = "fp32"
    c.model.pooling = "mac"
    c.local_config.max_features = 200
    c.local_config.max_side = 128
    return c


def query_image(seed: int = 0, side: int = 96) -> np.ndarray:
    """A textured 8-bit BGR image with plenty of SIFT keypoints."""
    rng = np.random.default_rng(seed)
    img = (rng.random((side // 8, side // 8, 3)) * 255).astype(np.uint8)
    return np.ascontiguousarray(np.kron(img, np.ones((8, 8, 1), np.uint8)))
