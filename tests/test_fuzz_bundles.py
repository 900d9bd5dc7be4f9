"""Structure-aware fuzzing of bundles (format/fuzz.py), bounded for CI: a few hundred cases.

Every case is a valid bundle mutated with its checksums recomputed, run through Index.open and
two queries (and inspect when accepted) in a child under a 4 GiB address-space limit, with a
timeout.  The long run is benchmarks/fuzz_bundles.py.
"""

from __future__ import annotations

import pytest

from vforest.format.fuzz import MUTATORS, SEED_SPECS, run_fuzz

CASES = 300
SEEDS_BEFORE_ORB = ("k1", "k2g", "k3", "k4b2")  # the seeds the long-run cases below are replayed with


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return run_fuzz(CASES, workdir=tmp_path_factory.mktemp("fuzz"), master_seed=20261216, batch=CASES // 2, workers=2,
                    timeout_s=30.0, limit_bytes=4 << 30, rss_limit_mb=512.0)


def test_every_case_ran(report):
    assert report.cases == CASES


def test_no_crash_hang_traceback_or_foreign_error(report):
    bad = {k: report.counts.get(k, 0) for k in ("crash", "hang", "foreign", "changed")}
    assert bad == {"crash": 0, "hang": 0, "foreign": 0, "changed": 0}, report.findings[:5]


def test_no_accepted_bundle_that_inspect_refuses(report):
    assert report.counts.get("inspect_refuses", 0) == 0, [f for f in report.findings if f["outcome"] == "inspect_refuses"][:5]


def test_no_case_over_512_mb(report):
    assert not report.over_rss, report.over_rss[:3]


def test_the_fuzzer_reaches_both_outcomes_with_every_mutator(report):
    assert report.counts.get("accepted", 0) > 0 and report.counts.get("refused", 0) > 0
    assert set(MUTATORS) <= set(report.mutations), sorted(report.mutations)


def test_the_orb_seed_is_a_default_build_s_bundle(tmp_path):
    """The default kind's seed carries what a default build writes, so its fields are among those mutated."""
    from vforest.format import open_bundle
    from vforest.format.fuzz import make_seeds
    from vforest.format.testing import BundleParts

    path = make_seeds(tmp_path, ["k2o"])["k2o"]
    with open_bundle(path) as b:
        assert b.local_config.kind == "orb" and b.global_config.cnn_input == "feature_image" and b.n_guests > 0
    assert BundleParts.read(path).get_field("global_config/cnn_input") == b"feature_image"


def test_every_seed_is_fuzzed_the_orb_one_included(report):
    assert set(report.seeds) == set(SEED_SPECS), report.seeds
    assert SEED_SPECS["k2o"]["local_kind"] == "orb"
    assert report.seeds["k2o"].get("accepted", 0) > 0 and report.seeds["k2o"].get("refused", 0) > 0, report.seeds["k2o"]


def test_long_run_case_30683_geometry_counts_bomb_stays_under_512_mb(tmp_path):
    # Found by the long run: a geometry counts section declaring 2^28 images was decoded (1.1 GB) before its shape was checked.
    one = run_fuzz(1, workdir=tmp_path, master_seed=13, first_case=30683, batch=1, workers=1, timeout_s=30.0,
                   limit_bytes=4 << 30, rss_limit_mb=512.0, seed_names=SEEDS_BEFORE_ORB)
    assert one.cases == 1 and one.counts.get("refused", 0) == 1, one.counts
    assert not one.over_rss, one.over_rss


@pytest.mark.parametrize("master_seed,case", [(1315, 2694), (1316, 284), (1316, 2838)])
def test_hierarchy_section_bombs_stay_under_512_mb(tmp_path, master_seed, case):
    # Found once the k3 seed carried a hierarchy: a level's value offsets declaring 255M strings (2 GB), and the
    # image_values / image_walk sections declaring 2 GB / 1 GB, were decoded before their shapes were checked.
    one = run_fuzz(1, workdir=tmp_path, master_seed=master_seed, first_case=case, batch=1, workers=1, timeout_s=30.0,
                   limit_bytes=4 << 30, rss_limit_mb=512.0, seed_names=SEEDS_BEFORE_ORB)
    assert one.cases == 1 and one.counts.get("refused", 0) == 1, one.counts
    assert not one.over_rss, one.over_rss
