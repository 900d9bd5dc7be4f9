"""The walk model of PlaceFilter: transitions from the hierarchy and the gallery's walks."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.format.model import FLAG_TRANSIT, Hierarchy
from vforest.sdk.hierarchy import PlaceHierarchy
from vforest.sdk.smoothing import PlaceFilter, PlaceFilterError, walk_transitions

DECKS = ("4", "5")
AREAS = ("mess", "pump room", "stairs")


def _hierarchy(walk_paths: list[list[tuple[str, str]]], reliability=(0.3, 0.9)) -> PlaceHierarchy:
    """Images: 2 per place, plus the frames of the given gallery walks (deck, area) in order."""
    items = [(d, a, None) for d in DECKS for a in AREAS for _ in range(2)]
    for w, path in enumerate(walk_paths):
        items += [(d, a, w) for d, a in path]
    values = (DECKS, tuple(sorted(AREAS)))
    iv = np.array([[values[0].index(d), values[1].index(a)] for d, a, _ in items], np.uint32)
    flags = np.array([FLAG_TRANSIT if a == "stairs" else 0 for _, a, _ in items], np.uint8)
    walk = np.zeros((len(items), 2), np.int32)
    step: dict = {}
    for i, (_, _, w) in enumerate(items):
        walk[i, 0] = -1 if w is None else w
        if w is not None:
            walk[i, 1] = step.get(w, 0)
            step[w] = walk[i, 1] + 1
    names = tuple(f"walk{w}" for w in range(len(walk_paths)))
    h = Hierarchy(("deck", "area"), values, iv, flags, names, walk, tuple(reliability))
    return PlaceHierarchy(h, [f"{d}/{a}" for d, a, _ in items])


def _votes(place: str) -> dict:
    return {place: 1.0}


def test_no_deck_change_outside_stairs_or_lifts():
    ph = _hierarchy([[("4", "mess"), ("4", "mess"), ("4", "pump room")]])
    t = walk_transitions(ph)
    deck = {p: p.split("/")[0] for p in t.places}
    for i, a in enumerate(t.places):
        for j, b in enumerate(t.places):
            if deck[a] != deck[b] and not (a.endswith("stairs") and b.endswith("stairs")):
                assert t.matrix[i, j] == 0.0, (a, b)
    assert np.allclose(t.matrix.sum(axis=1), 1.0)
    assert t.matrix[t.places.index("4/stairs"), t.places.index("5/stairs")] > 0


def test_filter_cannot_jump_decks_from_a_non_transit_area():
    ph = _hierarchy([], reliability=(0.9, 0.9))
    f = PlaceFilter.from_hierarchy(ph, stay_probability=0.8)
    f.belief[:] = 0.0
    f.belief[f.places.index("4/mess")] = 1.0  # the walker is known to be in deck 4's mess
    est = f.update_levels(_votes("5/mess"))  # a frame that looks like deck 5's mess
    deck = dict(est.levels[0].distribution)
    assert deck.get("5", 0.0) == 0.0 and deck["4"] == pytest.approx(1.0)
    # through the stairs the walker may change deck: 4/mess -> 4/stairs -> 5/stairs -> 5/mess
    for frame in ("4/stairs", "5/stairs", "5/mess", "5/mess", "5/mess"):
        est = f.update_levels(_votes(frame))
    assert est.levels[0].value == "5" and est.levels[0].probability > 0.5


def test_learned_crossing_from_a_gallery_walk():
    ph = _hierarchy([[("4", "mess"), ("5", "mess")]])  # a gallery video went from deck 4 to deck 5 in the mess
    t = walk_transitions(ph)
    assert t.n_level_crossings == 1
    assert t.matrix[t.places.index("4/mess"), t.places.index("5/mess")] > 0
    t2 = walk_transitions(ph, exclude_walks=["walk0"])  # held out: nothing learned from it
    assert t2.matrix[t2.places.index("4/mess"), t2.places.index("5/mess")] == 0.0


def test_deck_unknown_until_evidence_or_a_hint_separates_the_decks():
    ph = _hierarchy([], reliability=(0.0, 0.9))  # deck votes carry no information, area votes do
    f = PlaceFilter.from_hierarchy(ph, stay_probability=0.95)
    for _ in range(5):
        est = f.update_levels({"4/pump room": 0.5, "5/pump room": 0.5})
    assert est.levels[1].value == "pump room" and est.settled[1]
    assert not est.settled[0]
    assert est.describe() == "pump room, deck unknown"
    est = f.update_levels({"4/pump room": 0.5, "5/pump room": 0.5}, priors={"deck": {"4": 1.0}})  # a hint
    assert est.settled[0] and est.levels[0].value == "4"
    assert est.describe() == "pump room, 4"


def test_bad_priors_are_clear_errors():
    f = PlaceFilter.from_hierarchy(_hierarchy([]))
    with pytest.raises(ValueError, match="unknown level 'floor'"):
        f.update_levels({}, priors={"floor": {"4": 1.0}})
    with pytest.raises(PlaceFilterError, match=r"no database image has deck='9' \(values: 4, 5\)"):
        f.update_levels({}, priors={"deck": {"9": 1.0}})
    with pytest.raises(PlaceFilterError, match=r"priors\['deck'\] gives every value weight 0"):
        f.update_levels({}, priors={"deck": {"4": 0.0}})
    with pytest.raises(PlaceFilterError, match=r"priors\['deck'\]\['4'\]: a prior weight must be a finite number >= 0"):
        f.update_levels({}, priors={"deck": {"4": float("nan")}})
    with pytest.raises(PlaceFilterError, match="must be a mapping"):
        f.update_levels({}, priors={"deck": ["4"]})
    with pytest.raises(PlaceFilterError, match="must be a mapping"):
        f.update_levels({}, priors=[("deck", {"4": 1.0})])


def test_stay_probability_is_learned_from_walks():
    ph = _hierarchy([[("4", "mess")] * 10, [("5", "stairs")] * 10])
    t = walk_transitions(ph)
    assert t.n_walks == 2 and t.n_steps == 18 and t.n_moves == 0
    assert t.stay == pytest.approx(1.0 - 1.0 / 10)  # capped: a walk may always leave


def _result(place, confidence, calibrated, votes):
    from vforest.sdk.result import QueryResult, StageTimings

    return QueryResult(hits=(), place=place, confidence=confidence, clusters_visited=(0,), budget_exhausted=False,
                       used_global_only=False, global_only_reason=None, timings=StageTimings(), metric="l1",
                       n_keypoints=10, votes=votes, calibrated=calibrated)


def test_a_calibrated_confidence_is_the_filters_evidence():
    places = ["a", "b", "c", "d"]
    sure, unsure = PlaceFilter(places), PlaceFilter(places)
    s = sure.update_from_result(_result("b", 0.95, True, {"b": 0.6, "a": 0.4}))
    u = unsure.update_from_result(_result("b", 0.30, True, {"b": 0.6, "a": 0.4}))
    assert s.place == "b" and u.place == "b" and s.probability > u.probability
    # from a flat prior, one frame's posterior for the answer is exactly its calibrated probability
    assert s.probability == pytest.approx(0.95)
    # "not sure" (place None) still counts, at its own low confidence, for the place it would have answered
    n = PlaceFilter(places).update_from_result(_result(None, 0.30, True, {"c": 0.7, "a": 0.3}))
    assert n.place == "c" and n.probability == pytest.approx(0.30) and n.raw_place is None


# ------------------------------------------------------------------ evidence exponent (format 1.3)
def _walk_hierarchy(alpha: float = 1.0) -> PlaceHierarchy:
    """Four walks through deck 4: two in the mess, two in the pump room (12 frames each)."""
    ph = _hierarchy([[("4", "mess")] * 12, [("4", "mess")] * 12, [("4", "pump room")] * 12,
                     [("4", "pump room")] * 12], reliability=(0.5, 0.5))
    ph.walk_evidence_exponent = alpha
    return ph


def test_a_tempered_walk_settles_later_on_the_same_evidence():
    ph = _walk_hierarchy()
    full = PlaceFilter.from_hierarchy(ph, evidence_exponent=1.0, stay_probability=0.97)
    tempered = PlaceFilter.from_hierarchy(ph, evidence_exponent=0.5, stay_probability=0.97)
    settled_after = {}
    for name, f in (("full", full), ("tempered", tempered)):
        for k in range(1, 30):
            est = f.update_levels(_votes("4/mess"))
            if est.settled[1]:
                settled_after[name] = k
                break
    assert settled_after["full"] < settled_after["tempered"] < 30


def test_the_bundle_exponent_is_the_default_and_priors_are_not_tempered():
    ph = _walk_hierarchy(alpha=0.3)
    assert PlaceFilter.from_hierarchy(ph).evidence_exponent == pytest.approx(0.3)
    assert PlaceFilter.from_hierarchy(ph, evidence_exponent=0.8).evidence_exponent == pytest.approx(0.8)
    with pytest.raises(ValueError, match="evidence_exponent"):
        PlaceFilter.from_hierarchy(ph, evidence_exponent=0.0)
    # an app prior of 0 still rules a deck out however tempered the image evidence is
    f = PlaceFilter.from_hierarchy(ph)
    est = f.update_levels(_votes("5/mess"), priors={"deck": {"4": 1.0}})
    assert est.levels[0].value == "4" and est.levels[0].probability == pytest.approx(1.0)


def test_fitted_exponent_is_low_when_a_walk_repeats_one_wrong_answer():
    from vforest.builder.hierarchy import EXPONENT_GRID, fit_walk_evidence_exponent

    ph = _walk_hierarchy()
    # each held-out walk's frames all vote for the other area: correlated, wrong evidence
    wrong = [(f"walk{w}", [_votes("4/pump room" if w < 2 else "4/mess")] * 12, [("4/mess" if w < 2 else "4/pump room")] * 12)
             for w in range(4)]
    a_wrong, scores = fit_walk_evidence_exponent(ph, wrong)
    assert a_wrong == min(EXPONENT_GRID) and set(scores) == set(EXPONENT_GRID)
    right = [(f"walk{w}", [_votes("4/mess" if w < 2 else "4/pump room")] * 12, [("4/mess" if w < 2 else "4/pump room")] * 12)
             for w in range(4)]
    assert fit_walk_evidence_exponent(ph, right)[0] == 1.0
    assert fit_walk_evidence_exponent(ph, [])[0] == 1.0  # nothing to fit on: every frame counts


def test_a_filtered_vote_is_weighed_against_the_shares_the_filter_allows():
    # "mess" is common on deck 5, so globally common; on deck 4 every area has two images
    ph = _hierarchy([[("5", "mess")] * 8])
    hint = {"deck": {"4": 1.0}}
    # a deck-4 search whose vote is exactly deck 4's own shares says no more about the area than no vote
    est = PlaceFilter.from_hierarchy(ph, evidence_exponent=1.0).update_levels(
        {"4/mess": 1 / 3, "4/pump room": 1 / 3, "4/stairs": 1 / 3}, priors=hint)
    blank = PlaceFilter.from_hierarchy(ph, evidence_exponent=1.0).update_levels({}, priors=hint)
    assert est.levels[0].value == "4"
    assert dict(est.levels[1].distribution) == pytest.approx(dict(blank.levels[1].distribution))


def test_a_walk_starts_from_the_gallery_place_shares():
    ph = _hierarchy([[("5", "mess")] * 8])  # deck 5's mess: 10 of the 20 images
    f = PlaceFilter.from_hierarchy(ph)
    share = dict(zip(f.places, f.belief))
    assert share["5/mess"] == pytest.approx(10 / 20) and share["4/mess"] == pytest.approx(2 / 20)
    est = f.update_levels({})  # a frame without evidence: the prior still leans to the photographed place
    assert est.place == "5/mess"
    f.reset()
    assert f.belief == pytest.approx(np.array([share[p] for p in f.places]))


def test_where_filters_and_the_place_filter_read_priors_alike():
    from vforest.sdk.filters import FilterCompiler
    from vforest.sdk.smoothing import prior_vectors

    ph = _hierarchy([])
    n = len(ph.image_values)
    compiler = FilterCompiler(ph, [(0, n)], n)
    for weights, expected in (({"4": 3, "5": 1}, [0.75, 0.25]), ({"4": 1e308, "5": 1e308}, [0.5, 0.5]),
                              ({"5": 2.0, "4": 0}, [0.0, 1.0])):
        flt = compiler.compile({"deck": weights})
        np.testing.assert_allclose(flt.level_priors[0], expected)
        np.testing.assert_allclose(prior_vectors(ph, {"deck": weights})[0], expected)
    assert compiler.compile({"deck": {"4": 0, "5": 2.0}}).n_matching == 2 * len(AREAS)  # weight 0 excludes deck 4
    tiny = compiler.compile({"deck": {"4": 5e-324, "5": 1e308}})  # > 0, however small: deck 4 stays in the filter
    assert tiny.n_matching == 4 * len(AREAS) and tiny.level_priors[0][0] > 0
    f = PlaceFilter.from_hierarchy(ph)
    for bad in (0, "", [], np.array([1.0, 2.0])):
        with pytest.raises(PlaceFilterError, match="priors must be a mapping"):
            f.update_levels({}, priors=bad)
    with pytest.raises(PlaceFilterError) as e:
        f.update_levels({}, priors={"deck": {"x" * 100_000: 1.0}})
    assert len(str(e.value)) < 300  # the unknown value is shown cut short
