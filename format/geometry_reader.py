"""Reading the format 1.1 sections: per-cluster geometric records and the fitted verification model.

Kept apart from :mod:`vforest.format.reader` so the core reader stays small; these functions use the
reader's checked accessors (``_table``, ``_sec_index``, ``array``) and so inherit its bounds checks, CRC
checks and bomb-safe decoding.  Every count read here is bounded before anything is allocated from it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from .errors import CorruptBundleError
from .geometry import GEOMETRY_LAYOUT, check_geometry, decode_words, image_offsets
from .model import ClusterGeometry, VerificationModel

if TYPE_CHECKING:  # pragma: no cover
    from .reader import Bundle

#: At most this many names / coefficients in the verification model (real bundles hold about ten).
MAX_MODEL_TERMS = 256


class GeometryView:
    """Lazily decoded geometric record of one cluster's images, or of its guests (format 1.5, ``guests=True``:
    guest-local indices, the host's words): blocks are decoded on first use (LRU-cached by the bundle)."""

    def __init__(self, bundle: "Bundle", cluster: int, units_per_pixel: int, block_images: int, counts: np.ndarray,
                 points_sections: list[int], words_sections: list[int], n_words: int, *, guests: bool = False) -> None:
        self._b = bundle
        self.cluster = cluster
        self.guests = guests
        self._where = f"cluster {cluster} guests geometry" if guests else f"cluster {cluster} geometry"
        self.units_per_pixel = units_per_pixel
        self.block_images = block_images
        self.counts = counts
        self._off = image_offsets(counts.astype(np.int64))
        self._pts = points_sections
        self._wds = words_sections
        self._n_words = n_words

    @property
    def n_features(self) -> int:
        return int(self._off[-1])

    def _block(self, blk: int) -> tuple[np.ndarray, np.ndarray]:
        b = self._b
        key = -1 - self._wds[blk]  # decoded words live in the bundle's byte-capped cache, beside the raw sections
        where = f"{self._where} block {blk}"
        owner = b._memo.setdefault(f"geoblock{key}", where)  # one block per words section: the cache key is the section
        if owner != where:
            raise CorruptBundleError(f"{b.path}: {where}: words section {self._wds[blk]} is also the words of {owner}")
        cached = b._cache.get(key)
        if cached is not None:
            return b.array(self._pts[blk], f"{where} points", dtype="<u2", ndim=2), cached
        lo = blk * self.block_images
        hi = min(lo + self.block_images, self.counts.shape[0])
        counts = self.counts[lo:hi]
        n = int(self._off[hi] - self._off[lo])
        # shapes checked against the counts from the section table, before a byte is decoded
        b._declared(self._pts[blk], f"{where} points", "<u2", (n, 2))
        ws = b.section(b._sec_index(self._wds[blk], f"{where} words_section"))
        if ws.dtype not in ("<u2", "<u4") or tuple(ws.shape) != (n,):
            raise CorruptBundleError(f"{b.path}: {where}: words section {ws.dtype} {tuple(ws.shape)}, counts say ({n},) <u2 or <u4")
        pts = b.array(self._pts[blk], f"{where} points", dtype="<u2", ndim=2)
        raw = b.array(self._wds[blk], f"{where} words", ndim=1)
        if pts.shape != (n, 2) or raw.shape != (n,):
            raise CorruptBundleError(f"{b.path}: {where}: points {pts.shape} / words {raw.shape}, counts say {n} features")
        words = decode_words(raw, counts)
        problem = check_geometry(counts, pts, words, self._n_words)
        if problem:
            raise CorruptBundleError(f"{b.path}: {where}: {problem}")
        words = words.astype(np.int32)
        words.flags.writeable = False
        return pts, b._cache.put(key, words)

    def locate(self, local: int) -> tuple[int, int, int]:
        """(block, start, end): cluster-local (guest-local) image ``local``'s features are rows [start, end) of its block."""
        local = int(local)
        if not 0 <= local < self.counts.shape[0]:
            what = f"the guests of cluster {self.cluster}" if self.guests else f"cluster {self.cluster}"
            raise IndexError(f"image {local} outside {what} (0..{self.counts.shape[0] - 1})")
        blk = local // self.block_images
        base = int(self._off[blk * self.block_images])
        return blk, int(self._off[local]) - base, int(self._off[local + 1]) - base

    def block(self, blk: int) -> tuple[np.ndarray, np.ndarray]:
        """Block ``blk`` decoded and checked: (points (n, 2) float32 px, words (n,) int32)."""
        pts, words = self._block(int(blk))
        return pts.astype(np.float32) / np.float32(self.units_per_pixel), words

    def image(self, local: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (m, 2) float32 in pixels of the feature image, words (m,) int32) of cluster-local image ``local``."""
        blk, a, z = self.locate(local)
        pts, words = self._block(blk)
        return pts[a:z].astype(np.float32) / np.float32(self.units_per_pixel), words[a:z]

    def materialize(self) -> ClusterGeometry:
        """The whole record as a :class:`ClusterGeometry` (decodes every block)."""
        blocks = [self._block(k) for k in range(len(self._pts))]
        pts = np.concatenate([p for p, _ in blocks]) if blocks else np.zeros((0, 2), np.uint16)
        words = np.concatenate([w for _, w in blocks]) if blocks else np.zeros(0, np.int32)
        return ClusterGeometry(self.units_per_pixel, np.asarray(self.counts, np.uint32), np.asarray(pts, np.uint16),
                               words.astype(np.int32), self.block_images)


def _int32_refs(b: "Bundle", fbg: Any, name: str, n_expected: int, where: str) -> list[int]:
    length = int(getattr(fbg, f"{name}Length")())
    if length != n_expected:
        raise CorruptBundleError(f"{b.path}: {where}: {length} {name} entries, expected {n_expected} blocks")
    if length * 4 > len(b._meta):
        raise CorruptBundleError(f"{b.path}: {where}: {name} claims {length} entries, more than the metadata holds")
    get = getattr(fbg, name)
    return [b._sec_index(int(get(j)), f"{where} {name}[{j}]") for j in range(length)]


def read_cluster_geometry(b: "Bundle", i: int) -> Optional[GeometryView]:
    """Cluster ``i``'s geometric record, or None when the bundle has none (format 1.0)."""
    g = b._fb_cluster(i).Geometry()
    if g is None:
        return None
    info = b.cluster_info(i)
    return _geometry_view(b, g, i, info.image_count, info.n_words, guests=False)


def read_guest_geometry(b: "Bundle", i: int) -> Optional[GeometryView]:
    """The geometric record of cluster ``i``'s guests (format 1.5), or None when it has no guests or no record."""
    info = b.cluster_info(i)  # checks at open: guests have a record exactly when the cluster has one
    if not info.guest_count:
        return None
    guests = b._fb_cluster(i).Guests()
    g = guests.Geometry() if guests is not None else None
    if g is None:
        return None
    return _geometry_view(b, g, i, info.guest_count, info.n_words, guests=True)


def _geometry_view(b: "Bundle", g: Any, i: int, image_count: int, n_words: int, *, guests: bool) -> GeometryView:
    """A ClusterGeometry table over ``image_count`` images (a cluster's own, or its guests) in words of a tree of
    ``n_words`` words, every count and reference checked before a block is decoded."""
    where = f"cluster {i} guests geometry" if guests else f"cluster {i} geometry"
    layout = int(g.Layout())
    if layout != GEOMETRY_LAYOUT:
        raise CorruptBundleError(f"{b.path}: {where}: layout {layout} is not supported (reader knows {GEOMETRY_LAYOUT}); upgrade vforest")
    units, block = int(g.UnitsPerPixel()), int(g.BlockImages())
    if not 1 <= units <= 1024 or not 1 <= block <= 1 << 20:
        raise CorruptBundleError(f"{b.path}: {where}: units_per_pixel {units} / block_images {block} out of range")
    n_blocks = math.ceil(image_count / block)
    b._declared(g.CountsSection(), f"{where} counts", "<u4", (image_count,))  # before a byte is decoded
    counts = b.array(b._sec_index(g.CountsSection(), f"{where} counts_section"), f"{where} counts", dtype="<u4", ndim=1)
    if counts.shape != (image_count,):
        what = " guests" if guests else ""
        raise CorruptBundleError(f"{b.path}: {where}: counts for {counts.shape[0]} images, cluster has {image_count}{what}")
    total = int(counts.astype(np.int64).sum())
    if total != int(g.NFeatures()):
        raise CorruptBundleError(f"{b.path}: {where}: counts add up to {total} features, n_features says {int(g.NFeatures())}")
    pts = _int32_refs(b, g, "PointsSections", n_blocks, where)
    wds = _int32_refs(b, g, "WordsSections", n_blocks, where)
    return GeometryView(b, i, units, block, counts, pts, wds, n_words, guests=guests)


def _strings(b: "Bundle", obj: Any, name: str, where: str) -> tuple[str, ...]:
    n = int(getattr(obj, f"{name}Length")())
    if n > MAX_MODEL_TERMS:
        raise CorruptBundleError(f"{b.path}: {where}: {n} {name}, more than {MAX_MODEL_TERMS}")
    get = getattr(obj, name)
    return tuple(b._text(get(j), f"{where} {name}[{j}]") for j in range(n))


def _doubles(b: "Bundle", obj: Any, name: str, where: str) -> tuple[float, ...]:
    n = int(getattr(obj, f"{name}Length")())
    if n > MAX_MODEL_TERMS + 1:
        raise CorruptBundleError(f"{b.path}: {where}: {n} {name}, more than {MAX_MODEL_TERMS + 1}")
    get = getattr(obj, name)
    vals = tuple(float(get(j)) for j in range(n))
    if not all(math.isfinite(v) for v in vals):
        raise CorruptBundleError(f"{b.path}: {where}: {name} not finite")
    return vals


def read_verification(b: "Bundle") -> Optional[VerificationModel]:
    v = b._fb.Verification()
    if v is None:
        return None
    where = "metadata: verification"
    m = VerificationModel(
        geometric_model=b._text(v.GeometricModel(), f"{where} geometric_model"),
        threshold_px=float(v.ThresholdPx()),
        top_n=int(v.TopN()),
        fusion_features=_strings(b, v, "FusionFeatures", where),
        fusion_coefficients=_doubles(b, v, "FusionCoefficients", where),
        confidence_features=_strings(b, v, "ConfidenceFeatures", where),
        confidence_coefficients=_doubles(b, v, "ConfidenceCoefficients", where),
        report_json=b._text(v.ReportJson(), f"{where} report_json"),
    )
    if m.geometric_model not in ("homography", "fundamental") or not (0 < m.threshold_px < 1e4) or m.top_n > 10_000:
        raise CorruptBundleError(f"{b.path}: {where}: model {m.geometric_model!r} / threshold {m.threshold_px} / top_n {m.top_n} invalid")
    for feats, coef, name in ((m.fusion_features, m.fusion_coefficients, "fusion"),
                              (m.confidence_features, m.confidence_coefficients, "confidence")):
        if len(coef) not in (0, len(feats) + 1):
            raise CorruptBundleError(f"{b.path}: {where}: {len(coef)} {name} coefficients for {len(feats)} features")
    return m
