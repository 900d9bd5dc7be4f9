"""Bundle writer/reader: round trip, determinism, atomicity, laziness, cache, threads, versions."""

from __future__ import annotations

import dataclasses

import os
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

from vforest.format import (
    FILE_IDENTIFIER,
    FORMAT_VERSION,
    BundleClosedError,
    InvalidContentError,
    UnsupportedVersionError,
    open_bundle,
    write_bundle,
)
from vforest.format import layout as L
from vforest.format.testing import make_synthetic_content


def reseal(data: bytearray) -> bytearray:
    """Recompute the header CRC after editing header, metadata or section table."""
    h = L.HEADER_STRUCT.unpack(bytes(data[: L.HEADER_SIZE]))
    mo, ml, to, tl = h[7], h[8], h[9], h[10]
    crc = zlib.crc32(bytes(data[to : to + tl]), zlib.crc32(bytes(data[mo : mo + ml]), zlib.crc32(bytes(data[:124]))))
    data[124:128] = crc.to_bytes(4, "little")
    return data


@pytest.fixture(scope="module")
def content():
    return make_synthetic_content(n_images=60, n_clusters=4, dim=32, seed=3)


@pytest.fixture()
def bundle_path(tmp_path, content) -> Path:
    p = tmp_path / "site.vfb"
    write_bundle(p, content)
    return p


def test_round_trip_every_field(bundle_path, content):
    with open_bundle(bundle_path) as b:
        assert b.header.version == FORMAT_VERSION
        assert b.header.file_identifier == FILE_IDENTIFIER
        assert b.header.file_size == bundle_path.stat().st_size
        assert b.producer == content.producer and b.created_unix == content.created_unix
        assert b.model == content.model and b.model.is_random_init
        assert b.local_config == content.local_config
        g, cg = b.global_config, content.global_config
        assert (g.preset, g.distance, g.l2_normalize, g.dim) == (cg.preset, cg.distance, cg.l2_normalize, cg.dim)
        np.testing.assert_array_equal(g.whitening_mean, cg.whitening_mean)
        np.testing.assert_array_equal(g.whitening_matrix, cg.whitening_matrix)
        d, cd = b.decomposition, content.decomposition
        assert (d.algorithm, d.k, d.distance, d.balance, d.distortion, d.seed) == (cd.algorithm, cd.k, cd.distance, cd.balance, cd.distortion, cd.seed)
        np.testing.assert_array_equal(d.centroids, cd.centroids)
        np.testing.assert_array_equal(d.cluster_sizes, cd.cluster_sizes)
        assert b.n_images == 60 and b.n_clusters == 4
        assert b.images() == content.images
        assert [b.image(i) for i in (0, 17, 59)] == [content.images[i] for i in (0, 17, 59)]
        assert any(r.position is None for r in b.images()) and any(r.heading is None for r in b.images())
        np.testing.assert_array_equal(b.image_descriptors, content.image_descriptors)
        assert b.image_descriptors.dtype == np.float16
        assert b.onnx_model_bytes() == content.onnx_model
        assert b.build_report_json == content.build_report_json
        for i, want in enumerate(content.clusters):
            got = b.cluster(i)
            info = b.cluster_info(i)
            assert (info.image_start, info.image_count, info.n_words) == (want.image_start, want.image_count, want.tree.n_words)
            assert (got.image_start, got.image_count, got.score_mean, got.score_std) == (want.image_start, want.image_count, want.score_mean, want.score_std)
            assert (got.tree.branching, got.tree.depth) == (want.tree.branching, want.tree.depth)
            for a, w in [
                (got.tree.centres, want.tree.centres), (got.tree.children, want.tree.children), (got.tree.node_word, want.tree.node_word),
                (got.idf, want.idf), (got.inverted.offsets, want.inverted.offsets), (got.inverted.images, want.inverted.images),
                (got.inverted.weights, want.inverted.weights), (got.image_norms_l1, want.image_norms_l1), (got.image_norms_l2, want.image_norms_l2),
            ]:
                assert a.dtype == np.asarray(w).dtype or a.dtype.str.lstrip("<|") == np.asarray(w).dtype.str.lstrip("<|=")
                np.testing.assert_array_equal(a, w)
        codecs = {s.name: s.codec for s in b.sections}
        assert codecs["cluster/0/inverted.images"] == "zstd" and codecs["image_descriptors"] == "raw"
        assert all(s.offset % 64 == 0 for s in b.sections)
        b.verify()


def test_no_onnx_no_whitening(tmp_path):
    c = make_synthetic_content(n_images=10, n_clusters=1, dim=8, onnx_model=None, whitening=False, random_init=False)
    write_bundle(tmp_path / "b.vfb", c)
    with open_bundle(tmp_path / "b.vfb") as b:
        assert b.onnx_model_bytes() is None and not b.model.is_random_init
        assert b.global_config.whitening_matrix is None and b.global_config.whitening_mean is None
        b.verify()


def test_deterministic_bytes(tmp_path, content):
    write_bundle(tmp_path / "a.vfb", content)
    write_bundle(tmp_path / "b.vfb", make_synthetic_content(n_images=60, n_clusters=4, dim=32, seed=3))
    assert (tmp_path / "a.vfb").read_bytes() == (tmp_path / "b.vfb").read_bytes()
    write_bundle(tmp_path / "c.vfb", make_synthetic_content(n_images=60, n_clusters=4, dim=32, seed=4))
    assert (tmp_path / "a.vfb").read_bytes() != (tmp_path / "c.vfb").read_bytes()


def test_views_are_read_only_and_zero_copy(bundle_path):
    with open_bundle(bundle_path) as b:
        desc = b.image_descriptors
        assert not desc.flags.writeable
        with pytest.raises(ValueError, match="assignment destination is read-only"):
            desc[0, 0] = 1
        assert not b.decomposition.centroids.flags.writeable
        cl = b.cluster(0)
        assert not cl.inverted.images.flags.writeable and not cl.tree.centres.flags.writeable
        assert not cl.idf.flags.writeable
        # raw sections are views into the memory map itself, at their section's offset (SPEC §5), not copies
        mapped = np.frombuffer(b._mm, dtype=np.uint8)
        start = mapped.__array_interface__["data"][0]
        sections = {s.name: s for s in b.sections}
        for name, view in (("image_descriptors", desc), ("decomposition.centroids", b.decomposition.centroids),
                           ("cluster/0/idf", cl.idf)):
            assert sections[name].codec == "raw", name
            assert np.shares_memory(view, mapped), name
            assert view.__array_interface__["data"][0] - start == sections[name].offset, name
            assert view.nbytes == sections[name].length, name
        del mapped


def test_open_is_lazy(bundle_path):
    with open_bundle(bundle_path) as b:
        assert b._verified == set() and b._cache.size == 0  # nothing touched at open
        b.cluster_info(2)
        assert b._cache.size == 0  # cluster_info decodes nothing
        b.cluster(2)
        assert b._cache.size > 0


def test_cache_is_byte_capped_and_thread_safe(bundle_path, content):
    cap = 8000
    with open_bundle(bundle_path, cache_bytes=cap) as b:
        errors: list[BaseException] = []

        def work(seed: int) -> None:
            rng = np.random.default_rng(seed)
            try:
                for _ in range(40):
                    i = int(rng.integers(0, 4))
                    cl = b.cluster(i)
                    np.testing.assert_array_equal(cl.inverted.images, content.clusters[i].inverted.images)
                    assert b._cache.size <= cap
            except BaseException as exc:  # noqa: BLE001
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(s,)) for s in range(8)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert not errors, errors[0]
        assert b._cache.size <= cap


def test_closed_bundle_raises(bundle_path):
    b = open_bundle(bundle_path)
    desc = b.image_descriptors
    b.close()
    with pytest.raises(BundleClosedError):
        b.cluster(0)
    assert desc.shape[0] == 60  # views handed out stay valid


def test_atomic_write_failure_leaves_nothing(tmp_path, content, monkeypatch):
    target = tmp_path / "x.vfb"
    target.write_bytes(b"previous")

    def boom(fd):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk on fire"):
        write_bundle(target, content)
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.vfb"]


def test_writer_rejects_bad_content(tmp_path, content):
    import copy

    c = copy.deepcopy(content)
    c.clusters[1].inverted.images = c.clusters[1].inverted.images + 1000
    with pytest.raises(InvalidContentError, match="cluster 1"):
        write_bundle(tmp_path / "bad.vfb", c)
    c = copy.deepcopy(content)
    c.images[3] = dataclasses.replace(c.images[3], cluster=99)
    with pytest.raises(InvalidContentError, match="image 3"):
        write_bundle(tmp_path / "bad.vfb", c)
    assert not list(tmp_path.iterdir())


def _set_version(path: Path, major: int, minor: int) -> None:
    data = bytearray(path.read_bytes())
    data[12:14] = major.to_bytes(2, "little")
    data[14:16] = minor.to_bytes(2, "little")
    path.write_bytes(reseal(data))


def test_newer_major_refused_naming_both_versions(bundle_path):
    _set_version(bundle_path, FORMAT_VERSION[0] + 1, 0)
    with pytest.raises(UnsupportedVersionError) as ei:
        open_bundle(bundle_path)
    msg = str(ei.value)
    assert f"{FORMAT_VERSION[0] + 1}.0" in msg and f"{FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}" in msg


def test_newer_minor_with_unknown_fields_is_read(tmp_path, content, monkeypatch):
    """A future minor appends fields at the end of tables: this reader ignores them."""
    from vforest.format.fb import Bundle as fbBundle
    from vforest.format.fb import Cluster as fbCluster

    import inspect
    import re

    def n_fields(mod) -> int:  # the table's field count in the generated code: the next slot is unknown
        start = getattr(mod, mod.__name__.rsplit(".", 1)[-1] + "Start")
        return int(re.search(r"StartObject\((\d+)\)", inspect.getsource(start)).group(1))

    nb, nc = n_fields(fbBundle), n_fields(fbCluster)
    orig_end, orig_cend = fbBundle.End, fbCluster.End
    monkeypatch.setattr(fbBundle, "Start", lambda b: b.StartObject(nb + 1))
    monkeypatch.setattr(fbBundle, "End", lambda b: (b.PrependInt64Slot(nb, 123456789, 0), orig_end(b))[1])
    monkeypatch.setattr(fbCluster, "Start", lambda b: b.StartObject(nc + 1))
    monkeypatch.setattr(fbCluster, "End", lambda b: (b.PrependFloat64Slot(nc, 2.5, 0.0), orig_cend(b))[1])
    p = tmp_path / "future.vfb"
    write_bundle(p, content)
    monkeypatch.undo()
    _set_version(p, FORMAT_VERSION[0], FORMAT_VERSION[1] + 3)
    with open_bundle(p) as b:
        assert b.header.version == (FORMAT_VERSION[0], FORMAT_VERSION[1] + 3)
        assert b.images() == content.images
        np.testing.assert_array_equal(b.cluster(3).inverted.offsets, content.clusters[3].inverted.offsets)
        b.verify()


def test_synthetic_content_is_valid_for_the_method():
    """The helper's trees and inverted files are usable by the runtime scoring code."""
    from vforest.sdk.vocabulary import bow_vector, quantize, score_cluster

    c = make_synthetic_content(n_images=20, n_clusters=2, dim=16, seed=1)
    for cl in c.clusters:
        assert cl.inverted.offsets[-1] == cl.inverted.images.size
        words = quantize(cl.tree, np.abs(np.random.default_rng(0).standard_normal((50, 128))).astype(np.float32))
        assert words.min() >= 0 and words.max() < cl.tree.n_words
        ids, w = bow_vector(words, cl.idf)
        local, scores = score_cluster(cl, ids, w)
        assert len(local) == len(scores) and (np.asarray(local) < cl.image_count).all()


def test_out_of_range_indices_are_index_errors(bundle_path):
    with open_bundle(bundle_path) as b:
        for call in (lambda: b.cluster(4), lambda: b.cluster_info(-1), lambda: b.image(60), lambda: b.image(-1)):
            with pytest.raises(IndexError):
                call()


def test_fifo_is_refused_without_blocking(tmp_path):
    from vforest.format import BundleIOError

    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs on this platform")
    os.mkfifo(tmp_path / "pipe")
    with pytest.raises(BundleIOError, match="not a regular file"):
        open_bundle(tmp_path / "pipe")


def test_older_minor_is_read(bundle_path, monkeypatch, content):
    """A reader of a later minor (here pretending to be 1.7) reads a 1.0 bundle."""
    monkeypatch.setattr(L, "FORMAT_VERSION", (FORMAT_VERSION[0], FORMAT_VERSION[1] + 7))
    with open_bundle(bundle_path) as b:
        assert b.header.version == FORMAT_VERSION
        assert b.images() == content.images


def test_rewrite_of_read_content_is_byte_identical(bundle_path, tmp_path):
    with open_bundle(bundle_path) as b:
        again = tmp_path / "again.vfb"
        write_bundle(again, b.to_content())
        head = b.content_header()
        assert head.clusters == [] and head.images == [] and head.model == b.model
    assert again.read_bytes() == bundle_path.read_bytes()


def test_cache_stats_and_decoded_bytes(bundle_path):
    with open_bundle(bundle_path) as b:
        info = b.cluster_info(0)
        zstd = [s for s in b.sections if s.name.startswith("cluster/0/") and s.codec == "zstd"]
        assert info.decoded_bytes == sum(s.uncompressed_length for s in zstd) > 0
        b.cluster(0)
        st = b.cache_stats()
        assert st["bytes"] == info.decoded_bytes and st["entries"] == len(zstd) and st["misses"] == len(zstd)
        b.cluster(0)
        assert b.cache_stats()["hits"] == len(zstd)


def test_vforest_console_script_inspect(bundle_path):
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("vforest")
    if not exe.exists():
        pytest.skip("vforest console script not installed")
    r = subprocess.run([str(exe), "inspect", str(bundle_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "checksums     all ok" in r.stdout
    r = subprocess.run([str(exe), "inspect", str(bundle_path.parent)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "directory" in r.stderr


def _rss_file_kb() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    raise RuntimeError("no RssFile")


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads RssFile from /proc (Linux)")
def test_decoded_and_copied_sections_do_not_stay_resident(tmp_path):
    # Compressed sections are decoded into the cache and the embedded model is returned as a copy: the
    # mapped bytes behind them are dropped from the resident set, so a long-running app that touched
    # every cluster does not carry the whole compressed bundle in its RSS. Content stays exact.
    rng = np.random.default_rng(0)
    model = rng.bytes(8 << 20)  # incompressible, raw section
    content = make_synthetic_content(n_images=400, n_clusters=4, dim=128, seed=1, branching=8, depth=4,
                                     words_per_image=400, onnx_model=model)
    p = tmp_path / "big.vfb"
    write_bundle(p, content, zstd_level=1)
    with open_bundle(p, cache_bytes=1) as b:
        zstd_kb = sum(s.length for s in b.sections if s.codec == "zstd") // 1024
        assert zstd_kb > 2000
        np.testing.assert_array_equal(np.zeros(2), np.zeros(2))  # lazy imports happen before the measurement
        before = _rss_file_kb()
        assert b.onnx_model_bytes() == model
        for _ in range(2):  # the second pass re-reads the dropped pages: same bytes
            for c in range(4):
                cl = b.cluster(c)
                np.testing.assert_array_equal(cl.tree.centres, content.clusters[c].tree.centres)
                np.testing.assert_array_equal(cl.inverted.weights, content.clusters[c].inverted.weights)
        grown = _rss_file_kb() - before
    # without the release this grows by the model (8 MiB) plus every compressed byte
    assert grown < 0.5 * (zstd_kb + len(model) // 1024), (grown, zstd_kb)
