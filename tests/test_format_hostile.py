"""Hostile bundles with valid checksums (issue 13, "What broke" 1 and 2).

Each bundle here is built by hand with every CRC recomputed (format.testing.BundleParts), so
the reader's size limits and semantic checks, not its checksums, must refuse it: at open when
the check is cheap, else at the cluster's first use, and always as a BundleError with one line.
Cases that could allocate gigabytes run in a child process under an address-space limit.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from vforest.format import BundleError, CorruptBundleError, open_bundle, write_bundle
from vforest.format import layout as L
from vforest.format.testing import BundleParts, make_queryable_content, make_synthetic_content, query_image, zstd_rle_frame

GiB = 1 << 30


@pytest.fixture(scope="module")
def seed_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("hostile") / "seed.vfb"
    write_bundle(p, make_synthetic_content(n_images=30, n_clusters=3, dim=16, seed=4, branching=4, depth=3, words_per_image=20), zstd_level=3)
    return p


@pytest.fixture(scope="module")
def queryable_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("hostile_q") / "seed.vfb"
    write_bundle(p, make_queryable_content(n_images=24, n_clusters=3, dim=16, seed=2), zstd_level=3)
    return p


def _parts(path: Path) -> BundleParts:
    return BundleParts.read(path)


def _save(bp: BundleParts, tmp_path: Path, name: str = "hostile.vfb") -> Path:
    p = tmp_path / name
    bp.write(p)
    return p


def _one_line(exc: BaseException) -> None:
    msg = str(exc)
    assert msg and "\n" not in msg, msg


def _child(code: str, *, limit_bytes: int, timeout: float = 120) -> dict:
    """Run ``code`` in a child under RLIMIT_AS; it must print one JSON line {"outcome": ..., ...}."""
    prelude = textwrap.dedent(
        f"""
        import json, resource, sys, traceback
        resource.setrlimit(resource.RLIMIT_AS, ({limit_bytes}, {limit_bytes}))
        from vforest.format import BundleError
        def peak_mb():  # VmHWM: ru_maxrss can carry the parent's peak over exec
            for line in open("/proc/self/status"):
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        def report(outcome, **kw):
            print(json.dumps(dict(outcome=outcome, peak_mb=peak_mb(), **kw)))
        try:
        """
    )
    body = textwrap.indent(textwrap.dedent(code), "    ")
    tail = textwrap.dedent(
        """
            report("accepted")
        except BundleError as exc:
            report("refused", type=type(exc).__name__, message=str(exc))
        except BaseException as exc:
            report("foreign", type=type(exc).__name__, message=str(exc)[:500], tb=traceback.format_exc()[-2000:])
        """
    )
    r = subprocess.run([sys.executable, "-c", prelude + body + tail], capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"child died (rc {r.returncode}): {r.stderr[-2000:]}"
    return json.loads(lines[-1])


# ------------------------------------------------------------------ 1. unbounded memory
def test_wide_tree_with_tiny_children_table_is_refused_at_open(seed_path, tmp_path):
    bp = _parts(seed_path)
    wide = 1 << 16
    ci = bp.get_field("clusters/0/tree/children_section")
    children = bp.array(ci)
    big = np.full((children.shape[0], wide), -1, np.int32)
    big[:, : children.shape[1]] = children
    bp.set_array(ci, big, codec="zstd")
    assert len(bp.payloads[ci]) < 64 << 10  # megabytes declared, kilobytes stored
    bp.set_field("clusters/0/tree/branching", wide)
    p = _save(bp, tmp_path)
    with pytest.raises(CorruptBundleError, match="branching") as ei:
        open_bundle(p)
    _one_line(ei.value)


def test_wide_tree_query_stays_bounded_in_a_child(queryable_path, tmp_path):
    bp = _parts(queryable_path)
    wide = 1 << 15
    for c in range(3):
        ci = bp.get_field(f"clusters/{c}/tree/children_section")
        children = bp.array(ci)
        big = np.full((children.shape[0], wide), -1, np.int32)
        big[:, : children.shape[1]] = children
        bp.set_array(ci, big, codec="zstd")
        bp.set_field(f"clusters/{c}/tree/branching", wide)
    p = _save(bp, tmp_path)
    out = _child(
        f"""
        from vforest.sdk import Index
        from vforest.format.testing import query_image
        with Index.open({str(p)!r}, threads=1) as idx:
            idx.query(query_image(1), visit=3)
        """,
        limit_bytes=3 * GiB,
    )
    assert out["outcome"] == "refused", out
    assert out["peak_mb"] < 512, out


def test_two_huge_sections_in_one_cluster_refused_before_decoding(seed_path, tmp_path):
    bp = _parts(seed_path)
    n = int(1.9 * GiB)
    for field, dtype, row in (("tree/centres_section", "<f2", 128), ("tree/children_section", "<i4", 4)):
        i = bp.get_field(f"clusters/0/{field}")
        rows = n // (np.dtype(dtype).itemsize * row)
        size = rows * row * np.dtype(dtype).itemsize
        bp.set_stored(i, zstd_rle_frame(size), codec=L.CODEC_ZSTD, uncompressed_length=size, dtype=dtype, shape=(rows, row))
    p = _save(bp, tmp_path)
    out = _child(
        f"""
        from vforest.format import open_bundle
        with open_bundle({str(p)!r}) as b:
            b.cluster(0)
        """,
        limit_bytes=3 * GiB,
    )
    assert out["outcome"] == "refused", out
    assert out["peak_mb"] < 300, out


def test_cluster_over_the_per_cluster_cap_refused_at_open(seed_path, tmp_path):
    """Counts and shapes all consistent, but the cluster would decode to more than the cap."""
    bp = _parts(seed_path)
    n_nodes = 4_000_001  # 4M nodes x 128-D float16 = 1 GiB of centres
    n_words = n_nodes // 2 + 1
    pre = "clusters/0/"
    for field, value in (("tree/n_nodes", n_nodes), ("tree/n_words", n_words)):
        bp.set_field(pre + field, value)
    b = bp.get_field(pre + "tree/branching")
    for field, dtype, shape in (("tree/centres_section", "<f2", (n_nodes, 128)), ("tree/children_section", "<i4", (n_nodes, b)),
                                ("tree/node_word_section", "<i4", (n_nodes,)), ("idf_section", "<f4", (n_words,)),
                                ("inverted/offsets_section", "<i8", (n_words + 1,))):
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        bp.set_stored(bp.get_field(pre + field), zstd_rle_frame(size), codec=L.CODEC_ZSTD, uncompressed_length=size, dtype=dtype, shape=shape)
    p = _save(bp, tmp_path)
    with pytest.raises(BundleError, match="cluster 0") as ei:
        open_bundle(p, max_cluster_bytes=256 << 20)
    _one_line(ei.value)


def test_broken_frame_declaring_hundreds_of_megabytes_costs_no_memory(seed_path, tmp_path):
    bp = _parts(seed_path)
    i = bp.index("model.onnx")
    n = 500 << 20  # under the 512 MiB model limit, so it reaches the decoder
    frame = zstd_rle_frame(n, body=b"\xff" * (n // L.ZSTD_MAX_RATIO + 16))  # passes the ratio bound, broken after the header
    bp.set_stored(i, frame, codec=L.CODEC_ZSTD, uncompressed_length=n, dtype="|u1", shape=(n,))
    p = _save(bp, tmp_path)
    out = _child(
        f"""
        from vforest.format import open_bundle
        with open_bundle({str(p)!r}) as b:
            b.onnx_model_bytes()
        """,
        limit_bytes=4 * GiB,
    )
    assert out["outcome"] == "refused", out
    assert out["peak_mb"] < 300, out


def test_valid_frame_of_hundreds_of_megabytes_with_the_wrong_model_hash_costs_no_memory(seed_path, tmp_path):
    bp = _parts(seed_path)
    i = bp.index("model.onnx")
    n = 500 << 20
    bp.set_stored(i, zstd_rle_frame(n), codec=L.CODEC_ZSTD, uncompressed_length=n, dtype="|u1", shape=(n,))
    p = _save(bp, tmp_path)
    out = _child(
        f"""
        from vforest.format import open_bundle
        with open_bundle({str(p)!r}) as b:
            b.onnx_model_bytes()
        """,
        limit_bytes=4 * GiB,
    )
    assert out["outcome"] == "refused" and "sha256" in out["message"], out
    assert out["peak_mb"] < 300, out


def test_embedded_model_over_the_limit_refused_at_open(seed_path, tmp_path):
    bp = _parts(seed_path)
    n = int(1.9 * GiB)
    bp.set_stored(bp.index("model.onnx"), zstd_rle_frame(n), codec=L.CODEC_ZSTD, uncompressed_length=n, dtype="|u1", shape=(n,))
    with pytest.raises(CorruptBundleError, match="model.onnx.*limit"):
        open_bundle(_save(bp, tmp_path))


def test_string_pool_larger_than_its_strings_can_be_refused_at_open(seed_path, tmp_path):
    bp = _parts(seed_path)
    i = bp.index("images.string_data")
    n = 1 << 30
    bp.set_stored(i, zstd_rle_frame(n, ord("a")), codec=L.CODEC_ZSTD, uncompressed_length=n, dtype="|u1", shape=(n,))
    with pytest.raises(CorruptBundleError, match="per string"):
        open_bundle(_save(bp, tmp_path))


# ------------------------------------------------------------------ 2. accepted but wrong
def test_overlapping_cluster_ranges_refused_at_open(seed_path, tmp_path):
    bp = _parts(seed_path)
    bp.set_field("clusters/1/image_start", bp.get_field("clusters/1/image_start") - 1)
    with pytest.raises(CorruptBundleError, match="partition") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_gap_between_cluster_ranges_refused_at_open(seed_path, tmp_path):
    bp = _parts(seed_path)
    bp.set_field("clusters/1/image_start", bp.get_field("clusters/1/image_start") + 1)
    with pytest.raises(CorruptBundleError, match="partition.*in no cluster"):
        open_bundle(_save(bp, tmp_path))


def test_images_cluster_column_disagreeing_with_ranges_refused(seed_path, tmp_path):
    bp = _parts(seed_path)
    i = bp.index("images.cluster")
    col = bp.array(i)
    col[0] = 2
    bp.set_array(i, col)
    with open_bundle(_save(bp, tmp_path)) as b, pytest.raises(CorruptBundleError, match="cluster"):
        b.image(0)


@pytest.mark.parametrize("section,shape_of", [("decomposition.centroids", lambda s: (s[0], 1)), ("image_descriptors", lambda s: (s[0], 1)),
                                              ("decomposition.centroids", lambda s: (s[0], s[1] + 1))])
def test_dimension_mismatch_refused_at_open(seed_path, tmp_path, section, shape_of):
    bp = _parts(seed_path)
    i = bp.index(section)
    a = bp.array(i)
    bp.set_array(i, np.ones(shape_of(a.shape), a.dtype))
    with pytest.raises(CorruptBundleError, match="dim") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_whitening_mean_of_wrong_length_refused(seed_path, tmp_path):
    bp = _parts(seed_path)
    i = bp.index("global.whitening_mean")
    bp.set_array(i, np.ones(1, np.float32))
    with pytest.raises(CorruptBundleError, match="whitening"):
        open_bundle(_save(bp, tmp_path))


@pytest.mark.parametrize("field,value", [("clusters/0/score_std", 0.0), ("clusters/0/score_std", float("nan")),
                                         ("clusters/1/score_mean", float("inf")), ("clusters/1/score_std", -1.0)])
def test_bad_calibration_refused_at_open(seed_path, tmp_path, field, value):
    bp = _parts(seed_path)
    bp.set_field(field, value)
    with pytest.raises(CorruptBundleError, match="score") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


@pytest.mark.parametrize("name,edit", [
    ("norms_l1", lambda a: np.zeros_like(a)),
    ("norms_l2", lambda a: a * 2),
    ("inverted.weights", lambda a: -a),
    ("idf", lambda a: np.where(np.arange(a.size) == 0, np.float32(np.nan), a)),
])
def test_inconsistent_statistics_refused_at_first_use(seed_path, tmp_path, name, edit):
    bp = _parts(seed_path)
    i = bp.index(f"cluster/0/{name}")
    bp.set_array(i, edit(bp.array(i)).astype(bp.array(i).dtype))
    with open_bundle(_save(bp, tmp_path)) as b:
        b.cluster(1)  # another cluster is unaffected
        with pytest.raises(CorruptBundleError, match="cluster 0") as ei:
            b.cluster(0)
    _one_line(ei.value)


@pytest.mark.parametrize("field,value,message", [
    ("local_config/kind", b"surf", r"local_config: local feature kind 'surf' is not supported \(known: sift, orb\)"),
    ("local_config/descriptor_dim", 64, "local_config: local feature kind 'sift' has 128-column descriptors, "
                                        "the config says descriptor_dim=64"),
    ("local_config/max_features", 0, r"local_config: max_features=0 outside 1\.\.1048576"),
    ("global_config/distance", b"l7", "global_config: distance 'l7' is not one of l1, l2"),
    ("decomposition/distance", b"xx", "decomposition: distance 'xx' is not one of l1, l2"),
])
def test_unknown_local_feature_kind_and_settings_refused_at_open(seed_path, tmp_path, field, value, message):
    bp = _parts(seed_path)
    bp.set_field(field, value)
    with pytest.raises(CorruptBundleError, match=message) as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_tree_deeper_than_declared_refused(seed_path, tmp_path):
    bp = _parts(seed_path)
    bp.set_field("clusters/0/tree/depth", 1)
    with pytest.raises(CorruptBundleError, match="depth"):
        open_bundle(_save(bp, tmp_path))  # more nodes than a depth-1 tree can have: refused from the counts


def test_tree_shape_checks():
    from vforest.format.validate import check_tree

    #      0
    #    1   2        node 1 -> 3, 4; node 3 -> 5, 6: height 3
    children = np.full((7, 4), -1, np.int32)
    children[0, :2], children[1, :2], children[3, :2] = (1, 2), (3, 4), (5, 6)
    node_word = np.array([-1, -1, 0, -1, 1, 2, 3], np.int32)
    centres = np.zeros((7, 128), np.float16)
    assert check_tree(4, 3, centres, children, node_word, 4) is None
    assert "depth 2" in check_tree(4, 2, centres, children, node_word, 4)
    two_parents = children.copy()
    two_parents[1, 1] = 5  # node 5 now also a child of 1; node 4 orphaned
    assert "parents" in check_tree(4, 3, centres, two_parents, node_word, 4)
    one_child = np.full((3, 4), -1, np.int32)
    one_child[0, 0], one_child[1, 0] = 1, 2  # a chain: 0 -> 1 -> 2
    assert "fewer than 2 children" in check_tree(4, 3, centres[:3], one_child, np.array([-1, -1, 0], np.int32), 1)
    dup_word = node_word.copy()
    dup_word[6] = 2
    assert "exactly once" in check_tree(4, 3, centres, children, dup_word, 4)
    leaf_with_kids = node_word.copy()
    leaf_with_kids[3] = 3
    leaf_with_kids[6] = -1
    assert check_tree(4, 3, centres, children, leaf_with_kids, 4) is not None


def test_index_refuses_zero_norms_at_query_not_a_changed_answer(queryable_path, tmp_path):
    from vforest.sdk import Index

    bp = _parts(queryable_path)
    for c in range(3):
        i = bp.index(f"cluster/{c}/norms_l1")
        bp.set_array(i, np.zeros_like(bp.array(i)))
    p = _save(bp, tmp_path)
    with Index.open(p, threads=1) as idx, pytest.raises(BundleError, match="norms"):
        idx.query(query_image(3), visit=3)


def test_index_refuses_unknown_kind_at_open(queryable_path, tmp_path):
    from vforest.sdk import Index

    bp = _parts(queryable_path)
    bp.set_field("local_config/kind", b"orb!")
    with pytest.raises(BundleError, match="kind"):
        Index.open(_save(bp, tmp_path), threads=1)


def test_codec_change_alone_is_accepted_and_answers_the_same(queryable_path, tmp_path):
    """The checks must not refuse a valid bundle: storing every section the other way round changes nothing."""
    from vforest.sdk import Index

    bp = _parts(queryable_path)
    for i in range(len(bp.payloads)):
        a = bp.array(i)
        if a.size:
            bp.set_array(i, a, codec="raw" if int(bp.entries[i]["codec"]) == L.CODEC_ZSTD else "zstd")
    p = _save(bp, tmp_path)
    with open_bundle(p) as b:
        b.verify()
    img = query_image(5)
    with Index.open(queryable_path, threads=1) as a, Index.open(p, threads=1) as b:
        ra, rb = a.query(img, visit=3), b.query(img, visit=3)
    assert [h.image_index for h in ra.hits] == [h.image_index for h in rb.hits]
