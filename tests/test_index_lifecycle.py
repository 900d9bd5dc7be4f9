"""An Index's lifecycle and what callers hand it: close() frees the map and the CNN session, a query racing
close() ends with IndexClosedError, records cannot be edited under other callers, query_batch and search
refuse inputs they would misread, and PlaceFilter is never poisoned by a NaN."""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from vforest.format import write_bundle
from vforest.format.testing import make_queryable_content, query_image
from vforest.sdk import Index, IndexClosedError, PlaceFilter, PlaceFilterError, QueryError


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    p = tmp_path_factory.mktemp("life") / "site.vfb"
    write_bundle(p, make_queryable_content(n_images=16, n_clusters=2, dim=8, seed=9, branching=4, depth=3,
                                           words_per_image=20), zstd_level=3)
    return p


def _mapped(path: Path) -> int:
    with open("/proc/self/maps") as fh:
        return sum(str(path) in line for line in fh)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_close_unmaps_the_bundle(bundle):
    idx = Index.open(bundle)
    idx.query(query_image(1), visit=2)
    assert _mapped(bundle) >= 1
    idx.close()
    assert _mapped(bundle) == 0  # before: the map (and the CNN session) lived until the object was collected
    with pytest.raises(IndexClosedError):
        idx.query(query_image(1))
    idx.close()  # twice is fine


def test_a_query_racing_close_ends_with_index_closed_error(bundle):
    idx = Index.open(bundle, cache_bytes=0)
    img = query_image(2)
    errors: list[BaseException] = []
    answered = threading.Event()

    def loop():
        try:
            while True:
                idx.query(img, visit=2)
                answered.set()
        except BaseException as exc:  # noqa: BLE001 - what ends the loop is the assertion
            errors.append(exc)

    t = threading.Thread(target=loop)
    t.start()
    assert answered.wait(60)
    idx.close()
    t.join(60)
    assert not t.is_alive() and len(errors) == 1
    assert isinstance(errors[0], IndexClosedError), repr(errors[0])


def test_records_cannot_be_edited_under_other_callers(bundle):
    with Index.open(bundle) as idx:
        before = idx.query(query_image(3)).place
        with pytest.raises(dataclasses.FrozenInstanceError):
            idx.images[0].place = "ALL"
        assert idx.query(query_image(3)).place == before


def test_query_batch_refuses_what_it_would_misread(bundle):
    with Index.open(bundle) as idx:
        img = query_image(4)
        with pytest.raises(QueryError, match="for one image use query"):
            idx.query_batch("frame.jpg")
        with pytest.raises(QueryError, match="for one image use query"):
            idx.query_batch(img)  # an array would be iterated row by row
        with pytest.raises(QueryError, match="an iterable of images"):
            idx.query_batch(5)
        with pytest.raises(QueryError, match="unknown keyword"):
            idx.query_batch([img], topk=3)
        assert [r.place for r in idx.query_batch([img, img], workers=2)] == [idx.query(img).place] * 2


@pytest.mark.parametrize("workers", [1, 2])
def test_query_batch_can_return_each_image_s_error_in_its_place(bundle, tmp_path, workers):
    from vforest.sdk import ImageError

    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not a jpeg at all")
    img = query_image(4)
    batch = [img, broken, tmp_path / "missing.png", img]
    with Index.open(bundle) as idx:
        with pytest.raises(ImageError):
            idx.query_batch(batch, workers=workers)
        got = idx.query_batch(batch, workers=workers, return_errors=True, top_k=3)
        assert [type(g).__name__ for g in got] == ["QueryResult", "ImageError", "ImageError", "QueryResult"]
        assert got[0].place == got[3].place == idx.query(img, top_k=3).place
        assert "broken.jpg" in str(got[1]) and "missing.png" in str(got[2]) and "\n" not in str(got[1])
        with pytest.raises(QueryError, match="return_errors must be True or False"):
            idx.query_batch([img], return_errors="yes")


def test_edited_features_are_refused(bundle):
    with Index.open(bundle) as idx:
        f = idx.describe(query_image(5))
        assert f.n_keypoints > 1
        cases = [
            (dict(keypoints=f.keypoints[:1]), "one row per descriptor"),
            (dict(global_descriptor=list(f.global_descriptor)), "must be a"),
            (dict(global_descriptor=np.full_like(f.global_descriptor, np.nan)), "NaN or infinity"),
            (dict(descriptors=np.full_like(f.descriptors, 1e38)), "out-of-range"),
            (dict(scale=0.0), "scale must be in"),
            (dict(started=float("nan")), "started a finite time"),
        ]
        for change, message in cases:
            with pytest.raises(QueryError, match=message):
                idx.search(dataclasses.replace(f, **change), budget_ms=1000)
        assert idx.search(f).hits


def test_place_filter_refuses_nan_and_keeps_its_belief():
    pf = PlaceFilter(["a", "b", "c"])
    pf.update_answer("a", 0.9)
    belief = pf.belief.copy()
    for bad in (float("nan"), float("inf"), 1.5):
        with pytest.raises(PlaceFilterError, match="probability must be a number in"):
            pf.update_answer("b", bad)
    with pytest.raises(PlaceFilterError, match="finite"):
        pf.update(["a", "b"], [float("inf"), 1.0])
    with pytest.raises(PlaceFilterError, match="same length"):
        pf.update(["a", "b"], [1.0])
    np.testing.assert_array_equal(pf.belief, belief)
    assert pf.update_answer("b", 0.99).place == "b"  # still moves
    for args, message in ((("abc",), "not one string"), (([None, "a"],), "strings"), (([],), "at least one")):
        with pytest.raises(PlaceFilterError, match=message):
            PlaceFilter(*args)
    with pytest.raises(PlaceFilterError, match="floor"):
        PlaceFilter(["a"], floor=float("nan"))
    with pytest.raises(PlaceFilterError, match="QueryResult"):
        pf.update_from_result(None)
