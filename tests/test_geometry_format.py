"""Format 1.1 geometric records and verification model: round trip, laziness, old bundles, crafted files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import zstandard

from vforest.format import CorruptBundleError, InvalidContentError, open_bundle, write_bundle
from vforest.format import layout as L
from vforest.format.geometry import decode_words, encode_words, make_cluster_geometry, units_per_pixel_for
from vforest.format.testing import make_synthetic_content

from test_format_robustness import _index, _replace_payload, _sections, _write  # noqa: E402
from test_format_roundtrip import reseal  # noqa: E402


@pytest.fixture(scope="module")
def content():
    return make_synthetic_content(n_images=30, n_clusters=3, dim=16, seed=7)


@pytest.fixture()
def path(tmp_path, content):
    p = tmp_path / "g.vfb"
    write_bundle(p, content)
    return p


def test_geometry_round_trip_per_image(path, content):
    with open_bundle(path) as b:
        assert b.has_geometry
        for c, cl in enumerate(content.clusters):
            g = b.cluster_geometry(c)
            assert g.n_features == int(cl.geometry.counts.sum()) > 0
            for j in range(cl.image_count):
                p, w = g.image(j)
                pw, ww = cl.geometry.image(j)
                np.testing.assert_array_equal(p, pw)
                np.testing.assert_array_equal(w, ww)
                assert p.dtype == np.float32 and w.dtype == np.int32
        assert b.verification == content.verification
        b.verify()


def test_geometry_is_decoded_lazily_block_by_block(path, content):
    with open_bundle(path) as b:
        names = {s.index: s.name for s in b.sections}
        touched = lambda: {names[i] for i in b._verified if names[i].startswith("geometry/")}  # noqa: E731
        b.cluster(0)
        assert touched() == set()  # searching a cluster never reads its geometry
        g = b.cluster_geometry(0)
        g.image(0)
        assert touched() == {"geometry/0.counts", "geometry/0/0.points", "geometry/0/0.words"}
        assert g.block_images < content.clusters[0].image_count
        g.image(g.block_images)
        assert "geometry/0/1.points" in touched() and not any(n.startswith("geometry/1") for n in touched())


def test_positions_cost_at_most_a_sixteenth_of_a_pixel():
    from itertools import permutations

    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 640, size=(500, 2)).astype(np.float32)
    w = rng.integers(0, 1000, 500)
    g = make_cluster_geometry([kp], [w], units_per_pixel=units_per_pixel_for(640))
    pts, words = g.image(0)
    assert len(pts) == len(words) == 500
    assert sorted(words.tolist()) == sorted(w.tolist())  # the same words, each as often
    # match each stored (word, x, y) back to its own source keypoint: one to one, within its word, the pairing with
    # the smallest worst error (a word has a handful of features here, so every pairing is tried)
    err = np.empty((500, 2))
    used = np.zeros(500, dtype=bool)
    for word in np.unique(w):
        src, got = np.flatnonzero(w == word), np.flatnonzero(words == word)
        assert len(src) == len(got) <= 6
        best = min(permutations(src), key=lambda perm: np.abs(pts[got] - kp[list(perm)]).max())
        err[got] = np.abs(pts[got] - kp[list(best)])
        used[list(best)] = True
    assert used.all()
    assert err.max() <= 1 / 16 + 1e-4, err.max()  # |dx| and |dy| alike
    assert units_per_pixel_for(640) == 8 and units_per_pixel_for(16000) == 4 and units_per_pixel_for(65535) == 1


def test_word_delta_code_round_trips():
    rng = np.random.default_rng(1)
    counts = np.array([0, 5, 1, 0, 7, 3])
    words = np.concatenate([np.sort(rng.integers(0, 70000, n)) for n in counts])
    np.testing.assert_array_equal(decode_words(encode_words(words, counts), counts), words)


def _as_format_1_0(path):
    data = bytearray(path.read_bytes())
    data[14:16] = (0).to_bytes(2, "little")  # header version_minor
    return reseal(data)


def test_old_bundle_opens_without_verification(tmp_path):
    old = make_synthetic_content(n_images=12, n_clusters=2, dim=8, geometry=False)
    p = tmp_path / "old.vfb"
    write_bundle(p, old)
    p.write_bytes(bytes(_as_format_1_0(p)))
    with open_bundle(p) as b:
        assert b.header.version == (1, 0)
        assert not b.has_geometry
        assert b.cluster_geometry(0) is None and b.verification is None
        b.verify()
        assert b.to_content().clusters[0].geometry is None


def test_writer_refuses_inconsistent_geometry(tmp_path, content):
    c = make_synthetic_content(n_images=12, n_clusters=1, dim=8, seed=2)
    g = c.clusters[0].geometry
    bad_words = g.words.copy()
    bad_words[:] = c.clusters[0].tree.n_words  # out of the vocabulary
    for geo, msg in [
        (dataclasses.replace(g, words=bad_words), "words outside"),
        (dataclasses.replace(g, points=g.points.astype(np.int32)), "uint16"),
        (dataclasses.replace(g, counts=g.counts[:-1]), "counts"),
        (dataclasses.replace(g, words=g.words[::-1].copy()), "ascending|outside"),
    ]:
        c.clusters[0].geometry = geo
        with pytest.raises(InvalidContentError, match=msg):
            write_bundle(tmp_path / "bad.vfb", c)
    c.clusters[0].geometry = g
    c.verification = dataclasses.replace(c.verification, fusion_coefficients=(1.0,))
    with pytest.raises(InvalidContentError, match="coefficients"):
        write_bundle(tmp_path / "bad.vfb", c)


def test_crafted_geometry_with_valid_crc_is_corrupt(tmp_path, path):
    data = path.read_bytes()
    tab = _sections(data)
    name = "geometry/0/0.words"
    e = tab[_index(tab, name)]
    n = int(e["shape"][0])
    dtype = L.DTYPE_CODES[int(e["dtype"])]
    huge = np.full(n, np.iinfo(np.dtype(dtype)).max, dtype=dtype)  # deltas that run past the vocabulary
    raw = zstandard.ZstdCompressor(level=3).compress(huge.tobytes())
    p = _write(tmp_path, _replace_payload(data, name, raw, huge.nbytes, (n,)))
    with open_bundle(p) as b:
        with pytest.raises(CorruptBundleError, match="cluster 0 geometry block 0"):
            b.cluster_geometry(0).image(0)
        with pytest.raises(CorruptBundleError):
            b.verify()
    # points whose shape disagrees with the counts
    name = "geometry/1/0.points"
    pts = np.zeros((3, 2), "<u2")
    raw = zstandard.ZstdCompressor(level=3).compress(pts.tobytes())
    p = _write(tmp_path, _replace_payload(data, name, raw, pts.nbytes, (3, 2)))
    with open_bundle(p) as b:
        with pytest.raises(CorruptBundleError, match="geometry block 0 points: section .* has shape"):
            b.cluster_geometry(1).image(0)
