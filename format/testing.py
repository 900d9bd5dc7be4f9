"""Synthetic, valid bundle content for tests (no builder, no images needed).

``make_synthetic_content`` returns a :class:`BundleContent` with realistic
shapes: k-means-like centroids, contiguous per-cluster image ranges, genuine
vocabulary trees (node 0 = root, some branches stop early), tf-idf inverted
files in CSR form consistent with the norms, and per-image metadata.
"""

from __future__ import annotations

import hashlib
import json
from typing import Optional

import numpy as np

from .model import (
    VerificationModel,
    BundleContent,
    ClusterIndex,
    Decomposition,
    GlobalDescriptorConfig,
    ImageRecord,
    InvertedFile,
    LocalFeatureConfig,
    ModelDescriptor,
    VocabularyTree,
)


def make_tree(rng: np.random.Generator, branching: int, depth: int, descriptor_dim: int = 128, prune: float = 0.15) -> VocabularyTree:
    """A vocabulary tree in breadth-first order; each non-root node stops early with probability ``prune``."""
    centres: list[np.ndarray] = [np.zeros(descriptor_dim, dtype=np.float32)]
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
        centres=np.asarray(centres, dtype=np.float16),
        children=np.asarray(children, dtype=np.int32),
        node_word=np.asarray(node_word, dtype=np.int32),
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
) -> BundleContent:
    """A valid, deterministic (given ``seed``) BundleContent.

    ``onnx_model`` is embedded verbatim (its sha256 goes into the model
    descriptor); it is not a runnable model unless you pass real ONNX bytes.
    """
    if n_clusters < 1 or n_images < n_clusters:
        raise ValueError("need n_clusters >= 1 and n_images >= n_clusters")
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
    clusters = [
        make_cluster(rng, make_tree(rng, branching, depth), int(bounds[c]), int(sizes[c]), words_per_image) for c in range(n_clusters)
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
    return BundleContent(
        producer="vforest-format synthetic 0.1.0",
        created_unix=1_700_000_000 + seed,
        model=model,
        global_config=gc,
        local_config=LocalFeatureConfig(),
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
    )
