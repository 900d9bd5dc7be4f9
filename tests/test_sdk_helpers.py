"""Helpers for the sdk tests: a tiny real ONNX CNN and a real bundle content from real images.

(No tests here; the test_sdk_* files import these.)  Everything is real: OpenCV SIFT
(RootSIFT), the method's vocabulary-tree training and inverted files, onnxruntime.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from vforest.format.model import (
    BundleContent,
    Decomposition,
    GlobalDescriptorConfig,
    ImageRecord,
    LocalFeatureConfig,
    ModelDescriptor,
)
from vforest.sdk.features import SiftExtractor, load_image

INPUT_SIZE = 64


def tiny_onnx_model(seed: int = 0) -> bytes:
    """A small random-init conv net: (N,3,64,64) -> conv4x4/4 -> relu -> avgpool4 -> (N,128)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w = rng.standard_normal((8, 3, 4, 4)).astype(np.float32) * 0.2
    b = rng.standard_normal(8).astype(np.float32) * 0.1
    nodes = [
        helper.make_node("Conv", ["image", "W", "B"], ["c"], strides=[4, 4], kernel_shape=[4, 4]),
        helper.make_node("Relu", ["c"], ["r"]),
        helper.make_node("AveragePool", ["r"], ["p"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Flatten", ["p"], ["descriptor"], axis=1),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, INPUT_SIZE, INPUT_SIZE])],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", 128])],
        initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], producer_name="vforest-tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def model_descriptor(onnx_bytes: bytes) -> ModelDescriptor:
    return ModelDescriptor(
        architecture="tiny-test-cnn",
        weights="random-init:seed=0",
        input_size=INPUT_SIZE,
        mean=(123.7, 116.3, 103.5),
        std=(58.4, 57.1, 57.4),
        pooling="mac",
        output_dim=128,
        quantization="fp32",
        onnx_sha256=hashlib.sha256(onnx_bytes).hexdigest(),
    )


def describe(onnx_bytes: bytes, md: ModelDescriptor, bgrs: list[np.ndarray]) -> np.ndarray:
    import onnxruntime as ort

    from vforest.sdk.features import cnn_input

    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    x = np.concatenate([cnn_input(b, md) for b in bgrs])
    out = sess.run(["descriptor"], {"image": x})[0].astype(np.float32)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def synthetic_images(n: int = 24, seed: int = 0) -> list[np.ndarray]:
    """Textured images in n//4 groups of 4 (each group = one 'place', views shifted/rotated)."""
    rng = np.random.default_rng(seed)
    out = []
    for g in range(n // 4):
        base = (rng.random((300, 400)) * 255).astype(np.uint8)
        base = cv2.GaussianBlur(base, (0, 0), 3)
        for _ in range(20):
            c = tuple(int(v) for v in rng.integers(0, 255, 3))
            p1 = tuple(int(v) for v in rng.integers(0, 400, 2))
            cv2.circle(base, p1, int(rng.integers(5, 40)), c[0], -1)
        col = cv2.merge([base, np.roll(base, 7 * (g + 1), axis=1), np.roll(base, 5 * (g + 1), axis=0)])
        for v in range(4):
            m = cv2.getRotationMatrix2D((200, 150), 4.0 * v, 1.0 - 0.03 * v)
            m[0, 2] += 6 * v
            out.append(cv2.warpAffine(col, m, (400, 300), borderMode=cv2.BORDER_REFLECT))
    return out


def build_content(
    images: list[np.ndarray],
    ids: list[str],
    places: list[str],
    *,
    k: int = 3,
    branching: int = 6,
    depth: int = 3,
    embed_model: bool = True,
    seed: int = 0,
    local_config: LocalFeatureConfig | None = None,
) -> BundleContent:
    """A real BundleContent: k-means decomposition of the CNN descriptors + per-cluster trees."""
    from vforest.builder.vocabulary import build_cluster_index, kmeans, train_vocabulary_tree

    onnx_bytes = tiny_onnx_model()
    md = model_descriptor(onnx_bytes)
    gcfg = GlobalDescriptorConfig(preset="compact", distance="l2", l2_normalize=True, dim=128)
    lcfg = local_config or LocalFeatureConfig(max_features=400, max_side=400, rootsift=True)
    bgrs = [load_image(im) for im in images]
    g = describe(onnx_bytes, md, bgrs)
    sift = SiftExtractor(lcfg)
    local = [sift.extract(b).descriptors for b in bgrs]
    rng = np.random.default_rng(seed)
    centroids, labels = kmeans(g.astype(np.float32), k, rng)
    centroids = np.asarray(centroids, np.float32)
    labels = np.asarray(labels)
    k = centroids.shape[0]
    order = np.argsort(labels, kind="stable")
    clusters, records = [], []
    start = 0
    for c in range(k):
        members = [int(i) for i in order if labels[i] == c]
        descs = [local[i] for i in members]
        allx = np.concatenate([d for d in descs if len(d)])
        tree = train_vocabulary_tree(allx, branching, depth, seed=seed)
        clusters.append(build_cluster_index(tree, descs, start))
        for i in members:
            records.append(ImageRecord(image_id=ids[i], place=places[i], source=f"{ids[i]}.jpg", cluster=c,
                                       position=(float(i), 0.0, 0.0), heading=float(10 * i % 360)))
        start += len(members)
    sizes = np.bincount(labels, minlength=k).astype(np.int64)
    dec = Decomposition(algorithm="kmeans", k=k, distance="l2", centroids=centroids, cluster_sizes=sizes,
                        balance=float(len(images) / (k * sizes.max())),
                        distortion=float(((g - centroids[labels]) ** 2).sum()), seed=seed)
    return BundleContent(
        producer="vforest-tests",
        created_unix=0,
        model=md,
        global_config=gcfg,
        local_config=lcfg,
        decomposition=dec,
        clusters=clusters,
        images=records,
        image_descriptors=g[order].astype(np.float16),
        onnx_model=onnx_bytes if embed_model else None,
    )


def ukbench_paths(root: Path) -> list[Path]:
    return sorted(root.glob("ukbench*.jpg"))


# --------------------------------------------------------------------------- builder path
_MEMO: dict = {}


def dataset_images(workdir: Path, ukbench_root: Path | None):
    """(images_dir, csv_path, rows) where rows = [(file name, place)]: ukbench_subset, else synthetic."""
    import csv

    workdir = Path(workdir)
    if ukbench_root is not None and ukbench_paths(ukbench_root):
        images_dir = ukbench_root
        rows = [(p.name, f"object{int(p.stem[7:]) // 4:02d}") for p in ukbench_paths(ukbench_root)]
    else:
        images_dir = workdir / "synthetic"
        images_dir.mkdir(parents=True, exist_ok=True)
        rows = []
        for i, im in enumerate(synthetic_images(24)):
            name = f"syn{i:03d}.png"
            cv2.imwrite(str(images_dir / name), im)
            rows.append((name, f"place{i // 4:02d}"))
    csv_path = workdir / "places.csv"
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place", "x", "y", "z", "heading"])
        for i, (name, place) in enumerate(rows):
            w.writerow([name, place, float(i), 0.0, 1.5, float(15 * i % 360)])
    return images_dir, csv_path, rows


def builder_bundle(workdir: Path, ukbench_root: Path | None, model_path: Path, *, clusters: int = 3) -> tuple[Path, Path, list]:
    """A bundle from the builder's build_bundle (once per session): (bundle path, images dir, rows).

    ``model_path``: the session's random-init VGG16 export (conftest's ``vgg16_gem64``).  It routes by the
    nearest centroid (``router="centroids"``), the fixed-visit mechanics these tests check; the fitted
    "images" router and "auto" visiting are tests/test_routing_index.py's.  RootSIFT, not the default ORB: these
    tests also check the float trees' cache layouts; tests/test_builder_build.py builds the default kind."""
    key = ("bundle", clusters)
    if key not in _MEMO:
        from vforest.builder.build import BuildConfig, build_bundle

        workdir = Path(workdir)
        images_dir, csv_path, rows = dataset_images(workdir, ukbench_root)
        cfg = BuildConfig.preset("compact", clusters=clusters, branching=6, depth=3, max_features=400, max_side=400,
                                 zstd_level=3, embed_model=True, router="centroids", features="rootsift")
        out = workdir / f"site_k{clusters}.vfb"
        build_bundle(images_dir, out, metadata_csv=csv_path, model_path=Path(model_path), config=cfg,
                     progress=False)
        _MEMO[key] = (out, images_dir, rows)
    return _MEMO[key]
