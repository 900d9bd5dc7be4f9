"""The public API a newcomer can guess: entry points exported, one keyword per concept."""

from __future__ import annotations

import inspect


def test_builder_exports_its_entry_points():
    import vforest.builder as B

    for name in ("build_bundle", "BuildConfig", "export_model", "evaluate_bundle", "evaluate_searches", "load_dataset"):
        assert callable(getattr(B, name)), name
    assert set(B.__all__) <= set(dir(B))


def test_query_arguments_after_the_image_are_keyword_only():
    from vforest.sdk import Index

    for method in (Index.query, Index.search):
        params = list(inspect.signature(method).parameters.values())[2:]
        assert params and all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params), method
        names = {p.name for p in params}
        assert "visit" in names and "clusters" not in names and "strategy" not in names
