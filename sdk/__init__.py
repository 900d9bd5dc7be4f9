"""vforest on-device runtime: open a bundle, ask "where am I?".

    from vforest.sdk import Index
    with Index.open("site.vfb", threads=2) as index:
        result = index.query("frame.jpg", top_k=5, visit=2)
        print(result.place, result.confidence, result.hits[0].image_id, result.timings["total"])

Needs only numpy, onnxruntime, opencv-python-headless, flatbuffers and zstandard.
Nothing here imports the builder (torch, scikit-learn) or the viewer (rerun).
"""

from __future__ import annotations

from vforest.format.errors import BundleError
from vforest.sdk.features import FeatureConfigError, ImageError
from vforest.sdk.index import (
    METRICS,
    Index,
    IndexClosedError,
    IndexError_,
    MissingModelError,
    ModelMismatchError,
    QueryError,
    QueryTracer,
)
from vforest.sdk.hierarchy import LevelEstimate, PlaceHierarchy
from vforest.sdk.query import QueryFeatures
from vforest.sdk.result import Hit, QueryResult, StageTimings

from vforest.sdk.smoothing import PlaceFilter, PlaceFilterError, SmoothedPlace
from vforest.sdk.verify import VerifyConfigError

__all__ = [
    "Index",
    "QueryFeatures",
    "QueryResult",
    "Hit",
    "StageTimings",
    "QueryTracer",
    "PlaceFilter",
    "SmoothedPlace",
    "LevelEstimate",
    "PlaceHierarchy",
    "METRICS",
    # errors (all subclass ValueError)
    "IndexError_",
    "ImageError",
    "FeatureConfigError",
    "BundleError",
    "ModelMismatchError",
    "MissingModelError",
    "QueryError",
    "IndexClosedError",
    "PlaceFilterError",
    "VerifyConfigError",
]
