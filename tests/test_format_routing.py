"""Format 1.2's routing table: round trip, older bundles, open-time and first-use checks, inspect."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from vforest.format import CorruptBundleError, InvalidContentError, open_bundle, write_bundle
from vforest.format import layout as L
from vforest.format import validate as V
from vforest.format.inspect import main
from vforest.format.testing import BundleParts, make_routing, make_synthetic_content

N_IMAGES, N_CLUSTERS = 20, 3


@pytest.fixture(scope="module")
def content():
    return make_synthetic_content(n_images=N_IMAGES, n_clusters=N_CLUSTERS, dim=16, seed=4, routing=True)


@pytest.fixture(scope="module")
def path(tmp_path_factory, content):
    p = tmp_path_factory.mktemp("routing") / "r.vfb"
    write_bundle(p, content)
    return p


def _crafted(path, tmp_path, edit) -> str:
    bp = BundleParts.read(path)
    edit(bp)
    out = tmp_path / "crafted.vfb"
    bp.write(out)
    return str(out)


def test_round_trip(path, content):
    want = content.routing
    with open_bundle(path) as b:
        assert b.header.version == L.FORMAT_VERSION and L.FORMAT_VERSION >= (1, 2)
        r = b.routing
        assert (r.router, r.auto_images, r.auto_max_visit) == (want.router, want.auto_images, want.auto_max_visit)
        assert json.loads(r.self_check_json) == json.loads(want.self_check_json)
        a, wa = r.aggregate, want.aggregate
        assert a.kind == "vlad" and a.dim == wa.dim
        np.testing.assert_array_equal(a.codebook, wa.codebook)
        np.testing.assert_array_equal(a.projection_mean, wa.projection_mean)
        np.testing.assert_array_equal(a.image_descriptors, wa.image_descriptors)
        assert a.codebook.dtype == a.projection_mean.dtype == a.projection.dtype == np.float32
        assert a.image_descriptors.dtype == np.float16
        np.testing.assert_allclose(a.projection, wa.projection, rtol=2 ** -10, atol=2 ** -24)  # float16 storage
        assert not np.array_equal(a.projection, wa.projection)  # it really is stored at half precision
        assert not a.projection.flags.writeable and not a.codebook.flags.writeable
        b.verify()
        assert b.content_header().routing is r


def test_projection_section_is_float16_zstd(path, content):
    with open_bundle(path) as b:
        sec = {s.name: s for s in b.sections}
    p = sec["routing.aggregate.projection"]
    wa = content.routing.aggregate
    assert p.dtype == "<f2" and p.shape == wa.projection.shape and p.uncompressed_length == wa.projection.size * 2
    assert all(sec[f"routing.aggregate.{n}"].codec == "zstd" for n in ("codebook", "projection_mean", "projection", "image_descriptors"))


def test_routing_is_decoded_on_first_use_only(path):
    with open_bundle(path) as b:
        assert b.cache_stats()["entries"] == 0
        b.routing  # noqa: B018
        assert b.cache_stats()["entries"] >= 4


def test_rewrite_is_byte_identical(path, tmp_path):
    with open_bundle(path) as b:
        c = b.to_content()
    write_bundle(tmp_path / "again.vfb", c)
    assert (tmp_path / "again.vfb").read_bytes() == path.read_bytes()


def test_routing_without_aggregate(tmp_path):
    c = make_synthetic_content(n_images=12, n_clusters=2, dim=8, seed=2)
    c.routing = dataclasses.replace(make_routing(12, 2), aggregate=None, router="centroids")
    write_bundle(tmp_path / "n.vfb", c)
    with open_bundle(tmp_path / "n.vfb") as b:
        assert b.routing.aggregate is None and b.routing.router == "centroids"
        assert not any(s.name.startswith("routing") for s in b.sections)


@pytest.mark.parametrize("version", [(1, 0), (1, 1)])
def test_older_bundles_open_without_routing(tmp_path, monkeypatch, version):
    monkeypatch.setattr(L, "FORMAT_VERSION", version)
    c = make_synthetic_content(n_images=12, n_clusters=2, dim=8, seed=3)
    write_bundle(tmp_path / "old.vfb", c)
    monkeypatch.undo()
    with open_bundle(tmp_path / "old.vfb") as b:
        assert b.header.version == version
        assert b.routing is None
        b.verify()


def test_a_bundle_without_routing_has_the_current_version_and_reads_none(tmp_path):
    write_bundle(tmp_path / "plain.vfb", make_synthetic_content(n_images=12, n_clusters=2, dim=8, seed=3))
    with open_bundle(tmp_path / "plain.vfb") as b:
        assert b.header.version == L.FORMAT_VERSION and b.routing is None


# ------------------------------------------------------------------ open-time checks of crafted bundles
def _set_descriptor_rows(bp: BundleParts, rows: int) -> None:
    i = bp.index("routing.aggregate.image_descriptors")
    bp.set_array(i, bp.array(i)[:rows])


@pytest.mark.parametrize("edit, match", [
    (lambda bp: bp.set_field("routing/router", b"foobar"), r"router 'foobar' is not one of centroids, images"),
    (lambda bp: bp.set_field("routing/auto_max_visit", N_CLUSTERS + 1), rf"auto_max_visit {N_CLUSTERS + 1} outside 1..{N_CLUSTERS}"),
    (lambda bp: bp.set_field("routing/auto_max_visit", 0), r"auto_max_visit 0 outside"),
    (lambda bp: bp.set_field("routing/auto_images", 0), r"auto_images 0 outside 1\.\.1048576"),
    (lambda bp: bp.set_field("routing/auto_images", 1 << 21), r"auto_images 2097152 outside"),
    (lambda bp: bp.set_field("routing/aggregate/kind", b"vlax"), r"aggregate kind 'vlax'"),
    (lambda bp: bp.set_field("routing/aggregate/n_words", 5000), r"n_words 5000 outside 1..4096"),
    (lambda bp: (bp.set_field("routing/aggregate/n_words", 4096), bp.set_field("routing/aggregate/input_dim", 1024)),
     r"n_words x input_dim = 4194304, over 1048576"),
    (lambda bp: bp.set_field("routing/aggregate/input_dim", 64), r"input_dim 64 != 128, the local descriptors' width"),
    (lambda bp: bp.set_field("routing/aggregate/dim", 4097), r"dim 4097 outside 1..4096"),
    (lambda bp: _set_descriptor_rows(bp, N_IMAGES - 1), rf"image_descriptors: .* has shape \({N_IMAGES - 1}, 16\), expected \({N_IMAGES}, 16\)"),
    (lambda bp: bp.set_field("routing/aggregate/dim", 15), r"routing.aggregate.projection: .* expected \(15, 1024\)"),
    (lambda bp: bp.set_field("routing/aggregate/projection_section", -1), r"projection_section: section index -1"),
    (lambda bp: bp.set_field("routing/aggregate/codebook_section", bp.index("routing.aggregate.projection_mean")),
     r"routing.aggregate.codebook: .*expected"),
])
def test_open_refuses_crafted_routing(path, tmp_path, edit, match):
    bad = _crafted(path, tmp_path, edit)
    with pytest.raises(CorruptBundleError, match=match) as ei:
        open_bundle(bad)
    assert "\n" not in str(ei.value)


def test_self_check_json_bounded_and_an_object(content, tmp_path):
    r = content.routing
    with pytest.raises(InvalidContentError, match="self_check_json of 65537 bytes"):
        write_bundle(tmp_path / "x.vfb", dataclasses.replace(content, routing=dataclasses.replace(r, self_check_json="x" * 65537)))
    with pytest.raises(InvalidContentError, match="JSON object"):
        write_bundle(tmp_path / "x.vfb", dataclasses.replace(content, routing=dataclasses.replace(r, self_check_json="[1, 2]")))


def test_self_check_not_json_is_refused_at_first_use(path, tmp_path):
    bad = _crafted(path, tmp_path, lambda bp: bp.set_field("routing/self_check_json", b"}" + bp.get_field("routing/self_check_json")[1:]))
    with open_bundle(bad) as b:
        with pytest.raises(CorruptBundleError, match="self_check_json: not a JSON object"):
            b.routing  # noqa: B018


@pytest.mark.parametrize("name", ["codebook", "projection_mean", "projection", "image_descriptors"])
def test_non_finite_values_refused_at_first_use(path, tmp_path, name):
    def edit(bp):
        i = bp.index(f"routing.aggregate.{name}")
        a = bp.array(i)
        a.reshape(-1)[3] = np.inf if name == "projection" else np.nan
        bp.set_array(i, a)

    with open_bundle(_crafted(path, tmp_path, edit)) as b:  # open checks metadata and shapes only
        with pytest.raises(CorruptBundleError, match=f"routing.aggregate.{name}: {name}: contains NaN or infinity"):
            b.routing  # noqa: B018
        with pytest.raises(CorruptBundleError):
            b.verify()


def test_check_aggregate_bounds_projection_size():
    assert V.check_aggregate("vlad", 64, 128, 4096, 128) == "aggregate projection of 4096 x 8192 elements, over 16777216"
    assert V.check_aggregate("vlad", 64, 256, 1024, 256) is None  # ORB-width codebook
    assert V.aggregate_input_dim("bits-u8", 32) == 256 and V.aggregate_input_dim("float32", 128) == 128


# ------------------------------------------------------------------ writer refusals
@pytest.mark.parametrize("change, match", [
    (dict(router="foo"), r"routing: router 'foo'"),
    (dict(auto_max_visit=N_CLUSTERS + 1), r"auto_max_visit 4 outside 1..3"),
    (dict(auto_images=0), r"auto_images 0 outside"),
])
def test_writer_refuses_bad_routing(content, tmp_path, change, match):
    c = dataclasses.replace(content, routing=dataclasses.replace(content.routing, **change))
    with pytest.raises(InvalidContentError, match=match):
        write_bundle(tmp_path / "w.vfb", c)
    assert not (tmp_path / "w.vfb").exists()


@pytest.mark.parametrize("name, value, match", [
    ("image_descriptors", lambda a: a.image_descriptors[:-1], r"image_descriptors: shape \(19, 16\), expected \(20, 16\)"),
    ("projection_mean", lambda a: a.projection_mean[:-1], r"projection_mean: shape \(1023,\), expected \(1024,\)"),
    ("projection", lambda a: a.projection[:, :-1], r"projection: shape \(16, 1023\), expected \(16, 1024\)"),
    ("projection", lambda a: a.projection * 1e6, r"projection: projection: contains NaN or infinity \(as float16\)"),
    ("codebook", lambda a: a.codebook[:, :64], r"input_dim 64 != 128"),
    ("kind", lambda a: "bow", r"aggregate kind 'bow'"),
])
def test_writer_refuses_inconsistent_aggregate(content, tmp_path, name, value, match):
    a = content.routing.aggregate
    bad = dataclasses.replace(a, **{name: value(a)})
    c = dataclasses.replace(content, routing=dataclasses.replace(content.routing, aggregate=bad))
    with pytest.raises(InvalidContentError, match=match):
        write_bundle(tmp_path / "w.vfb", c)


def test_make_routing_is_deterministic():
    a, b = make_routing(10, 2, seed=5), make_routing(10, 2, seed=5)
    np.testing.assert_array_equal(a.aggregate.projection, b.aggregate.projection)
    assert not np.array_equal(a.aggregate.codebook, make_routing(10, 2, seed=6).aggregate.codebook)


# ------------------------------------------------------------------ inspect
def test_inspect_shows_routing(path, capsys):
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("routing "))
    assert "router=images" in line and "vlad 8 words x 128 -> dim 16" in line
    assert "auto_images=3 auto_max_visit=2" in line and "reach_at_1=0.9 r_at_1=0.85 queries=40" in line
    assert "routing.aggregate.projection" in out
    assert main([str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["routing"] == {"router": "images", "aggregate": {"kind": "vlad", "n_words": 8, "input_dim": 128, "dim": 16},
                               "auto_images": 3, "auto_max_visit": 2, "auto_fitted": True,
                               "self_check": {"reach_at_1": 0.9, "r_at_1": 0.85, "queries": 40}}


def test_inspect_says_when_no_auto_rule_was_fitted(content, tmp_path, capsys):
    """auto_images >= n_images is the build's "nothing to fit on" value, not a fitted count of images."""
    r = dataclasses.replace(content.routing, auto_images=N_IMAGES)
    write_bundle(tmp_path / "unfitted.vfb", dataclasses.replace(content, routing=r))
    assert main([str(tmp_path / "unfitted.vfb")]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("routing "))
    assert "auto=not fitted" in line and f"auto_images={N_IMAGES}" not in line
    assert main([str(tmp_path / "unfitted.vfb"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["routing"]["auto_fitted"] is False


def test_inspect_prints_the_fitted_verification_model(path, capsys):
    assert main([str(path)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("verification "))
    assert line.split(None, 1)[1] == ("homography 3 px, top 10; fusion intercept=-1 merged=0.5 inliers=0.25; "
                                      "confidence intercept=-2 probability=4")
    assert main([str(path), "--json"]) == 0
    ve = json.loads(capsys.readouterr().out)["verification"]
    assert ve["confidence"] == {"intercept": -2.0, "probability": 4.0} and ve["top_n"] == 10


def test_inspect_escapes_self_check_strings(content, tmp_path, capsys):
    r = dataclasses.replace(content.routing, self_check_json=json.dumps({"queries": "\x1b[2Jforty"}))
    write_bundle(tmp_path / "esc.vfb", dataclasses.replace(content, routing=r))
    assert main([str(tmp_path / "esc.vfb")]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "queries=\\x1b[2Jforty" in out


def test_inspect_refuses_bad_routing_content(path, tmp_path, capsys):
    def edit(bp):
        i = bp.index("routing.aggregate.codebook")
        a = bp.array(i)
        a[0, 0] = np.nan
        bp.set_array(i, a)

    assert main([_crafted(path, tmp_path, edit)]) == 2
    assert "routing.aggregate.codebook" in capsys.readouterr().err


def test_inspect_without_routing(tmp_path, capsys):
    write_bundle(tmp_path / "p.vfb", make_synthetic_content(n_images=8, n_clusters=2, dim=8, seed=1))
    assert main([str(tmp_path / "p.vfb"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["routing"] is None


def test_orb_bundle_aggregates_unpacked_bits(tmp_path):
    from test_binary_vocabulary import orb_content  # noqa: E402

    c = orb_content(2)
    c.routing = make_routing(30, 2, seed=2, input_dim=128)
    with pytest.raises(InvalidContentError, match="input_dim 128 != 256"):
        write_bundle(tmp_path / "orb.vfb", c)
    c.routing = make_routing(30, 2, seed=2, input_dim=256, n_words=4)
    write_bundle(tmp_path / "orb.vfb", c)
    with open_bundle(tmp_path / "orb.vfb") as b:
        assert b.local_config.descriptor_layout == "bits-u8"
        assert b.routing.aggregate.codebook.shape == (4, 256)
        b.verify()
