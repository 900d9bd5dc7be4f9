"""Format 1.5: ``Cluster.guests`` (boundary redundancy) written, read, bounded at open and checked at first use."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from vforest.format import BundleLimitError, CorruptBundleError, InvalidContentError, open_bundle, write_bundle
from vforest.format import layout as L
from vforest.format.fb import ClusterGuests as fbGuests
from vforest.format.geometry_reader import GeometryView
from vforest.format.testing import BundleParts, make_synthetic_content, zstd_rle_frame
from vforest.format.validate import guest_layout

N_IMAGES = 30


def _content(guests: int = 3, **kw):
    return make_synthetic_content(n_images=N_IMAGES, n_clusters=3, dim=16, seed=4, branching=4, depth=3, words_per_image=20,
                                  guests=guests, **kw)


def _one_line(exc: BaseException) -> None:
    msg = str(exc)
    assert msg and "\n" not in msg, msg


@pytest.fixture(scope="module")
def content():
    return _content()


@pytest.fixture(scope="module")
def guest_path(tmp_path_factory, content) -> Path:
    p = tmp_path_factory.mktemp("guests") / "guests.vfb"
    write_bundle(p, content, zstd_level=3)
    return p


@pytest.fixture(scope="module")
def plain_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("plain") / "plain.vfb"
    write_bundle(p, _content(guests=0), zstd_level=3)
    return p


def _save(bp: BundleParts, tmp_path: Path, name: str = "bad.vfb") -> Path:
    p = tmp_path / name
    bp.write(p)
    return p


def _section(bp: BundleParts, c: int, field: str) -> int:
    return int(bp.get_field(f"clusters/{c}/guests/{field}"))


# ------------------------------------------------------------------ round trip
def test_guests_round_trip(guest_path, content, tmp_path):
    with open_bundle(guest_path) as b:
        assert b.header.version == L.FORMAT_VERSION >= (1, 5)
        assert b.n_guests == sum(cl.guests.count for cl in content.clusters) > 0
        for i, want in enumerate(content.clusters):
            info = b.cluster_info(i)
            wg = want.guests
            assert info.guest_count == wg.count and info.guest_nnz == wg.inverted.images.size
            got = b.cluster(i)
            g = got.guests
            assert g is not None and g.geometry is None  # the geometry is read through guest_geometry
            for a, w in ((g.images, wg.images), (g.inverted.offsets, wg.inverted.offsets), (g.inverted.images, wg.inverted.images),
                         (g.inverted.weights, wg.inverted.weights), (g.image_norms_l1, wg.image_norms_l1),
                         (g.image_norms_l2, wg.image_norms_l2)):
                np.testing.assert_array_equal(a, w)
            assert g.images.dtype == np.uint32 and g.count == wg.count
            # members untouched
            np.testing.assert_array_equal(got.inverted.images, want.inverted.images)
            np.testing.assert_array_equal(got.image_norms_l2, want.image_norms_l2)
            view = b.guest_geometry(i)
            assert isinstance(view, GeometryView) and type(view) is type(b.cluster_geometry(i))
            geo = view.materialize()
            for a, w in ((geo.counts, wg.geometry.counts), (geo.points, wg.geometry.points), (geo.words, wg.geometry.words)):
                np.testing.assert_array_equal(a, w)
            assert (geo.units_per_pixel, geo.block_images) == (wg.geometry.units_per_pixel, wg.geometry.block_images)
            pts, words = view.image(wg.count - 1)
            wp, ww = wg.geometry.image(wg.count - 1)
            np.testing.assert_array_equal(pts, wp)
            np.testing.assert_array_equal(words, ww)
            with pytest.raises(IndexError, match="guests of cluster"):
                view.locate(wg.count)
        b.verify()
        again = tmp_path / "again.vfb"
        rewritten = b.to_content()
        assert all(cl.guests.geometry is not None for cl in rewritten.clusters)
        write_bundle(again, rewritten, zstd_level=3)
    assert again.read_bytes() == guest_path.read_bytes()


def test_section_names_follow_the_pattern(guest_path):
    with open_bundle(guest_path) as b:
        names = {s.name for s in b.sections}
    for want in ("cluster/1/guests.images", "cluster/1/guests.inverted.offsets", "cluster/1/guests.inverted.images",
                 "cluster/1/guests.inverted.weights", "cluster/1/guests.norms_l1", "cluster/1/guests.norms_l2",
                 "geometry/1/guests.counts", "geometry/1/guests/0.points", "geometry/1/guests/0.words"):
        assert want in names, want


def test_guest_bytes_count_toward_the_cluster(guest_path, plain_path):
    with open_bundle(guest_path) as b, open_bundle(plain_path) as plain:
        for i in range(b.n_clusters):
            info, base = b.cluster_info(i), plain.cluster_info(i)
            layout = guest_layout(info.n_words, info.guest_count, info.guest_nnz)
            refs = [b._cluster_fields(i)[name] for name in layout]
            secs = [b.section(r) for r in refs]
            assert info.cost_bytes == base.cost_bytes + sum(s.uncompressed_length for s in secs)
            assert info.decoded_bytes == base.decoded_bytes + sum(s.uncompressed_length for s in secs if s.codec == "zstd")
        limit = max(plain.cluster_info(i).cost_bytes for i in range(plain.n_clusters))
    open_bundle(plain_path, max_cluster_bytes=limit).close()
    with pytest.raises(BundleLimitError, match="per-cluster limit") as ei:
        open_bundle(guest_path, max_cluster_bytes=limit)
    _one_line(ei.value)


def test_a_bundle_without_guests(plain_path):
    with open_bundle(plain_path) as b:
        assert b.n_guests == 0
        for i in range(b.n_clusters):
            assert b.cluster_info(i).guest_count == 0 and b.cluster_info(i).guest_nnz == 0
            assert b.cluster(i).guests is None
            assert b.guest_geometry(i) is None
        assert all(cl.guests is None for cl in b.to_content().clusters)
    assert not any(f.path.startswith("clusters/") and "/guests" in f.path for f in BundleParts.read(plain_path).fields())


def test_guests_leave_the_members_as_a_1_4_reader_sees_them(guest_path, plain_path):
    """The members' sections and tables are the ones a bundle without guests has: an older reader, which ignores
    Cluster.guests, reads exactly the cluster it read before (less reach, never a wrong decode)."""
    with open_bundle(guest_path) as b, open_bundle(plain_path) as plain:
        for i in range(b.n_clusters):
            got, want = b.cluster(i), plain.cluster(i)
            for a, w in ((got.tree.centres, want.tree.centres), (got.idf, want.idf), (got.inverted.offsets, want.inverted.offsets),
                         (got.inverted.images, want.inverted.images), (got.inverted.weights, want.inverted.weights),
                         (got.image_norms_l1, want.image_norms_l1)):
                np.testing.assert_array_equal(a, w)
            np.testing.assert_array_equal(b.cluster_geometry(i).materialize().words, plain.cluster_geometry(i).materialize().words)


def test_guests_without_geometry_when_the_cluster_has_none(tmp_path):
    c = _content(geometry=False)
    assert all(cl.geometry is None and cl.guests.geometry is None for cl in c.clusters)
    p = tmp_path / "nogeo.vfb"
    write_bundle(p, c, zstd_level=3)
    with open_bundle(p) as b:
        assert b.n_guests > 0 and b.guest_geometry(0) is None and b.cluster_geometry(0) is None
        b.verify()


def test_inspect_shows_the_guests(guest_path, plain_path, capsys):
    from vforest.format.inspect import main

    assert main([str(guest_path)]) == 0
    out = capsys.readouterr().out
    with open_bundle(guest_path) as b:
        total, counts = b.n_guests, [b.cluster_info(i).guest_count for i in range(b.n_clusters)]
    assert f"clusters 3   guests {total} (" in out
    header = next(line for line in out.splitlines() if line.strip().startswith("cluster ") and "guests" in line)
    col = header.split().index("guests")
    rows = [line.split() for line in out.splitlines()[out.splitlines().index(header) + 1:][:3]]
    assert [int(r[col]) for r in rows] == counts
    assert main([str(guest_path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_guests"] == total and [c["guest_count"] for c in info["clusters"]] == counts
    assert main([str(plain_path)]) == 0
    out = capsys.readouterr().out
    assert "clusters 3\n" in out and "guests " not in out.split("clusters 3", 1)[1].splitlines()[0]


# ------------------------------------------------------------------ writer
def _with(content, c: int, **changes):
    out = copy.deepcopy(content)
    for k, v in changes.items():
        setattr(out.clusters[c].guests, k, v)
    return out


@pytest.mark.parametrize("make,message", [
    (lambda cl: dict(images=np.array([*cl.guests.images[:-1], cl.image_start], np.int64)), "lies inside the cluster's own range"),
    (lambda cl: dict(images=cl.guests.images[::-1].copy()), "not strictly increasing"),
    (lambda cl: dict(images=np.array([*cl.guests.images[:-1], N_IMAGES], np.int64)), f"outside 0..{N_IMAGES - 1}"),
    (lambda cl: dict(images=np.arange(N_IMAGES, dtype=np.int64)), "guests, but only"),
    (lambda cl: dict(image_norms_l2=cl.guests.image_norms_l2 * 2), "norms_l2"),
    (lambda cl: dict(image_norms_l1=cl.guests.image_norms_l1[:-1]), "image norms: shapes"),
    (lambda cl: dict(geometry=None), "its guests need one"),
])
def test_writer_refuses_what_the_reader_would(content, tmp_path, make, message):
    bad = _with(content, 1, **make(content.clusters[1]))
    with pytest.raises(InvalidContentError, match=message) as ei:
        write_bundle(tmp_path / "x.vfb", bad)
    _one_line(ei.value)
    assert "cluster 1 guests" in str(ei.value)
    assert not list(tmp_path.iterdir())


def test_writer_refuses_a_posting_outside_the_guests(content, tmp_path):
    bad = copy.deepcopy(content)
    inv = bad.clusters[0].guests.inverted
    inv.images = inv.images.copy()
    inv.images[int(np.argmax(inv.images))] = bad.clusters[0].guests.count
    with pytest.raises(InvalidContentError, match="inverted images: local image index 3 >= image_count 3"):
        write_bundle(tmp_path / "x.vfb", bad)


def test_writer_refuses_guest_geometry_in_a_cluster_without_one(content, tmp_path):
    bad = copy.deepcopy(content)
    bad.clusters[2].geometry = None
    with pytest.raises(InvalidContentError, match="cluster 2 guests: a geometric record for the guests of a cluster without one"):
        write_bundle(tmp_path / "x.vfb", bad)


def test_empty_guests_are_written_as_absent(content, tmp_path):
    c = copy.deepcopy(content)
    for cl in c.clusters:
        g = cl.guests
        g.images = np.zeros(0, np.uint32)
        g.inverted.offsets = np.zeros_like(g.inverted.offsets)
        g.inverted.images, g.inverted.weights = np.zeros(0, np.uint32), np.zeros(0, np.float32)
        g.image_norms_l1 = g.image_norms_l2 = np.zeros(0, np.float32)
        g.geometry = None
    p = tmp_path / "empty.vfb"
    write_bundle(p, c, zstd_level=3)
    with open_bundle(p) as b:
        assert b.n_guests == 0 and b.cluster(0).guests is None


# ------------------------------------------------------------------ crafted bundles: refused at open
def test_more_guests_than_images_outside_the_cluster_refused_at_open(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    with open_bundle(guest_path) as b:
        room = N_IMAGES - b.cluster_info(1).image_count
    bp.set_array(_section(bp, 1, "images_section"), np.arange(room + 1, dtype=np.uint32))
    with pytest.raises(CorruptBundleError, match=rf"cluster 1 guests: {room + 1} guests, expected 1..{room}") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_a_guest_count_of_zero_refused_at_open(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    bp.set_array(_section(bp, 0, "images_section"), np.zeros(0, np.uint32))
    with pytest.raises(CorruptBundleError, match=r"cluster 0 guests: 0 guests, expected 1\.\.") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_a_huge_declared_guest_count_refused_before_decoding(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    n = 1 << 40
    bp.set_stored(_section(bp, 2, "images_section"), zstd_rle_frame(0, body=b"\0" * 64), codec=L.CODEC_ZSTD,
                  uncompressed_length=4 * n, dtype="<u4", shape=(n,))
    with pytest.raises(CorruptBundleError, match=f"cluster 2 guests: {n} guests") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


@pytest.mark.parametrize("field,make,message", [
    ("norms_l1_section", lambda a: a[:-1], r"cluster 0 guests\.norms_l1: section \d+ .* has shape \(2,\), expected \(3,\)"),
    ("inverted/images_section", lambda a: np.concatenate([a, a[:1]]), r"cluster 0 guests\.inverted\.images: .* expected"),
    ("images_section", lambda a: a.astype(np.int64), r"cluster 0 guests images: section \d+ .* has dtype <i8, expected <u4"),
])
def test_a_guest_section_whose_shape_disagrees_is_refused_at_open(guest_path, tmp_path, field, make, message):
    bp = BundleParts.read(guest_path)
    i = _section(bp, 0, field)
    bp.set_array(i, make(bp.array(i)))
    with pytest.raises(CorruptBundleError, match=message) as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_more_postings_than_guests_times_words_refused_at_open(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    with open_bundle(guest_path) as b:
        info = b.cluster_info(0)
    nnz = info.guest_count * info.n_words + 1
    bp.set_field("clusters/0/guests/inverted/nnz", nnz)
    with pytest.raises(CorruptBundleError, match=f"cluster 0 guests: {nnz} postings for {info.guest_count} guests") as ei:
        open_bundle(_save(bp, tmp_path))
    _one_line(ei.value)


def test_guests_without_geometry_in_a_cluster_with_one_refused_at_open(content, tmp_path, monkeypatch):
    monkeypatch.setattr(fbGuests, "AddGeometry", lambda b, off: None)  # a writer that forgets the guests' record
    p = tmp_path / "nogeo.vfb"
    write_bundle(p, content, zstd_level=3)
    monkeypatch.undo()
    with pytest.raises(CorruptBundleError, match="cluster 0: the cluster has a geometric record but its guests have none") as ei:
        open_bundle(p)
    _one_line(ei.value)


# ------------------------------------------------------------------ crafted bundles: refused at first use
def _edit_images(bp: BundleParts, c: int, fn) -> None:
    i = _section(bp, c, "images_section")
    bp.set_array(i, fn(bp.array(i)))


@pytest.mark.parametrize("edit,message", [
    (lambda a, cl: np.array([*a[:-1], cl[0]], np.uint32), "guest image 21 lies inside the cluster's own range"),
    (lambda a, cl: a[::-1].copy(), "guest images not strictly increasing"),
    (lambda a, cl: np.array([*a[:-1], N_IMAGES], np.uint32), f"guest image {N_IMAGES} outside 0..{N_IMAGES - 1}"),
    (lambda a, cl: np.array([*a[:-1], a[-2]], np.uint32), "guest images not strictly increasing"),
])
def test_bad_guest_images_refused_at_first_use(guest_path, tmp_path, edit, message):
    bp = BundleParts.read(guest_path)
    with open_bundle(guest_path) as b:
        rng = (b.cluster_info(1).image_start, b.cluster_info(1).image_count)
    _edit_images(bp, 1, lambda a: edit(a, rng))
    with open_bundle(_save(bp, tmp_path)) as b:  # shapes agree: open accepts
        b.cluster(0)
        with pytest.raises(CorruptBundleError, match="cluster 1 guests: " + message) as ei:
            b.cluster(1)
        _one_line(ei.value)
        with pytest.raises(CorruptBundleError, match=message):
            b.verify()


def test_a_posting_outside_the_guests_refused_at_first_use(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    i = _section(bp, 2, "inverted/images_section")
    a = bp.array(i)
    a[int(np.argmax(a))] = 3
    bp.set_array(i, a)
    with open_bundle(_save(bp, tmp_path)) as b:
        with pytest.raises(CorruptBundleError, match="cluster 2 guests: inverted images: local image index 3 >= image_count 3") as ei:
            b.cluster(2)
        _one_line(ei.value)


@pytest.mark.parametrize("field,value,message", [
    ("inverted/weights_section", np.nan, "inverted weights: contains NaN"),
    ("inverted/weights_section", -0.5, "inverted weights and image norms must be non-negative"),
    ("norms_l1_section", np.inf, "norms_l1: contains NaN"),
    ("norms_l2_section", -1.0, "inverted weights and image norms must be non-negative"),
    ("norms_l2_section", 123.0, r"norms_l2\[0\] = 123"),
])
def test_bad_guest_weights_and_norms_refused_at_first_use(guest_path, tmp_path, field, value, message):
    bp = BundleParts.read(guest_path)
    i = _section(bp, 0, field)
    a = bp.array(i)
    a[0] = value
    bp.set_array(i, a)
    with open_bundle(_save(bp, tmp_path)) as b:
        with pytest.raises(CorruptBundleError, match="cluster 0 guests: " + message) as ei:
            b.cluster(0)
        _one_line(ei.value)


def test_unrising_guest_offsets_refused_at_first_use(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    i = _section(bp, 0, "inverted/offsets_section")
    a = bp.array(i)
    a[-1] += 1
    bp.set_array(i, a)
    with open_bundle(_save(bp, tmp_path)) as b:
        with pytest.raises(CorruptBundleError, match="cluster 0 guests: inverted offsets: must rise from 0 to nnz"):
            b.cluster(0)


def test_a_guest_geometry_word_outside_the_host_tree_refused_when_its_block_is_used(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    i = bp.index("geometry/0/guests/0.words")
    a = bp.array(i)
    a[0] = 60000
    bp.set_array(i, a)
    with open_bundle(_save(bp, tmp_path)) as b:
        b.cluster(0)  # searching never reads the geometry
        view = b.guest_geometry(0)
        with pytest.raises(CorruptBundleError, match="cluster 0 guests geometry block 0: geometry words outside") as ei:
            view.block(0)
        _one_line(ei.value)
        with pytest.raises(CorruptBundleError, match="guests geometry block 0"):
            b.verify()


def test_a_guest_geometry_counts_shape_refused_before_decoding(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    i = bp.index("geometry/1/guests.counts")
    bp.set_array(i, np.concatenate([bp.array(i), np.zeros(1, np.uint32)]))
    with open_bundle(_save(bp, tmp_path)) as b:
        with pytest.raises(CorruptBundleError, match=r"cluster 1 guests geometry counts: .* has shape \(4,\), expected \(3,\)"):
            b.guest_geometry(1)


def test_a_words_section_shared_with_a_member_block_refused(guest_path, tmp_path):
    bp = BundleParts.read(guest_path)
    member = bp.index("geometry/0/0.words")
    words = bp.get_field("clusters/0/guests/geometry/words_sections")
    bp.set_field("clusters/0/guests/geometry/words_sections", [member] + list(words[1:]))
    with open_bundle(_save(bp, tmp_path)) as b:
        b.cluster_geometry(0).block(0)
        with pytest.raises(CorruptBundleError, match="cluster 0 guests geometry block 0: .* is also the words of cluster 0 geometry block 0"):
            b.guest_geometry(0).block(0)
