"""--depth auto: the vocabulary depth measured on held-out gallery frames with the SDK's own scoring."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.builder.build import BuildConfig, BuildError
from vforest.builder.fit_depth import DEPTH_CANDIDATES, choose_depth
from vforest.builder.metrics import wins_beyond_chance
from vforest.format.model import LocalFeatureConfig

ORB = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8")
SIFT = LocalFeatureConfig(kind="sift", rootsift=True, descriptor_dim=128, descriptor_layout="float32")


def gallery_of_prototypes(n_places: int, images_per_place: int = 2, per_image: int = 40, flip: float = 0.04, seed: int = 0):
    """Each place's images are noisy copies of that place's own 256-bit prototype."""
    rng = np.random.default_rng(seed)
    protos = rng.integers(0, 256, (n_places, 32), dtype=np.uint8)
    descs, places = [], []
    for p in range(n_places):
        for _ in range(images_per_place):
            noise = np.packbits(rng.random((per_image, 256)) < flip, axis=1)
            descs.append(protos[p] ^ noise)
            places.append(f"place{p}")
    return descs, places


def test_the_deeper_tree_is_taken_only_beyond_chance():
    shallow = np.zeros(100, bool)
    assert wins_beyond_chance(shallow, np.r_[np.ones(30, bool), np.zeros(70, bool)])  # 30 - 0 > 2 sqrt(30)
    assert not wins_beyond_chance(shallow, np.r_[np.ones(3, bool), np.zeros(97, bool)])  # 3 > 2 sqrt(3) fails
    idx = np.arange(100)
    # shallow right on 0..9, deep on 5..29: b = 20, c = 5, and 15 > 2 sqrt(25)
    assert wins_beyond_chance(idx < 10, (idx >= 5) & (idx < 30))
    # shallow right on 0..9, deep on 4..13: b = 4, c = 4
    assert not wins_beyond_chance(idx < 10, (idx >= 4) & (idx < 14))
    assert not wins_beyond_chance(np.ones(50, bool), np.ones(50, bool))  # a tie keeps the shallower tree


def test_a_gallery_that_needs_more_words_gets_the_deeper_tree():
    # branching 2: depth 4 has 16 words for 32 places, so pairs of places share every word; depth 5 has 32
    descs, places = gallery_of_prototypes(32)
    held = np.arange(len(places))
    depth, rep = choose_depth(descs, places, held, local_config=ORB, branching=2, seed=0, max_train_descriptors=100_000)
    r = rep["self_test_r1"]
    assert depth == 5, rep
    assert r["5"] > r["4"] + 0.2 and r["5"] > 0.75
    assert rep["held_out"] == len(held) and "depth 5" in rep["rule"]


def test_a_gallery_both_depths_separate_keeps_the_shallower_tree():
    descs, places = gallery_of_prototypes(12)  # 12 places: 16 words at depth 4 are enough
    depth, rep = choose_depth(descs, places, np.arange(len(places)), local_config=ORB, branching=2, seed=0,
                              max_train_descriptors=100_000)
    assert depth == 4 and rep["self_test_r1"]["4"] > 0.9, rep


def test_no_held_out_frames_or_a_float_layout_keep_depth_4():
    descs, places = gallery_of_prototypes(8)
    depth, rep = choose_depth(descs, places, np.zeros(0, np.int64), local_config=ORB, branching=10, seed=0,
                              max_train_descriptors=1000)
    assert depth == 4 and "no held-out" in rep["rule"] and "self_test_r1" not in rep
    depth, rep = choose_depth(descs, places, np.arange(4), local_config=SIFT, branching=10, seed=0, max_train_descriptors=1000)
    assert depth == 4 and DEPTH_CANDIDATES["float32"] == (4,) and "only candidate" in rep["rule"]


def test_build_config_takes_auto_and_refuses_other_words():
    BuildConfig(depth="auto").validate()
    with pytest.raises(BuildError, match="depth"):
        BuildConfig(depth="deep").validate()
    with pytest.raises(BuildError, match="depth"):
        BuildConfig(depth=0).validate()


def test_an_orb_build_with_depth_auto_records_its_choice(tmp_path, vgg16_gem64):
    import json
    from pathlib import Path

    from vforest.builder.build import build_bundle
    from vforest.format import open_bundle

    data = Path(__file__).resolve().parents[1] / "examples" / "data"
    model, _ = vgg16_gem64
    out = tmp_path / "orb.vfb"
    cfg = BuildConfig(features="orb", clusters=1, depth="auto", max_side=320, max_features=300, zstd_level=3,
                      embed_model=False)
    rep = build_bundle(data / "gallery", out, metadata_csv=data / "gallery.csv", model_path=model, config=cfg,
                       progress=False)
    assert rep.depth in (4, 5) and rep.depth_choice["held_out"] > 0
    assert set(rep.depth_choice["self_test_r1"]) == {"4", "5"}
    assert f"depth {rep.depth}" in rep.depth_choice["rule"] and "depth       auto" in rep.summary()
    with open_bundle(out) as b:
        stored = json.loads(b.build_report_json)
        assert stored["depth"] == rep.depth and stored["depth_choice"] == rep.depth_choice
        assert b.cluster(0).tree.depth == rep.depth
