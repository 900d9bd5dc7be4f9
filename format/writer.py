"""Serialise a :class:`BundleContent` to a bundle file (atomic, deterministic)."""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import flatbuffers
import numpy as np
import zstandard

from . import layout as L
from .atomic import atomic_output
from .errors import InvalidContentError
from .fb import Bundle as fbBundle
from .fb import Cluster as fbCluster
from .fb import ClusterGeometry as fbGeometry
from .fb import ClusterGuests as fbGuests
from .fb import Decomposition as fbDecomposition
from .fb import GlobalDescriptorConfig as fbGlobal
from .fb import Hierarchy as fbHierarchy
from .fb import HierarchyLevel as fbLevel
from .fb import Images as fbImages
from .fb import InvertedFile as fbInverted
from .fb import LocalAggregate as fbAggregate
from .fb import LocalFeatureConfig as fbLocal
from .fb import ModelDescriptor as fbModel
from .fb import Routing as fbRouting
from .fb import VerificationModel as fbVerification
from .fb import VocabularyTree as fbTree
from . import validate as V
from .geometry import GEOMETRY_LAYOUT, check_geometry, encode_words, image_offsets
from .model import MAX_LEVELS, BundleContent, ClusterGeometry, ClusterGuests, ClusterIndex, Hierarchy, Routing, VerificationModel
from .validate import TREE_OF_LAYOUT, check_cluster_arrays, check_local_config

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class _PlannedSection:
    name: str
    payload: memoryview  # stored bytes
    codec: int
    dtype_code: int
    shape: tuple[int, ...]
    uncompressed_length: int
    crc32: int


class _Sections:
    def __init__(self, zstd_level: int) -> None:
        self.items: list[_PlannedSection] = []
        self._cctx = zstandard.ZstdCompressor(level=zstd_level, write_content_size=True, write_checksum=False, threads=0)

    def add(self, name: str, array: np.ndarray, dtype: str, *, compress: bool = False) -> int:
        arr = np.ascontiguousarray(array, dtype=np.dtype(dtype))
        if arr.ndim > L.MAX_NDIM:
            raise InvalidContentError(f"section {name}: {arr.ndim} dimensions (at most {L.MAX_NDIM})")
        if len(name.encode("utf-8")) > 64:
            raise InvalidContentError(f"section name {name!r} longer than 64 bytes")
        raw = memoryview(arr.reshape(-1).view(np.uint8)) if arr.size else memoryview(b"")
        codec, payload = L.CODEC_RAW, raw
        if compress and raw.nbytes:
            packed = self._cctx.compress(raw)
            if len(packed) < raw.nbytes:
                codec, payload = L.CODEC_ZSTD, memoryview(packed)
        self.items.append(
            _PlannedSection(name, payload, codec, L.DTYPE_TO_CODE[arr.dtype.str], tuple(arr.shape), raw.nbytes, zlib.crc32(payload))
        )
        return len(self.items) - 1

    def add_bytes(self, name: str, data: bytes) -> int:
        return self.add(name, np.frombuffer(data, dtype=np.uint8), "|u1")


def _str(b: flatbuffers.Builder, s: Optional[str]) -> int:
    return b.CreateString("" if s is None else str(s))


def _f32(x: object, what: str, shape: Optional[tuple[int, ...]] = None) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float32)
    if shape is not None and arr.shape != shape:
        raise InvalidContentError(f"{what}: shape {arr.shape}, expected {shape}")
    return arr


def _check_content(c: BundleContent) -> None:
    d = c.decomposition
    problem = check_local_config(c.local_config)
    if problem:
        raise InvalidContentError(f"local_config: {problem}")
    n = len(c.images)
    desc = np.asarray(c.image_descriptors)
    if desc.ndim != 2 or desc.shape[0] != n:
        raise InvalidContentError(f"image_descriptors: shape {desc.shape}, expected ({n}, dim)")
    if d.k != len(c.clusters):
        raise InvalidContentError(f"decomposition.k = {d.k} but {len(c.clusters)} clusters")
    cent = np.asarray(d.centroids)
    if cent.ndim != 2 or cent.shape[0] != d.k:
        raise InvalidContentError(f"decomposition.centroids: shape {cent.shape}, expected ({d.k}, dim)")
    if np.asarray(d.cluster_sizes).shape != (d.k,):
        raise InvalidContentError(f"decomposition.cluster_sizes: shape {np.asarray(d.cluster_sizes).shape}, expected ({d.k},)")
    for i, cl in enumerate(c.clusters):
        if cl.image_start < 0 or cl.image_count < 0 or cl.image_start + cl.image_count > n:
            raise InvalidContentError(f"cluster {i}: image range [{cl.image_start}, {cl.image_start + cl.image_count}) outside 0..{n}")
    for i, im in enumerate(c.images):
        if not 0 <= im.cluster < d.k:
            raise InvalidContentError(f"image {i}: cluster {im.cluster} outside 0..{d.k - 1}")
        if im.position is not None and len(im.position) != 3:
            raise InvalidContentError(f"image {i}: position must be (x, y, z)")
        for what in ("image_id", "place", "source"):
            if len(str(getattr(im, what)).encode("utf-8")) > V.MAX_IMAGE_STRING_BYTES:
                raise InvalidContentError(f"image {i}: {what} longer than {V.MAX_IMAGE_STRING_BYTES} bytes")
    if len(c.model.mean) != 3 or len(c.model.std) != 3:
        raise InvalidContentError("model.mean and model.std must have 3 values")
    # the invariants the reader checks at open (format/validate.py): never write a bundle it would refuse
    m, lc = c.model, c.local_config
    for where, problem in (
        ("model", V.check_model_descriptor(int(m.input_size), int(m.output_dim), m.mean, m.std, float(m.gem_p))),
        ("global_config", V.check_distance("distance", c.global_config.distance)),
        ("global_config", V.check_cnn_input(c.global_config.cnn_input)),
        ("decomposition", V.check_distance("distance", d.distance)),
        ("clusters", V.check_partition([int(cl.image_start) for cl in c.clusters], [int(cl.image_count) for cl in c.clusters], n)),
    ):
        if problem:
            raise InvalidContentError(f"{where}: {problem}")


def _cluster(b: flatbuffers.Builder, s: _Sections, i: int, cl: ClusterIndex, zstd: bool, layout: str, n_images: int) -> int:
    t, inv = cl.tree, cl.inverted
    tree_kind, centres_dtype = TREE_OF_LAYOUT[layout]
    if (getattr(t, "kind", "float") or "float") != tree_kind:
        raise InvalidContentError(
            f"cluster {i}: a {getattr(t, 'kind', 'float')!r} vocabulary tree in a bundle whose descriptor layout "
            f"{layout!r} needs {tree_kind!r} trees"
        )
    if tree_kind == "binary" and np.asarray(t.centres).dtype != np.uint8:
        raise InvalidContentError(f"cluster {i}: binary tree node descriptors must be packed uint8 bits")
    centres = np.asarray(t.centres, dtype=np.dtype(centres_dtype))
    children = np.asarray(t.children, dtype=np.int32)
    node_word = np.asarray(t.node_word, dtype=np.int32)
    offsets = np.asarray(inv.offsets, dtype=np.int64)
    images = np.asarray(inv.images, dtype=np.uint32)
    weights = np.asarray(inv.weights, dtype=np.float32)
    idf = np.asarray(cl.idf, dtype=np.float32)
    l1 = np.asarray(cl.image_norms_l1, dtype=np.float32)
    l2 = np.asarray(cl.image_norms_l2, dtype=np.float32)
    n_words = int((node_word >= 0).sum()) if node_word.ndim == 1 else -1
    problem = V.check_cluster_counts(int(t.branching), int(t.depth), int(centres.shape[0]) if centres.ndim else 0, n_words,
                                     int(images.shape[0]) if images.ndim else 0, int(cl.image_count),
                                     float(cl.score_mean), float(cl.score_std))
    problem = problem or V.check_cluster_arrays(
        int(t.branching), centres, children, node_word, n_words, idf, offsets, images, weights, l1, l2, int(cl.image_count),
        depth=int(t.depth),
    )
    if problem:
        raise InvalidContentError(f"cluster {i}: {problem}")
    p = f"cluster/{i}/"
    sec = {
        "centres": s.add(p + "tree.centres", centres, centres_dtype, compress=zstd),
        "children": s.add(p + "tree.children", children, "<i4", compress=zstd),
        "node_word": s.add(p + "tree.node_word", node_word, "<i4", compress=zstd),
        "idf": s.add(p + "idf", idf, "<f4"),
        "offsets": s.add(p + "inverted.offsets", offsets, "<i8", compress=zstd),
        "images": s.add(p + "inverted.images", images, "<u4", compress=zstd),
        "weights": s.add(p + "inverted.weights", weights, "<f4", compress=zstd),
        "l1": s.add(p + "norms_l1", l1, "<f4"),
        "l2": s.add(p + "norms_l2", l2, "<f4"),
    }
    fbTree.Start(b)
    fbTree.AddBranching(b, int(t.branching))
    fbTree.AddDepth(b, int(t.depth))
    fbTree.AddNNodes(b, int(centres.shape[0]))
    fbTree.AddNWords(b, n_words)
    fbTree.AddCentresSection(b, sec["centres"])
    fbTree.AddChildrenSection(b, sec["children"])
    fbTree.AddNodeWordSection(b, sec["node_word"])
    tree_off = fbTree.End(b)
    inv_off = _inverted_table(b, int(images.shape[0]), sec["offsets"], sec["images"], sec["weights"])
    geo_off = _geometry(b, s, i, cl.geometry, int(cl.image_count), n_words) if cl.geometry is not None else None
    guests = cl.guests if cl.guests is not None and np.asarray(cl.guests.images).size else None  # none: written as absent
    guests_off = _guests(b, s, i, cl, guests, n_words, idf, n_images, zstd) if guests is not None else None
    fbCluster.Start(b)
    fbCluster.AddImageStart(b, int(cl.image_start))
    fbCluster.AddImageCount(b, int(cl.image_count))
    fbCluster.AddTree(b, tree_off)
    fbCluster.AddIdfSection(b, sec["idf"])
    fbCluster.AddInverted(b, inv_off)
    fbCluster.AddNormsL1Section(b, sec["l1"])
    fbCluster.AddNormsL2Section(b, sec["l2"])
    fbCluster.AddScoreMean(b, float(cl.score_mean))
    fbCluster.AddScoreStd(b, float(cl.score_std))
    if geo_off is not None:
        fbCluster.AddGeometry(b, geo_off)
    if guests_off is not None:
        fbCluster.AddGuests(b, guests_off)
    return fbCluster.End(b)


def _inverted_table(b: flatbuffers.Builder, nnz: int, offsets: int, images: int, weights: int) -> int:
    """An InvertedFile table over already-added sections (a cluster's members, or its guests)."""
    fbInverted.Start(b)
    fbInverted.AddNnz(b, nnz)
    fbInverted.AddOffsetsSection(b, offsets)
    fbInverted.AddImagesSection(b, images)
    fbInverted.AddWeightsSection(b, weights)
    return fbInverted.End(b)


def _guests(b: flatbuffers.Builder, s: _Sections, i: int, cl: ClusterIndex, g: ClusterGuests, n_words: int, idf: np.ndarray,
            n_images: int, zstd: bool) -> int:
    """Sections and table of one cluster's guests (format 1.5, SPEC.md section 3.7), checked as the reader will."""
    raw = np.asarray(g.images)
    if raw.ndim != 1 or raw.dtype.kind not in "iu":
        raise InvalidContentError(f"cluster {i} guests: images must be a (g,) integer array, got {raw.dtype} {raw.shape}")
    problem = V.check_guest_images(raw, int(cl.image_start), int(cl.image_count), n_images)
    if problem:
        raise InvalidContentError(f"cluster {i} guests: {problem}")
    images = raw.astype(np.uint32)
    inv = g.inverted
    offsets = np.asarray(inv.offsets, dtype=np.int64)
    posted = np.asarray(inv.images, dtype=np.uint32)
    weights = np.asarray(inv.weights, dtype=np.float32)
    l1 = np.asarray(g.image_norms_l1, dtype=np.float32)
    l2 = np.asarray(g.image_norms_l2, dtype=np.float32)
    count = int(images.shape[0])
    problem = V.check_postings(n_words, idf, offsets, posted, weights, l1, l2, count)
    if problem:
        raise InvalidContentError(f"cluster {i} guests: {problem}")
    if (cl.geometry is None) != (g.geometry is None):
        raise InvalidContentError(f"cluster {i} guests: " + ("the cluster has a geometric record, so its guests need one"
                                                            if cl.geometry is not None else "a geometric record for the guests of a cluster without one"))
    p = f"cluster/{i}/guests."
    sec = {
        "images": s.add(p + "images", images, "<u4", compress=zstd),
        "offsets": s.add(p + "inverted.offsets", offsets, "<i8", compress=zstd),
        "posted": s.add(p + "inverted.images", posted, "<u4", compress=zstd),
        "weights": s.add(p + "inverted.weights", weights, "<f4", compress=zstd),
        "l1": s.add(p + "norms_l1", l1, "<f4"),
        "l2": s.add(p + "norms_l2", l2, "<f4"),
    }
    geo_off = _geometry(b, s, i, g.geometry, count, n_words, prefix=f"geometry/{i}/guests", what=f"cluster {i} guests") \
        if g.geometry is not None else None
    inv_off = _inverted_table(b, int(posted.shape[0]), sec["offsets"], sec["posted"], sec["weights"])
    fbGuests.Start(b)
    fbGuests.AddImagesSection(b, sec["images"])
    fbGuests.AddInverted(b, inv_off)
    fbGuests.AddNormsL1Section(b, sec["l1"])
    fbGuests.AddNormsL2Section(b, sec["l2"])
    if geo_off is not None:
        fbGuests.AddGeometry(b, geo_off)
    return fbGuests.End(b)


def _int32_vector(b: flatbuffers.Builder, values: list[int]) -> int:
    return b.CreateNumpyVector(np.asarray(values, dtype="<i4"))


def _geometry(b: flatbuffers.Builder, s: _Sections, i: int, g: ClusterGeometry, image_count: int, n_words: int, *,
              prefix: Optional[str] = None, what: Optional[str] = None) -> int:
    """Sections and table of one cluster's geometric record (SPEC.md section 3.2), or of its guests' (section 3.7:
    ``image_count`` guests, sections named under ``prefix``)."""
    what = what or f"cluster {i}"
    counts = np.asarray(g.counts)
    if counts.shape != (image_count,) or (counts.size and counts.min() < 0) or counts.dtype.kind not in "iu":
        raise InvalidContentError(f"{what}: geometry counts must be ({image_count},) non-negative integers")
    counts = counts.astype(np.uint32)
    points = np.asarray(g.points)
    words = np.asarray(g.words)
    if points.dtype != np.uint16:
        raise InvalidContentError(f"{what}: geometry points must be uint16, got {points.dtype}")
    problem = check_geometry(counts, points, words, n_words)
    if problem:
        raise InvalidContentError(f"{what}: {problem}")
    units, block = int(g.units_per_pixel), int(g.block_images)
    if not 1 <= units <= 1024 or not 1 <= block <= 1 << 20:
        raise InvalidContentError(f"{what}: geometry units_per_pixel {units} / block_images {block} out of range")
    wdtype = "<u2" if n_words <= 1 << 16 else "<u4"
    off = image_offsets(counts.astype(np.int64))
    p = prefix or f"geometry/{i}"
    count_sec = s.add(p + ".counts", counts, "<u4", compress=True)
    pts_secs, word_secs = [], []
    for blk, lo in enumerate(range(0, image_count, block)):
        hi = min(lo + block, image_count)
        a, z = int(off[lo]), int(off[hi])
        pts_secs.append(s.add(f"{p}/{blk}.points", points[a:z], "<u2", compress=True))
        word_secs.append(s.add(f"{p}/{blk}.words", encode_words(words[a:z], counts[lo:hi]), wdtype, compress=True))
    pv = _int32_vector(b, pts_secs)
    wv = _int32_vector(b, word_secs)
    fbGeometry.Start(b)
    fbGeometry.AddLayout(b, GEOMETRY_LAYOUT)
    fbGeometry.AddUnitsPerPixel(b, units)
    fbGeometry.AddNFeatures(b, int(off[-1]))
    fbGeometry.AddBlockImages(b, block)
    fbGeometry.AddCountsSection(b, count_sec)
    fbGeometry.AddPointsSections(b, pv)
    fbGeometry.AddWordsSections(b, wv)
    return fbGeometry.End(b)


def _verification(b: flatbuffers.Builder, v: VerificationModel) -> int:
    for name, feats, coef in (("fusion", v.fusion_features, v.fusion_coefficients),
                              ("confidence", v.confidence_features, v.confidence_coefficients)):
        if len(coef) not in (0, len(feats) + 1):
            raise InvalidContentError(f"verification: {len(coef)} {name} coefficients for {len(feats)} features (need intercept + one each)")
        if not all(np.isfinite(float(c)) for c in coef):
            raise InvalidContentError(f"verification: {name} coefficients must be finite")
    if v.geometric_model not in ("homography", "fundamental") or not (float(v.threshold_px) > 0) or int(v.top_n) < 0:
        raise InvalidContentError(f"verification: bad model {v.geometric_model!r} / threshold {v.threshold_px} / top_n {v.top_n}")

    def strings(items) -> int:
        offs = [_str(b, x) for x in items]
        b.StartVector(4, len(offs), 4)
        for o in reversed(offs):
            b.PrependUOffsetTRelative(o)
        return b.EndVector()

    gm = _str(b, v.geometric_model)
    ff = strings(v.fusion_features)
    fc = b.CreateNumpyVector(np.asarray([float(x) for x in v.fusion_coefficients], dtype="<f8"))
    cf = strings(v.confidence_features)
    cc = b.CreateNumpyVector(np.asarray([float(x) for x in v.confidence_coefficients], dtype="<f8"))
    rep = _str(b, v.report_json)
    fbVerification.Start(b)
    fbVerification.AddGeometricModel(b, gm)
    fbVerification.AddThresholdPx(b, float(v.threshold_px))
    fbVerification.AddTopN(b, int(v.top_n))
    fbVerification.AddFusionFeatures(b, ff)
    fbVerification.AddFusionCoefficients(b, fc)
    fbVerification.AddConfidenceFeatures(b, cf)
    fbVerification.AddConfidenceCoefficients(b, cc)
    fbVerification.AddReportJson(b, rep)
    return fbVerification.End(b)


def _images(b: flatbuffers.Builder, s: _Sections, c: BundleContent) -> int:
    n = len(c.images)
    flags = np.zeros(n, dtype=np.uint8)
    pos = np.zeros((n, 3), dtype=np.float32)
    heading = np.zeros(n, dtype=np.float32)
    cluster = np.zeros(n, dtype=np.int32)
    offsets = np.zeros(3 * n + 1, dtype=np.uint64)
    chunks: list[bytes] = []
    total = 0
    for i, im in enumerate(c.images):
        cluster[i] = im.cluster
        if im.position is not None:
            flags[i] |= 1
            pos[i] = [float(v) for v in im.position]
        if im.heading is not None:
            flags[i] |= 2
            heading[i] = float(im.heading)
        for j, text in enumerate((im.image_id, im.place, im.source)):
            data = str(text).encode("utf-8")
            chunks.append(data)
            total += len(data)
            offsets[3 * i + j + 1] = total
    sec = {
        "cluster": s.add("images.cluster", cluster, "<i4"),
        "flags": s.add("images.flags", flags, "|u1"),
        "position": s.add("images.position", pos, "<f4"),
        "heading": s.add("images.heading", heading, "<f4"),
        "offsets": s.add("images.string_offsets", offsets, "<u8"),
        "data": s.add_bytes("images.string_data", b"".join(chunks)),
    }
    fbImages.Start(b)
    fbImages.AddCount(b, n)
    fbImages.AddClusterSection(b, sec["cluster"])
    fbImages.AddFlagsSection(b, sec["flags"])
    fbImages.AddPositionSection(b, sec["position"])
    fbImages.AddHeadingSection(b, sec["heading"])
    fbImages.AddStringOffsetsSection(b, sec["offsets"])
    fbImages.AddStringDataSection(b, sec["data"])
    return fbImages.End(b)


def _string_table(strings) -> tuple[np.ndarray, bytes]:
    data = [str(t).encode("utf-8") for t in strings]
    offsets = np.zeros(len(data) + 1, dtype=np.uint64)
    offsets[1:] = np.cumsum([len(d) for d in data], dtype=np.uint64) if data else []
    return offsets, b"".join(data)


def check_hierarchy(h: Hierarchy, n_images: int) -> None:
    """Raise InvalidContentError when the hierarchy does not fit ``n_images`` images."""
    nl = h.n_levels
    if not 1 <= nl <= MAX_LEVELS:
        raise InvalidContentError(f"hierarchy: {nl} levels (1..{MAX_LEVELS} allowed)")
    if len(set(h.level_names)) != nl or any(not str(n) for n in h.level_names):
        raise InvalidContentError(f"hierarchy: level names must be distinct and non-empty, got {list(h.level_names)}")
    if len(h.values) != nl:
        raise InvalidContentError(f"hierarchy: {len(h.values)} value lists for {nl} levels")
    iv = np.asarray(h.image_values)
    if iv.shape != (n_images, nl):
        raise InvalidContentError(f"hierarchy: image_values shape {iv.shape}, expected ({n_images}, {nl})")
    for lv, vals in enumerate(h.values):
        if len(vals) > max(n_images, 1) or list(vals) != sorted(set(vals)):
            raise InvalidContentError(f"hierarchy level {h.level_names[lv]!r}: values must be distinct, sorted, at most one per image")
        if n_images and (iv[:, lv].min() < 0 or iv[:, lv].max() >= len(vals)):
            raise InvalidContentError(f"hierarchy level {h.level_names[lv]!r}: image value index outside 0..{len(vals) - 1}")
    long = [v for vals in (*h.values, h.walk_names) for v in vals if len(str(v).encode("utf-8")) > V.MAX_IMAGE_STRING_BYTES]
    if long:
        raise InvalidContentError(f"hierarchy: value or walk name {str(long[0])[:40]!r}... is over {V.MAX_IMAGE_STRING_BYTES} bytes")
    if np.asarray(h.image_flags).shape != (n_images,):
        raise InvalidContentError(f"hierarchy: image_flags shape {np.asarray(h.image_flags).shape}, expected ({n_images},)")
    rel = h.reliabilities()
    if len(rel) != nl or not all(0.0 <= float(r) <= 1.0 for r in rel):
        raise InvalidContentError(f"hierarchy: reliability must be {nl} values in [0, 1], got {list(rel)}")
    if not 0.0 < float(h.walk_evidence_exponent) <= 1.0:
        raise InvalidContentError(f"hierarchy: walk_evidence_exponent must be in (0, 1], got {h.walk_evidence_exponent}")
    if h.image_walk is not None:
        w = np.asarray(h.image_walk)
        if w.shape != (n_images, 2):
            raise InvalidContentError(f"hierarchy: image_walk shape {w.shape}, expected ({n_images}, 2)")
        if n_images and (w[:, 0].min() < -1 or w[:, 0].max() >= len(h.walk_names)):
            raise InvalidContentError(f"hierarchy: walk ids must be -1 or 0..{len(h.walk_names) - 1}")


def _hierarchy(b: flatbuffers.Builder, s: _Sections, h: Hierarchy, n_images: int) -> int:
    check_hierarchy(h, n_images)
    level_offs = []
    for lv, (name, vals) in enumerate(zip(h.level_names, h.values)):
        off, data = _string_table(vals)
        vo = s.add(f"hierarchy.level{lv}.value_offsets", off, "<u8")
        vd = s.add_bytes(f"hierarchy.level{lv}.value_data", data)
        nm = _str(b, name)
        fbLevel.Start(b)
        fbLevel.AddName(b, nm)
        fbLevel.AddValueOffsetsSection(b, vo)
        fbLevel.AddValueDataSection(b, vd)
        fbLevel.AddReliability(b, float(h.reliabilities()[lv]))
        level_offs.append(fbLevel.End(b))
    fbHierarchy.StartLevelsVector(b, len(level_offs))
    for off in reversed(level_offs):
        b.PrependUOffsetTRelative(off)
    levels_vec = b.EndVector()
    iv = s.add("hierarchy.image_values", np.asarray(h.image_values), "<u4")  # raw: used in place by filters
    fl = s.add("hierarchy.image_flags", np.asarray(h.image_flags), "|u1", compress=True)
    woff, wdata = _string_table(h.walk_names)
    wo = s.add("hierarchy.walk_offsets", woff, "<u8")
    wd = s.add_bytes("hierarchy.walk_data", wdata)
    walk = np.asarray(h.image_walk) if h.image_walk is not None else np.stack(
        [np.full(n_images, -1, np.int32), np.zeros(n_images, np.int32)], axis=1)
    iw = s.add("hierarchy.image_walk", walk, "<i4", compress=True)
    fbHierarchy.Start(b)
    fbHierarchy.AddLevels(b, levels_vec)
    fbHierarchy.AddImageValuesSection(b, iv)
    fbHierarchy.AddImageFlagsSection(b, fl)
    fbHierarchy.AddWalkOffsetsSection(b, wo)
    fbHierarchy.AddWalkDataSection(b, wd)
    fbHierarchy.AddImageWalkSection(b, iw)
    fbHierarchy.AddWalkEvidenceExponent(b, float(h.walk_evidence_exponent))
    return fbHierarchy.End(b)


def check_routing_content(r: Routing, n_images: int, n_clusters: int, descriptor_layout: str, descriptor_dim: int) -> dict[str, np.ndarray]:
    """The aggregate's arrays in their stored dtypes (empty without one); InvalidContentError when the routing
    does not fit the bundle or the reader would refuse it."""
    text = str(r.self_check_json)
    problem = V.check_routing(str(r.router), int(r.auto_images), int(r.auto_max_visit), len(text.encode("utf-8")), n_clusters)
    if problem:
        raise InvalidContentError(f"routing: {problem}")
    try:
        is_object = isinstance(json.loads(text), dict)
    except ValueError:
        is_object = False
    if not is_object:
        raise InvalidContentError("routing: self_check_json must be a JSON object")
    a = r.aggregate
    if a is None:
        return {}
    cb, proj = np.asarray(a.codebook), np.asarray(a.projection)
    if cb.ndim != 2 or proj.ndim != 2:
        raise InvalidContentError(f"routing.aggregate: codebook {cb.shape} / projection {proj.shape} must be 2-D")
    n_words, input_dim, dim = int(cb.shape[0]), int(cb.shape[1]), int(proj.shape[0])
    problem = V.check_aggregate(str(a.kind), n_words, input_dim, dim, V.aggregate_input_dim(descriptor_layout, descriptor_dim))
    if problem:
        raise InvalidContentError(f"routing.aggregate: {problem}")
    out = {}
    for name, (dt, shape) in V.aggregate_layout(n_words, input_dim, dim, n_images).items():
        arr = np.asarray(getattr(a, name))
        if arr.shape != shape:
            raise InvalidContentError(f"routing.aggregate.{name}: shape {arr.shape}, expected {shape}")
        with np.errstate(over="ignore"):
            arr = np.ascontiguousarray(arr, dtype=np.dtype(dt))  # float16 sections: a value over 65504 becomes inf, refused below
        problem = V.check_finite(name, arr)
        if problem:
            raise InvalidContentError(f"routing.aggregate.{name}: {problem} (as {np.dtype(dt).name})")
        out[name] = arr
    return out


def _routing(b: flatbuffers.Builder, s: _Sections, r: Routing, c: BundleContent) -> int:
    """Sections and table of the routing (SPEC.md section 3.5)."""
    lc = c.local_config
    arrays = check_routing_content(r, len(c.images), len(c.clusters), lc.descriptor_layout, int(lc.descriptor_dim))
    agg_off = None
    if arrays:
        sec = {name: s.add(f"routing.aggregate.{name}", arr, arr.dtype.str, compress=True) for name, arr in arrays.items()}
        kind = _str(b, r.aggregate.kind)
        fbAggregate.Start(b)
        fbAggregate.AddKind(b, kind)
        fbAggregate.AddNWords(b, int(arrays["codebook"].shape[0]))
        fbAggregate.AddInputDim(b, int(arrays["codebook"].shape[1]))
        fbAggregate.AddDim(b, int(arrays["projection"].shape[0]))
        fbAggregate.AddCodebookSection(b, sec["codebook"])
        fbAggregate.AddProjectionMeanSection(b, sec["projection_mean"])
        fbAggregate.AddProjectionSection(b, sec["projection"])
        fbAggregate.AddImageDescriptorsSection(b, sec["image_descriptors"])
        agg_off = fbAggregate.End(b)
    router, report = _str(b, r.router), _str(b, r.self_check_json)
    fbRouting.Start(b)
    fbRouting.AddRouter(b, router)
    if agg_off is not None:
        fbRouting.AddAggregate(b, agg_off)
    fbRouting.AddAutoImages(b, int(r.auto_images))
    fbRouting.AddAutoMaxVisit(b, int(r.auto_max_visit))
    fbRouting.AddSelfCheckJson(b, report)
    return fbRouting.End(b)


def build_metadata(content: BundleContent, zstd_level: int = 19) -> tuple[bytes, list[_PlannedSection]]:
    """The metadata flatbuffer and the planned data sections (in file order)."""
    c = content
    _check_content(c)
    s = _Sections(zstd_level)
    b = flatbuffers.Builder(4096)
    m, g, lc, d = c.model, c.global_config, c.local_config, c.decomposition

    # --- model
    if c.onnx_model is not None and len(c.onnx_model) > V.MAX_EMBEDDED_MODEL_BYTES:
        raise InvalidContentError(f"embedded ONNX model of {len(c.onnx_model)} bytes, over {V.MAX_EMBEDDED_MODEL_BYTES}")
    onnx_sec = s.add_bytes("model.onnx", bytes(c.onnx_model)) if c.onnx_model is not None else -1
    strs = [_str(b, x) for x in (m.architecture, m.weights, m.pooling, m.quantization, m.onnx_sha256, m.input_name, m.output_name)]
    mean_vec = b.CreateNumpyVector(np.asarray([float(v) for v in m.mean], dtype="<f8"))
    std_vec = b.CreateNumpyVector(np.asarray([float(v) for v in m.std], dtype="<f8"))
    fbModel.Start(b)
    fbModel.AddArchitecture(b, strs[0])
    fbModel.AddWeights(b, strs[1])
    fbModel.AddInputSize(b, int(m.input_size))
    fbModel.AddMean(b, mean_vec)
    fbModel.AddStd(b, std_vec)
    fbModel.AddPooling(b, strs[2])
    fbModel.AddOutputDim(b, int(m.output_dim))
    fbModel.AddQuantization(b, strs[3])
    fbModel.AddOnnxSha256(b, strs[4])
    fbModel.AddInputName(b, strs[5])
    fbModel.AddOutputName(b, strs[6])
    fbModel.AddGemP(b, float(m.gem_p))
    fbModel.AddOnnxSection(b, onnx_sec)
    model_off = fbModel.End(b)

    # --- global descriptor config
    wm = s.add("global.whitening_mean", _f32(g.whitening_mean, "whitening_mean"), "<f4") if g.whitening_mean is not None else -1
    wx = s.add("global.whitening_matrix", _f32(g.whitening_matrix, "whitening_matrix"), "<f4") if g.whitening_matrix is not None else -1
    gs = [_str(b, g.preset), _str(b, g.distance)]
    cnn_input = _str(b, g.cnn_input) if g.cnn_input != "frame" else None  # "frame": omitted, as before 1.6
    fbGlobal.Start(b)
    fbGlobal.AddPreset(b, gs[0])
    fbGlobal.AddDistance(b, gs[1])
    fbGlobal.AddL2Normalize(b, bool(g.l2_normalize))
    fbGlobal.AddDim(b, int(g.dim))
    fbGlobal.AddWhiteningMeanSection(b, wm)
    fbGlobal.AddWhiteningMatrixSection(b, wx)
    if cnn_input is not None:
        fbGlobal.AddCnnInput(b, cnn_input)
    global_off = fbGlobal.End(b)

    # --- local feature config
    kind = _str(b, lc.kind)
    layout = _str(b, lc.descriptor_layout)
    views = [float(v) for v in (lc.view_scales or ())]
    views_vec = b.CreateNumpyVector(np.asarray(views, dtype="<f8")) if views else None  # one view: nothing written
    fbLocal.Start(b)
    fbLocal.AddKind(b, kind)
    fbLocal.AddMaxFeatures(b, int(lc.max_features))
    fbLocal.AddMaxSide(b, int(lc.max_side))
    fbLocal.AddRootsift(b, bool(lc.rootsift))
    fbLocal.AddDescriptorDim(b, int(lc.descriptor_dim))
    fbLocal.AddDescriptorLayout(b, layout)
    if lc.kind == "orb":  # SIFT bundles keep the schema defaults (nothing written)
        fbLocal.AddOrbScaleFactor(b, float(lc.orb_scale_factor))
        fbLocal.AddOrbNLevels(b, int(lc.orb_n_levels))
        fbLocal.AddOrbFastThreshold(b, int(lc.orb_fast_threshold))
        fbLocal.AddOrbEdgeThreshold(b, int(lc.orb_edge_threshold))
        fbLocal.AddOrbPatchSize(b, int(lc.orb_patch_size))
    if views_vec is not None:
        fbLocal.AddViewScales(b, views_vec)
    local_off = fbLocal.End(b)

    # --- decomposition
    cent = s.add("decomposition.centroids", np.asarray(d.centroids, dtype=np.float32), "<f4")
    sizes = s.add("decomposition.cluster_sizes", np.asarray(d.cluster_sizes, dtype=np.int64), "<i8")
    ds = [_str(b, d.algorithm), _str(b, d.distance)]
    fbDecomposition.Start(b)
    fbDecomposition.AddAlgorithm(b, ds[0])
    fbDecomposition.AddK(b, int(d.k))
    fbDecomposition.AddDistance(b, ds[1])
    fbDecomposition.AddCentroidsSection(b, cent)
    fbDecomposition.AddClusterSizesSection(b, sizes)
    fbDecomposition.AddBalance(b, float(d.balance))
    fbDecomposition.AddDistortion(b, float(d.distortion))
    fbDecomposition.AddSeed(b, int(d.seed))
    dec_off = fbDecomposition.End(b)

    # --- clusters, images, descriptors
    cluster_offs = [_cluster(b, s, i, cl, zstd=True, layout=lc.descriptor_layout, n_images=len(c.images))
                    for i, cl in enumerate(c.clusters)]
    fbBundle.StartClustersVector(b, len(cluster_offs))
    for off in reversed(cluster_offs):
        b.PrependUOffsetTRelative(off)
    clusters_vec = b.EndVector()
    images_off = _images(b, s, c)
    desc = s.add("image_descriptors", np.asarray(c.image_descriptors), "<f2")
    hier_off = _hierarchy(b, s, c.hierarchy, len(c.images)) if c.hierarchy is not None else None
    routing_off = _routing(b, s, c.routing, c) if c.routing is not None else None

    producer = _str(b, c.producer)
    report = _str(b, c.build_report_json)
    verification = _verification(b, c.verification) if c.verification is not None else None
    fbBundle.Start(b)
    fbBundle.AddFormatMajor(b, L.FORMAT_VERSION[0])
    fbBundle.AddFormatMinor(b, L.FORMAT_VERSION[1])
    fbBundle.AddProducer(b, producer)
    fbBundle.AddCreatedUnix(b, int(c.created_unix))
    fbBundle.AddModel(b, model_off)
    fbBundle.AddGlobalConfig(b, global_off)
    fbBundle.AddLocalConfig(b, local_off)
    fbBundle.AddDecomposition(b, dec_off)
    fbBundle.AddClusters(b, clusters_vec)
    fbBundle.AddImages(b, images_off)
    fbBundle.AddImageDescriptorsSection(b, desc)
    fbBundle.AddBuildReportJson(b, report)
    if verification is not None:
        fbBundle.AddVerification(b, verification)
    if hier_off is not None:
        fbBundle.AddHierarchy(b, hier_off)
    if routing_off is not None:
        fbBundle.AddRouting(b, routing_off)
    root = fbBundle.End(b)
    b.Finish(root, file_identifier=L.FILE_IDENTIFIER)
    return bytes(b.Output()), s.items


def _pack_table(items: list[_PlannedSection], data_start: int) -> tuple[np.ndarray, int]:
    table = np.zeros(len(items), dtype=L.SECTION_DTYPE)
    pos = data_start
    for i, it in enumerate(items):
        pos = L.align(pos)
        e = table[i]
        e["name"] = it.name.encode("utf-8")
        e["offset"] = pos
        e["length"] = it.payload.nbytes
        e["uncompressed_length"] = it.uncompressed_length
        e["crc32"] = it.crc32
        e["codec"] = it.codec
        e["dtype"] = it.dtype_code
        e["ndim"] = len(it.shape)
        shape = list(it.shape) + [0] * (L.MAX_NDIM - len(it.shape))
        e["shape"] = shape
        pos += it.payload.nbytes
    return table, L.align(pos)


def write_bundle(path: PathLike, content: BundleContent, *, zstd_level: int = 19) -> None:
    """Write ``content`` to ``path`` atomically (:func:`vforest.format.atomic.atomic_output`).

    The output depends only on ``content`` and ``zstd_level``: the same content
    gives a byte-identical file.  Raises :class:`InvalidContentError` for
    inconsistent content and ``OSError`` for I/O failures (the temp file is
    removed; an existing file at ``path`` is left untouched).
    """
    path = Path(path)
    metadata, items = build_metadata(content, zstd_level)
    meta_off = L.HEADER_SIZE
    table_off = L.align(meta_off + len(metadata))
    table_len = len(items) * L.SECTION_ENTRY_SIZE
    data_start = L.align(table_off + table_len)
    table, file_size = _pack_table(items, data_start)
    table_bytes = table.tobytes()
    fields = [
        L.MAGIC, L.FILE_IDENTIFIER, L.FORMAT_VERSION[0], L.FORMAT_VERSION[1], L.HEADER_SIZE, 0, file_size,
        meta_off, len(metadata), table_off, table_len, len(items), L.SECTION_ENTRY_SIZE, b"", 0,
    ]
    head = L.HEADER_STRUCT.pack(*fields)[: L.HEADER_CRC_OFFSET]
    crc = zlib.crc32(table_bytes, zlib.crc32(metadata, zlib.crc32(head)))
    header = head + crc.to_bytes(4, "little")

    with atomic_output(path) as f:
        f.write(header)
        f.write(metadata)
        f.write(b"\0" * (table_off - meta_off - len(metadata)))
        f.write(table_bytes)
        pos = table_off + table_len
        for i, it in enumerate(items):
            off = int(table[i]["offset"])
            f.write(b"\0" * (off - pos))
            f.write(it.payload)
            pos = off + it.payload.nbytes
        f.write(b"\0" * (file_size - pos))
