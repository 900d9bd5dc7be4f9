"""Arguments a caller passes to Index.open / query / search: every wrong type or out-of-range value is a
QueryError (or the format's own error) with one short line, never an OverflowError, TypeError or
AttributeError from inside, and never a silently different query."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.format import BundleIOError, write_bundle
from vforest.format.signing import SignatureError
from vforest.format.testing import make_queryable_content, query_image
from vforest.sdk import Index, QueryError
from vforest.sdk.verify import VerifyConfig

HUGE = 10**400  # an int beyond float's range


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    p = tmp_path_factory.mktemp("args") / "site.vfb"
    write_bundle(p, make_queryable_content(n_images=16, n_clusters=2, dim=8, seed=5, branching=4, depth=3,
                                           words_per_image=20, hierarchy=True), zstd_level=3)
    return p


@pytest.fixture(scope="module")
def index(bundle):
    with Index.open(bundle) as idx:
        yield idx


@pytest.fixture(scope="module")
def features(index):
    return index.describe(query_image(3))


@pytest.mark.parametrize("kw, message", [
    (dict(budget_ms=HUGE), "budget_ms must be a positive number"),
    (dict(global_weight=HUGE), "global_weight must be a number in \\[0, 1000\\]"),
    (dict(global_weight=1e308), "global_weight must be a number in \\[0, 1000\\]"),
    (dict(min_confidence=HUGE), "min_confidence must be a number in \\[0, 1\\]"),
    (dict(stop_confidence=HUGE), "stop_confidence must be a number in \\(0, 1\\]"),
    (dict(metric=["l1"]), "unknown metric"),
    (dict(exclude=[10**30]), "exclude holds image indices outside"),
    (dict(exclude=[float("inf")]), "exclude must be an iterable of integer database image indices"),
    (dict(exclude=[1.7]), "exclude must be an iterable of integer"),
    (dict(exclude=[True]), "exclude must be an iterable of integer"),
    (dict(exclude="12"), "exclude must be an iterable of integer"),
    (dict(exclude=5), "exclude must be an iterable of integer"),
    (dict(tracer=object()), "tracer must be a QueryTracer"),
    (dict(verify_config=5), "verify_config must be a VerifyConfig"),
    (dict(fuse="no"), "fuse must be True or False"),
    (dict(where={"deck": {"0": HUGE}}), "a prior weight must be a finite number >= 0"),
])
def test_bad_search_arguments_are_query_errors(index, features, kw, message):
    with pytest.raises(QueryError, match=message) as err:
        index.search(features, **kw)
    text = str(err.value)
    assert "\n" not in text and len(text) < 200  # one short line, even for a 400-digit value


def test_numpy_scalars_and_integer_arrays_are_accepted(index, features):
    base = index.search(features, top_k=3, exclude=[0, 1], budget_ms=10_000.0, min_confidence=0.0)
    same = index.search(features, top_k=np.int64(3), exclude=np.array([1, 0], np.int32),
                        budget_ms=np.float32(10_000), min_confidence=np.float64(0.0))
    assert [h.image_index for h in same.hits] == [h.image_index for h in base.hits]
    assert not {0, 1} & {h.image_index for h in same.hits}
    assert index.search(features, verify_config=VerifyConfig(top_n=2)).hits


def test_priors_near_the_float_limit_mean_what_smaller_ones_do(index, features):
    """1e308 + 1e308 overflowed to inf, every prior became 0 and the query silently returned nothing."""
    huge = index.search(features, top_k=5, where={"deck": {"0": 1e308, "1": 1e308}})
    small = index.search(features, top_k=5, where={"deck": {"0": 1.0, "1": 1.0}})
    assert huge.hits and [h.image_index for h in huge.hits] == [h.image_index for h in small.hits]
    assert huge.place == small.place


def test_bad_open_arguments(bundle):
    with pytest.raises(QueryError, match="path must be a file path"):
        Index.open(None)
    with pytest.raises(QueryError, match="model_path must be a file path"):
        Index.open(bundle, model_path=123)
    with pytest.raises(BundleIOError, match="not a usable file path"):
        Index.open(str(bundle) + "\x00x")
    with pytest.raises(SignatureError, match="trusted_keys must be a key or an iterable of keys"):
        Index.open(bundle, trusted_keys=5)
    with Index.open(str(bundle).encode()) as idx:  # a bytes path is a path
        assert idx.n_images == 16


def test_damage_anywhere_is_refused_at_open(bundle, tmp_path):
    """A flipped byte inside a cluster's section: Index.open refuses it (every section's checksum is read at
    open), and with verify_checksums=False the query that decodes that cluster does."""
    from vforest.format import CorruptBundleError, open_bundle

    with open_bundle(bundle) as b:
        sec = next(s for s in b.sections if s.name.startswith("cluster/") and s.length > 16)
    data = bytearray(bundle.read_bytes())
    data[sec.offset + sec.length // 2] ^= 0x40
    damaged = tmp_path / "damaged.vfb"
    damaged.write_bytes(bytes(data))
    with pytest.raises(CorruptBundleError, match="checksum mismatch"):
        Index.open(damaged)
    with Index.open(damaged, verify_checksums=False) as idx:
        with pytest.raises(CorruptBundleError, match="checksum mismatch"):
            idx.query(query_image(3), visit=idx.n_clusters)
    with pytest.raises(QueryError, match="verify_checksums must be True or False"):
        Index.open(bundle, verify_checksums="yes")


def test_a_bundle_truncated_in_place_is_an_error_not_a_crash(bundle, tmp_path):
    """`cp new.vfb site.vfb` over an open bundle truncates the mapped file; reading the lost pages would kill
    the process with SIGBUS. The next call refuses instead. Run in a child, so a crash cannot take pytest."""
    import shutil
    import subprocess
    import sys
    import textwrap

    live = tmp_path / "live.vfb"
    shutil.copy(bundle, live)
    code = textwrap.dedent(f"""
        from vforest.format import CorruptBundleError
        from vforest.format.testing import query_image
        from vforest.sdk import Index
        idx = Index.open({str(live)!r}, cache_bytes=0)
        idx.query(query_image(3))
        with open({str(live)!r}, "r+b") as fh:
            fh.truncate(4096)
        for call in (lambda: idx.query(query_image(3)), lambda: idx.describe(query_image(3))):
            try:
                call()
            except CorruptBundleError as exc:
                print("refused:", exc)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-800:]
    lines = r.stdout.splitlines()
    assert len(lines) == 2 and all("changed size since it was opened" in line and "renaming" in line for line in lines)
