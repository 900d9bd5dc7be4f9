"""vforest offline builder: images + metadata -> bundle (heavy dependencies are fine here).

    from vforest.builder import BuildConfig, build_bundle, export_model, evaluate_bundle
    export_model("efficientnet-lite0", "model.onnx", calibration_images="IMAGES/")
    report = build_bundle("IMAGES/", "site.vfb", metadata_csv="IMAGES/places.csv", model_path="model.onnx",
                          config=BuildConfig(clusters=10))

Entry points are imported on first use, so ``import vforest.builder`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "BuildConfig": "vforest.builder.build",
    "BuildReport": "vforest.builder.build",
    "build_bundle": "vforest.builder.build",
    "export_model": "vforest.builder.export",
    "ExportError": "vforest.builder.export",
    "evaluate_bundle": "vforest.builder.evaluation",
    "evaluate_searches": "vforest.builder.evaluation",
    "EvalError": "vforest.builder.evaluation",
    "load_dataset": "vforest.builder.datasets",
    "Dataset": "vforest.builder.datasets",
    "BuildError": "vforest.builder.errors",
    "MetadataError": "vforest.builder.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vforest.builder' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
