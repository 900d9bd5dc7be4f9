"""Dataset adapters on the real folders (skipped when ../shared/datasets is absent) and the generic CSV."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from vforest.builder import datasets as D


def test_ie_tower_given(ie_tower_dir: Path):
    ds = D.load_dataset("ie_tower", ie_tower_dir.parent)
    assert len(ds.gallery) == 2373 and len(ds.queries) == 504
    assert len({g.place for g in ds.gallery}) > 50
    q = ds.queries[0]
    assert os.path.isfile(q.path)
    assert q.clip and "_frame_" not in q.clip and q.path.split("/")[-1].startswith(q.clip + "_frame_")
    rel = ds.relevant(q)
    assert rel and all(ds.gallery[j].place == q.place for j in rel)
    assert ds.excluded(q) == []
    # bundle sources (relative to data/) map back to gallery items
    srcs = [ds.gallery[5].source, "no/such.jpg"]
    assert list(ds.map_bundle_sources(srcs)) == [5, -1]


def test_ie_tower_cross_clip(ie_tower_dir: Path):
    ds = D.load_dataset("ie_tower", ie_tower_dir.parent, protocol="cross-clip")
    assert 0 < len(ds.queries) < 504
    assert ds.n_dropped_queries == 504 - len(ds.queries)
    for q in ds.queries[:50]:
        rel = ds.relevant(q)
        assert rel, "every kept query has a cross-clip answer"
        for j in rel:
            assert ds.gallery[j].clip != q.clip and ds.gallery[j].place == q.place
        for j in ds.excluded(q):
            assert ds.gallery[j].clip == q.clip
            assert not ds.is_correct(q, ds.gallery[j])


def test_ukbench(ukbench_dir: Path):
    ds = D.load_dataset("ukbench_subset", ukbench_dir.parent)
    assert len(ds.gallery) == len(ds.queries) == 56
    q = ds.queries[9]  # group 2: images 8..11
    assert q.group == 2
    assert ds.relevant(q) == [8, 10, 11]
    assert ds.excluded(q) == [9]
    assert ds.same_group(q, ds.gallery[9]) and not ds.is_correct(q, ds.gallery[9])
    with pytest.raises(D.DatasetError):
        D.load_dataset("ukbench_subset", ukbench_dir.parent, protocol="cross-clip")


def test_corridor(corridor_dir: Path):
    ds = D.load_dataset("vprbench_corridor", corridor_dir.parent)
    assert len(ds.gallery) == len(ds.queries) == 111
    assert ds.relevant(ds.queries[0]) == [0, 1, 2]
    assert ds.relevant(ds.queries[50]) == [48, 49, 50, 51, 52]
    assert ds.relevant(ds.queries[110]) == [108, 109, 110]
    # the safe reader agrees with numpy's pickle loader
    gt = np.load(corridor_dir / "datasets/corridor/ground_truth_new.npy", allow_pickle=True)
    for i in (0, 33, 110):
        assert ds.relevant(ds.queries[i]) == sorted(int(v) for v in gt[i, 1])


def test_object_npy_refuses_foreign_pickle(tmp_path: Path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    arr = np.empty((1, 2), dtype=object)
    arr[0, 0] = 0
    arr[0, 1] = Evil()
    p = tmp_path / "evil.npy"
    np.save(p, arr, allow_pickle=True)
    with pytest.raises(D.DatasetError, match="only numpy arrays"):
        D.load_object_npy(p)
    p2 = tmp_path / "junk.npy"
    p2.write_bytes(b"not a npy file at all")
    with pytest.raises(D.DatasetError):
        D.load_object_npy(p2)


def _write_csv(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "places.csv"
    p.write_text(text)
    return p


def test_generic_csv_with_positions_and_clips(tmp_path: Path):
    p = _write_csv(
        tmp_path,
        "image,place,split,x,y,z,clip\n"
        "a/1.jpg,lobby,gallery,0,0,0,s1\n"
        "a/2.jpg,lobby,gallery,1,0,0,s2\n"
        "a/3.jpg,deck,gallery,9,9,0,s1\n"
        "b/1.jpg,lobby,query,0.5,0,0,s1\n"
        "b/2.jpg,deck,query,9,8,0,s1\n",
    )
    ds = D.load_dataset(p)
    assert ds.has_positions and len(ds.gallery) == 3 and len(ds.queries) == 2
    assert ds.gallery[0].path == str(tmp_path / "a/1.jpg")
    assert ds.relevant(ds.queries[0]) == [0, 1]
    cc = D.load_dataset(str(p), protocol="cross-clip")
    # the deck query has only a same-clip answer -> dropped; the lobby query keeps the s2 image
    assert cc.n_dropped_queries == 1 and len(cc.queries) == 1
    assert cc.relevant(cc.queries[0]) == [1] and cc.excluded(cc.queries[0]) == [0, 2]


def test_generic_csv_reads_walks_from_frame_names_as_the_build_does(tmp_path: Path):
    """No clip column: the walk is the stem before _frame_N, as `vforest build` reads it (a cell still wins)."""
    from vforest.builder.hierarchy import walk_of

    p = _write_csv(
        tmp_path,
        "image,place,split,clip\n"
        "f1_hall_frame_000001.jpg,hall,gallery,\n"
        "f1_hall_frame_000009.jpg,hall,query,\n"
        "f2_hall_frame_000003.jpg,hall,gallery,\n"
        "odd.jpg,hall,gallery,\n"
        "named_frame_000002.jpg,hall,gallery,walkX\n",
    )
    ds = D.load_dataset(p)
    clips = [g.clip for g in ds.gallery] + [q.clip for q in ds.queries]
    assert clips == ["f1_hall", "f2_hall", None, "walkX", "f1_hall"]
    assert clips == [walk_of(it.source, c) for it, c in zip(list(ds.gallery) + list(ds.queries),
                                                           [None, None, None, "walkX", None])]
    cc = D.load_dataset(str(p), protocol="cross-clip")
    assert cc.excluded(cc.queries[0]) == [0]  # its own walk's gallery frame


@pytest.mark.parametrize(
    "text, match",
    [
        ("image,place\nx.jpg,a\n", "needs columns"),
        ("image,place,split\nx.jpg,a,train\n", "split must be"),
        ("image,place,split,x,y,z\nx.jpg,a,gallery,1,nan,0\ny.jpg,a,query,0,0,0\n", "non-finite"),
        ("image,place,split,x,y,z\nx.jpg,a,gallery,1,b,0\n", "must be numbers"),
        ("image,place,split\nx.jpg,a,gallery\n", "no query"),
        ("image,place,split\n", "no data rows"),
    ],
)
def test_generic_csv_bad_input(tmp_path: Path, text: str, match: str):
    with pytest.raises(D.DatasetError, match=match):
        D.load_dataset(_write_csv(tmp_path, text))


def test_unknown_names(tmp_path: Path):
    with pytest.raises(D.DatasetError, match="unknown dataset"):
        D.load_dataset("imagenet")
    with pytest.raises(D.DatasetError, match="not found"):
        D.load_dataset("ie_tower", tmp_path)
    with pytest.raises(D.DatasetError, match="protocol"):
        D.load_dataset("ie_tower", tmp_path, protocol="random")


def test_limit_is_deterministic(ukbench_dir: Path):
    ds = D.load_dataset("ukbench_subset", ukbench_dir.parent).limit(8)
    assert len(ds.queries) == 8 and [q.index for q in ds.queries] == list(range(8))
    assert ds.queries[-1].source == "ukbench00055.jpg"
    assert ds.relevant(ds.queries[-1]) == [52, 53, 54]


def test_restrict_gallery_to_a_bundle_subset(ukbench_dir: Path):
    ds = D.load_dataset("ukbench_subset", ukbench_dir.parent)
    sub = ds.restrict_gallery([0, 1, 2, 3, 4, 8, 9])
    assert [g.source for g in sub.gallery][-2:] == ["ukbench00008.jpg", "ukbench00009.jpg"]
    # queries of groups 0 and 2 keep answers; group 1's only kept image (4) has no other member; 3.. have none
    kept = {q.source for q in sub.queries}
    assert "ukbench00000.jpg" in kept and "ukbench00009.jpg" in kept and "ukbench00010.jpg" in kept
    assert "ukbench00004.jpg" not in kept and "ukbench00020.jpg" not in kept
    assert sub.n_dropped_queries == 56 - len(sub.queries)
    q10 = next(q for q in sub.queries if q.source == "ukbench00010.jpg")
    assert sub.relevant(q10) == [5, 6]  # re-indexed ukbench00008, ukbench00009
    assert len(ds.restrict_gallery([4]).queries) == 3  # its three group mates still have an answer


def test_restrict_gallery_without_answers_is_an_error(tmp_path: Path):
    p = _write_csv(tmp_path, "image,place,split\na.jpg,lobby,gallery\nb.jpg,deck,gallery\nc.jpg,deck,query\n")
    with pytest.raises(D.DatasetError, match="no query has a correct answer"):
        D.load_dataset(p).restrict_gallery([0])
