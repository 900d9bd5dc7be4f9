"""The logical content of a vforest bundle, independent of its bytes.

The builder fills a :class:`BundleContent` and hands it to
:func:`vforest.format.write_bundle`; the reader gives the same objects back
(`Bundle.content_header()`, `Bundle.cluster(i)`, ...), arrays as read-only views
into the memory map or lazily decompressed buffers.  This module is the contract
between ``builder/``, ``format/`` and ``sdk/``: pure dataclasses and numpy,
no I/O.

Conventions
-----------
* Images are numbered ``0..n-1`` in bundle order.  The builder orders images by
  cluster, so cluster ``c`` owns the contiguous range
  ``[image_start, image_start + image_count)``.
* Inverted files store cluster-*local* image indices; global = image_start + local.
* A vocabulary tree is stored as flat node arrays: node 0 is the root (its
  centre is unused, zeros); ``children[i, j]`` is the j-th child of node i or -1;
  ``node_word[i]`` is the word id of leaf i or -1 for internal nodes.  Leaves can
  sit above ``depth`` when a branch ran out of training descriptors.
* Global descriptors are float32 row vectors.  The ONNX model outputs the pooled
  descriptor; the SDK then applies the optional whitening
  ``(x - whitening_mean) @ whitening_matrix.T`` and L2-normalises when
  ``GlobalDescriptorConfig.l2_normalize`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class ModelDescriptor:
    """How to run the CNN that makes global descriptors."""

    architecture: str  # "vgg16" | "efficientnet-lite0"
    # "efficientnet-lite0:imagenet" | "imagenet:<first 16 hex of the sha256>" | "unverified:<first 16 hex>"
    # | "random-init:seed=<N>" (label it!)
    weights: str
    input_size: int  # square input side in pixels, e.g. 224
    mean: tuple[float, float, float]  # per-channel, RGB, on the 0..255 scale
    std: tuple[float, float, float]  # input = (rgb - mean) / std
    pooling: str  # "flatten" (paper: pool5 25,088-D) | "gem" | "mac"
    output_dim: int  # dimension of the ONNX output (before whitening)
    quantization: str  # "int8-qdq-per-channel" | "fp32"
    onnx_sha256: str  # hex sha256 of the ONNX file bytes
    input_name: str = "image"  # ONNX input: float32 NCHW, dynamic batch axis
    output_name: str = "descriptor"  # ONNX output: float32 (N, output_dim)
    gem_p: float = 3.0

    @property
    def is_random_init(self) -> bool:
        return self.weights.startswith("random-init")


@dataclass
class GlobalDescriptorConfig:
    """What the SDK does to the ONNX output before comparing descriptors."""

    preset: str  # "paper" (flatten, L1) | "compact" (GeM + PCA-whitening, L2)
    distance: str  # "l2" | "l1"
    l2_normalize: bool
    dim: int  # final descriptor dimension (after whitening)
    whitening_mean: Optional[np.ndarray] = None  # (output_dim,) float32
    whitening_matrix: Optional[np.ndarray] = None  # (dim, output_dim) float32
    # the image the network input is resized from (format 1.6, SPEC.md §3.8): "frame" (the decoded image, the
    # only choice before 1.6) | "feature_image" (the image the local features run on; JPEGs decoded reduced)
    cnn_input: str = "frame"


@dataclass
class LocalFeatureConfig:
    """Local-feature extraction settings; the SDK must extract exactly like the builder.

    ``kind`` "sift" (RootSIFT when ``rootsift``; float32 rows of ``descriptor_dim`` = 128) or
    "orb" (``descriptor_layout`` "bits-u8": rows of ``descriptor_dim`` = 32 bytes, 256 packed bits,
    OpenCV's byte order).  The ``orb_*`` fields are ORB's detector settings (ignored for SIFT).
    ``view_scales`` (format 1.4, SIFT only): the scale-space views SIFT runs on, relative to the image
    resized to ``max_side``; empty means that one view alone.
    """

    kind: str = "sift"
    max_features: int = 1000
    max_side: int = 640  # images are downscaled so the longer side is at most this
    rootsift: bool = True
    descriptor_dim: int = 128  # columns of a descriptor row: floats, or bytes of packed bits
    descriptor_layout: str = "float32"  # "float32" | "bits-u8"
    orb_scale_factor: float = 1.2
    orb_n_levels: int = 8
    orb_fast_threshold: int = 20
    orb_edge_threshold: int = 31
    orb_patch_size: int = 31
    view_scales: tuple[float, ...] = ()  # e.g. (1.0, 0.7071, 0.5); each view keeps at most max_features


@dataclass
class Decomposition:
    algorithm: str  # "kmeans" | "kmeans++" | "minibatch"
    k: int
    distance: str  # "l2" | "l1"  (distance used for routing queries to centroids)
    centroids: np.ndarray  # (k, dim) float32, in the final global-descriptor space
    cluster_sizes: np.ndarray  # (k,) int64
    balance: float  # n / (k * largest cluster)
    distortion: float  # sum of squared distances to the assigned centroid (k-means inertia)
    seed: int = 0


@dataclass
class VocabularyTree:
    branching: int
    depth: int
    centres: np.ndarray  # (n_nodes, descriptor_dim) float16; "binary": packed bits, uint8
    children: np.ndarray  # (n_nodes, branching) int32, -1 = no child
    node_word: np.ndarray  # (n_nodes,) int32, word id for leaves, -1 otherwise
    kind: str = "float"  # "float" (squared L2 descent) | "binary" (Hamming descent on packed bits)

    @property
    def n_words(self) -> int:
        return int((self.node_word >= 0).sum())


@dataclass
class InvertedFile:
    """CSR over words: postings of word w are [offsets[w], offsets[w+1])."""

    offsets: np.ndarray  # (n_words + 1,) int64
    images: np.ndarray  # (nnz,) uint32, cluster-local image index
    weights: np.ndarray  # (nnz,) float32, tf * idf of the word in that image (not normalised)


@dataclass
class ClusterGeometry:
    """Geometric record of one cluster's images (format >= 1.1; see :mod:`vforest.format.geometry`).

    Features of cluster-local image i are rows ``[off[i], off[i+1])`` with ``off`` the prefix sum of
    ``counts``; inside an image they are sorted by (word, y, x).
    """

    units_per_pixel: int  # positions are uint16 in 1/units_per_pixel px of the feature image
    counts: np.ndarray  # (image_count,) uint32
    points: np.ndarray  # (n_features, 2) uint16 x, y
    words: np.ndarray  # (n_features,) int32 leaf words of the cluster's tree
    block_images: int = 32  # images per stored block (a storage detail; any value reads the same)

    def image(self, local: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (m, 2) float32 in pixels, words (m,) int32) of cluster-local image ``local``."""
        counts = np.asarray(self.counts, np.int64)
        a = int(counts[:local].sum())
        b = a + int(counts[local])
        return np.asarray(self.points[a:b], np.float32) / float(self.units_per_pixel), np.asarray(self.words[a:b], np.int32)


@dataclass
class VerificationModel:
    """Verification, fusion and confidence parameters fitted at build time (format >= 1.1)."""

    geometric_model: str  # "homography" | "fundamental"
    threshold_px: float  # USAC inlier threshold in pixels of the feature image
    top_n: int  # candidates verified per query
    fusion_features: tuple[str, ...] = ()  # candidate features (logistic; coefficients[0] is the intercept)
    fusion_coefficients: tuple[float, ...] = ()
    confidence_features: tuple[str, ...] = ()  # answer features (logistic; coefficients[0] is the intercept)
    confidence_coefficients: tuple[float, ...] = ()
    report_json: str = "{}"  # provenance of the fit


@dataclass
class ClusterGuests:
    """Images of other clusters that one cluster also indexes (boundary redundancy, format 1.5, SPEC.md §3.7).

    Guest-local index j (0..g-1) is global image ``images[j]``; postings, norms and geometry are in the hosting
    cluster's words (its tree and idf), so a guest scores and verifies there exactly like a member."""

    images: np.ndarray  # (g,) uint32 global image indices, strictly increasing, none in the host's own range
    inverted: InvertedFile  # postings over guest-local indices 0..g-1
    image_norms_l1: np.ndarray  # (g,) float32 L1 norm of each guest's tf-idf vector (host idf)
    image_norms_l2: np.ndarray  # (g,) float32
    geometry: Optional[ClusterGeometry] = None  # the guests' records in the host's words (required when the cluster has one)

    @property
    def count(self) -> int:
        return int(np.asarray(self.images).shape[0])


@dataclass
class ClusterIndex:
    tree: VocabularyTree
    idf: np.ndarray  # (n_words,) float32, log(|cluster| / images containing the word)
    inverted: InvertedFile
    image_start: int
    image_count: int
    image_norms_l1: np.ndarray  # (image_count,) float32, L1 norm of each image's tf-idf vector
    image_norms_l2: np.ndarray  # (image_count,) float32
    # Unused by readers (SPEC.md); writers store the neutral 0 and 1.
    score_mean: float = 0.0
    score_std: float = 1.0
    geometry: Optional[ClusterGeometry] = None  # None: no geometric record (format 1.0 bundles)
    guests: Optional[ClusterGuests] = None  # format 1.5: other clusters' images also indexed here (None: none)


@dataclass(frozen=True)
class ImageRecord:  # frozen: a reader hands the same records to every caller
    image_id: str
    place: str
    source: str  # source file name, relative to the build's image folder
    cluster: int
    position: Optional[tuple[float, float, float]] = None
    heading: Optional[float] = None  # degrees


MAX_LEVELS = 16  # levels of a place hierarchy (site/deck/area uses 3)
FLAG_TRANSIT = 1  # Hierarchy.image_flags bit 0: the image shows a stairs/lift place (coarser levels may change there)


@dataclass
class Hierarchy:
    """Hierarchical places: each image's place has one value per level (coarse to fine).

    ``values[l]`` are the distinct values of level ``l``, sorted; ``image_values[i, l]`` indexes them.
    ``reliability[l]`` in [0, 1] calibrates the per-level vote of a query result: the probability of
    value v is ``reliability * vote(v) + (1 - reliability) * gallery_share(v)``, fitted at build time
    on held-out gallery frames.  Walks are the capture videos of the gallery: ``image_walk[i] =
    (walk id or -1, step)``; the walk model learns place transitions from them.
    ``walk_evidence_exponent`` in (0, 1] (format 1.3): the walk model raises each frame's evidence to this
    power, so the correlated frames of one walk are not counted as independent; fitted at build time on
    held-out gallery walks.
    """

    level_names: tuple[str, ...]
    values: tuple[tuple[str, ...], ...]
    image_values: np.ndarray  # (n_images, n_levels) uint32
    image_flags: np.ndarray  # (n_images,) uint8, FLAG_TRANSIT
    walk_names: tuple[str, ...] = ()
    image_walk: Optional[np.ndarray] = None  # (n_images, 2) int32; None = no walks (all -1)
    reliability: tuple[float, ...] = ()  # per level; () = 1.0 each
    walk_evidence_exponent: float = 1.0

    @property
    def n_levels(self) -> int:
        return len(self.level_names)

    def reliabilities(self) -> tuple[float, ...]:
        return tuple(self.reliability) if self.reliability else (1.0,) * self.n_levels


ROUTERS = ("centroids", "images")  # Routing.router: nearest centroid, or the clusters of the nearest images


@dataclass
class LocalAggregate:
    """A second global descriptor made from an image's local features (format >= 1.2): VLAD over a small
    codebook learned at build time, PCA-whitened and L2-normalised (Jegou et al. 2010).

    Input rows are the local descriptors as float32 (the ``bits-u8`` layout is unpacked to 0/1 bits first).
    """

    kind: str  # "vlad"
    codebook: np.ndarray  # (n_words, input_dim) float32
    projection_mean: np.ndarray  # (n_words * input_dim,) float32, subtracted before projecting
    projection: np.ndarray  # (dim, n_words * input_dim) float32, whitening folded in
    image_descriptors: np.ndarray  # (n_images, dim) float16, bundle order

    @property
    def dim(self) -> int:
        return int(self.projection.shape[0])


@dataclass
class Routing:
    """How a query chooses the clusters it visits (format >= 1.2; absent: nearest CNN centroid, a fixed visit).

    ``router`` "images" ranks database images by the evidence-weighted fusion of the CNN and (when
    present) the local-aggregate similarities and visits the clusters of the best-ranked images first.
    ``visit="auto"`` visits the clusters that hold any of the ``auto_images`` best-ranked images, in route
    order, at most ``auto_max_visit`` of them (both fitted at build time, SPEC.md).
    ``self_check_json``: the build's held-out self-check (reach@1, R@1, ...).
    """

    router: str = "images"
    aggregate: Optional[LocalAggregate] = None
    auto_images: int = 1
    auto_max_visit: int = 1
    self_check_json: str = "{}"


@dataclass
class BundleContent:
    producer: str  # e.g. "vforest-builder 0.1.0"
    created_unix: int  # seconds; builds take it from the inputs (or SOURCE_DATE_EPOCH) for byte-identical output
    model: ModelDescriptor
    global_config: GlobalDescriptorConfig
    local_config: LocalFeatureConfig
    decomposition: Decomposition
    clusters: list[ClusterIndex]
    images: list[ImageRecord]
    image_descriptors: np.ndarray  # (n_images, dim) float16, final global descriptors, bundle order
    onnx_model: Optional[bytes] = None  # embedded ONNX model (self-contained bundle)
    build_report_json: str = "{}"  # free-form provenance: parameters, skipped images, timings
    extra: dict = field(default_factory=dict)  # reserved; not serialised
    verification: Optional[VerificationModel] = None  # fitted at build time (format >= 1.1)
    hierarchy: Optional[Hierarchy] = None  # format 1.1: hierarchical places (levels, transit flags, walks)
    routing: Optional[Routing] = None  # format 1.2: router, local aggregate, auto visiting, self-check
