"""Format 1.4: ``LocalFeatureConfig.view_scales`` (scale-space views) written, read and bounded at open."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from vforest.format import CorruptBundleError, InvalidContentError, open_bundle, write_bundle
from vforest.format import layout as L
from vforest.format.model import LocalFeatureConfig
from vforest.format.testing import BundleParts, make_synthetic_content
from vforest.format.validate import MAX_VIEWS, check_local_config

SSMV = (1.0, 0.7071, 0.5)


def _content(views=()):
    c = make_synthetic_content(n_images=20, n_clusters=2, dim=16, seed=7, branching=4, depth=2, words_per_image=10)
    c.local_config = dataclasses.replace(c.local_config, view_scales=tuple(views))
    return c


def _one_line(exc: BaseException) -> None:
    assert str(exc) and "\n" not in str(exc), str(exc)


@pytest.fixture(scope="module")
def four_views(tmp_path_factory) -> Path:
    """A valid bundle with the most views a bundle may have: the seed of the crafted ones."""
    p = tmp_path_factory.mktemp("views") / "four.vfb"
    write_bundle(p, _content((1.0, 0.9, 0.8, 0.7)), zstd_level=3)
    return p


def test_view_scales_round_trip(tmp_path):
    p = tmp_path / "ssmv.vfb"
    write_bundle(p, _content(SSMV), zstd_level=3)
    with open_bundle(p) as b:
        assert b.header.version == L.FORMAT_VERSION and L.FORMAT_VERSION >= (1, 4)
        assert b.local_config.view_scales == SSMV
        b.verify()
        again = tmp_path / "again.vfb"
        write_bundle(again, b.to_content(), zstd_level=3)
    assert again.read_bytes() == p.read_bytes()
    assert BundleParts.read(p).get_field("local_config/view_scales") == list(SSMV)


def test_a_bundle_without_views_reads_one_view(tmp_path):
    p = tmp_path / "plain.vfb"
    write_bundle(p, _content(), zstd_level=3)
    bp = BundleParts.read(p)
    assert "local_config/view_scales" not in {f.path for f in bp.fields()}  # one view: nothing written
    bp.version = (1, 3)  # the same bytes as a 1.3 writer's
    old = tmp_path / "old.vfb"
    bp.write(old)
    with open_bundle(old) as b:
        assert b.header.version == (1, 3)
        assert b.local_config.view_scales == ()
        assert b.local_config == LocalFeatureConfig()


@pytest.mark.parametrize("values,message", [
    ([1.0, 0.9, 0.8, 0.0], r"every scale must be finite and in \(0, 1\]"),
    ([1.0, 0.9, 0.8, -0.5], r"every scale must be finite and in \(0, 1\]"),
    ([1.0, 1.5, 0.8, 0.7], r"every scale must be finite and in \(0, 1\]"),
    ([1.0, math.nan, 0.8, 0.7], r"every scale must be finite and in \(0, 1\]"),
    ([1.0, 0.9, math.inf, 0.7], r"every scale must be finite and in \(0, 1\]"),
    ([1.0, 0.5, 0.8, 0.7], "strictly decreasing"),
    ([1.0, 0.9, 0.9, 0.7], "strictly decreasing"),
    ([0.9, 0.8, 0.7, 0.6], "the first view must be 1.0"),
])
def test_crafted_view_scales_refused_at_open(four_views, tmp_path, values, message):
    bp = BundleParts.read(four_views)
    bp.set_field("local_config/view_scales", values)
    p = tmp_path / "bad.vfb"
    bp.write(p)
    with pytest.raises(CorruptBundleError, match="local_config: view_scales .*" + message) as ei:
        open_bundle(p)
    _one_line(ei.value)


@pytest.mark.parametrize("length", [MAX_VIEWS + 1, 1 << 30])
def test_too_many_views_refused_before_a_value_is_read(four_views, tmp_path, length):
    bp = BundleParts.read(four_views)
    pos = bp.field("local_config/view_scales").pos  # the vector's length prefix
    bp.meta[pos : pos + 4] = length.to_bytes(4, "little")
    p = tmp_path / "long.vfb"
    bp.write(p)
    with pytest.raises(CorruptBundleError, match=f"view_scales has {length} views, at most {MAX_VIEWS}") as ei:
        open_bundle(p)
    _one_line(ei.value)


@pytest.mark.parametrize("views,message", [
    ((1.0, 0.9, 0.8, 0.7, 0.6), "at most 4"),
    ((1.0, 0.0), r"in \(0, 1\]"),
    ((1.0, 2.0), r"in \(0, 1\]"),
    ((1.0, math.nan), r"in \(0, 1\]"),
    ((1.0, 0.5, 0.7), "strictly decreasing"),
    ((0.5,), "first view must be 1.0"),
])
def test_writer_refuses_what_the_reader_would(tmp_path, views, message):
    with pytest.raises(InvalidContentError, match=message) as ei:
        write_bundle(tmp_path / "x.vfb", _content(views))
    _one_line(ei.value)
    assert not list(tmp_path.iterdir())


def test_orb_takes_no_views():
    orb = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8")
    assert check_local_config(orb) is None
    assert "ORB builds its own pyramid" in check_local_config(dataclasses.replace(orb, view_scales=SSMV))
    assert check_local_config(LocalFeatureConfig(view_scales=(1.0,))) is None


def test_inspect_shows_the_views(tmp_path, capsys):
    from vforest.format.inspect import main

    p = tmp_path / "ssmv.vfb"
    write_bundle(p, _content(SSMV), zstd_level=3)
    assert main([str(p)]) == 0
    assert "views=1,0.7071,0.5" in capsys.readouterr().out
    assert main([str(p), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["local_config"]["view_scales"] == list(SSMV)
    plain = tmp_path / "plain.vfb"
    write_bundle(plain, _content(), zstd_level=3)
    assert main([str(plain)]) == 0
    assert "rootsift=True views=1\n" in capsys.readouterr().out
