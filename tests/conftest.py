"""Shared fixtures: where the shared datasets live, and skipping when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# One thread per math library in the test process and the commands it starts: the suite runs on 2 shared
# cores, where OpenMP / BLAS workers spin-waiting against each other (and against the tests' own threads
# and processes) made torch and numpy several times slower.  Set before numpy or torch is imported; an
# explicit value in the environment wins.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    env = os.environ.get("VFOREST_DATA")
    if env:
        return Path(env)
    return PROJECT_ROOT.parent / "shared" / "datasets"


def dataset_dir(name: str) -> Path:
    path = data_root() / name
    if not path.is_dir():
        pytest.skip(f"dataset {name!r} not found at {path} (set VFOREST_DATA or place ../shared/datasets beside the project)")
    return path


@pytest.fixture(scope="session")
def ukbench_dir() -> Path:
    return dataset_dir("ukbench_subset")


@pytest.fixture(scope="session")
def ie_tower_dir() -> Path:
    return dataset_dir("ie_tower")


@pytest.fixture(scope="session")
def corridor_dir() -> Path:
    return dataset_dir("vprbench_corridor")


@pytest.fixture(scope="session")
def vgg16_gem64(tmp_path_factory):
    """A real random-init VGG16 (GeM, 64 px input, fp32), exported once per test session by the
    builder's export_model: ``(onnx path, ModelDescriptor)``.  Several test files share it (an
    export costs about 5 s of CPU)."""
    from vforest.builder.export import export_model

    out = tmp_path_factory.mktemp("vgg16_gem64") / "vgg16_rand64.onnx"
    res = export_model("vgg16", out, random_init_seed=0, pooling="gem", input_size=64, quantize=False, evaluate=False)
    return out, res.model
