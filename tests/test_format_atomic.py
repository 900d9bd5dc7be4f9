"""The one atomic writer: orphaned temporary files of dead writers are removed by the next write of
the same target (bundle or build), a live writer's file is left alone, and nothing else renames."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vforest.format import write_bundle
from vforest.format.atomic import atomic_output, remove_stale_temporaries, write_atomic
from vforest.format.testing import make_synthetic_content

ROOT = Path(__file__).resolve().parents[1]


def _writer_child(target: Path, *, die: bool) -> subprocess.Popen:
    """A process inside atomic_output(target) that has written 1 MiB and then dies by SIGKILL or waits."""
    code = textwrap.dedent(f"""
        import os, signal, sys, time
        from vforest.format.atomic import atomic_output
        with atomic_output({str(target)!r}) as f:
            f.write(b"x" * (1 << 20)); f.flush()
            print("ready", flush=True)
            if {die}:
                os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(120)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def _temps(folder: Path, name: str) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.startswith(f".{name}.") and p.name.endswith(".tmp"))


def test_killed_writer_leaves_a_temp_that_the_next_write_removes_but_a_live_one_stays(tmp_path):
    target = tmp_path / "site.vfb"
    dead = _writer_child(target, die=True)
    dead.wait(timeout=30)
    assert dead.returncode == -signal.SIGKILL
    orphan = _temps(tmp_path, target.name)
    assert len(orphan) == 1 and f".{dead.pid}-" in orphan[0].name and orphan[0].stat().st_size == 1 << 20
    live = _writer_child(target, die=False)
    try:
        live_tmp = [p for p in _temps(tmp_path, target.name) if f".{live.pid}-" in p.name]
        assert len(live_tmp) == 1
        write_bundle(target, make_synthetic_content(n_images=20, n_clusters=2, dim=16, seed=1), zstd_level=1)
        left = _temps(tmp_path, target.name)
        assert left == live_tmp  # the dead writer's file is gone, the live writer's is not
        assert target.stat().st_size > 0
    finally:
        live.kill()
        live.wait(timeout=30)
    # now the second writer is dead too: its file goes at the next write
    write_atomic(target, b"next")
    assert _temps(tmp_path, target.name) == [] and target.read_bytes() == b"next"


def test_only_own_targets_and_well_formed_names_are_touched(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    keep = [
        tmp_path / f".other.vfb.{dead.pid}-0123abcd.tmp",  # another target
        tmp_path / f".site.vfb.{dead.pid}.tmp",  # not our naming
        tmp_path / "site.vfb.tmp",
    ]
    gone = tmp_path / f".site.vfb.{dead.pid}-0123abcd.tmp"
    for p in keep + [gone]:
        p.write_bytes(b"x")
    assert remove_stale_temporaries(tmp_path / "site.vfb") == [gone]
    assert all(p.exists() for p in keep)


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "r.json"
    write_atomic(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as f:
            f.write(b"partial")
            raise RuntimeError("boom")
    assert target.read_text() == "old" and _temps(tmp_path, "r.json") == []
    os.umask(umask := os.umask(0o022))
    assert (target.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_a_build_removes_a_dead_builds_orphan(tmp_path, vgg16_gem64):
    import cv2

    import test_sdk_helpers as H
    from vforest.builder.build import BuildConfig, build_bundle

    root = tmp_path / "imgs"
    root.mkdir()
    for i, im in enumerate(H.synthetic_images(8, seed=5)):
        cv2.imwrite(str(root / f"g{i}.jpg"), im)
    out = tmp_path / "site.vfb"
    dead = _writer_child(out, die=True)
    dead.wait(timeout=30)
    assert len(_temps(tmp_path, out.name)) == 1
    cfg = BuildConfig.preset("compact", clusters=2, branching=4, depth=2, max_features=200)
    build_bundle(root, out, model_path=vgg16_gem64[0], config=cfg, progress=False)
    assert out.is_file() and _temps(tmp_path, out.name) == []


def test_every_writer_goes_through_the_one_helper():
    """No other module renames files into place or makes its own temporary files."""
    offenders = []
    for folder in ("sdk", "format", "builder", "viewer"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "atomic.py" or "/fb/" in path.as_posix():
                continue
            text = path.read_text(encoding="utf-8")
            if re.search(r"os\.replace\(|os\.rename\(|mkstemp\(|\.tmp-", text):
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []


def test_the_feature_cache_writes_through_the_helper_and_cleans_its_folder_once(tmp_path):
    """A folder of many entries: each write skips the per-target scan, the cache cleans the folder at start."""
    import numpy as np

    from vforest.builder.extract import Extracted, FeatureCache
    from vforest.format.model import LocalFeatureConfig, ModelDescriptor

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder = tmp_path / "cache"
    folder.mkdir()
    orphan = folder / f".0123abcd.npz.{dead.pid}-0123abcd.tmp"
    orphan.write_bytes(b"x" * 100)
    mine = folder / f".0123abcd.npz.{os.getpid()}-0123abcd.tmp"
    mine.write_bytes(b"y")
    md = ModelDescriptor(architecture="t", weights="w", input_size=64, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0),
                         pooling="gem", output_dim=4, quantization="fp32", onnx_sha256="0" * 64)
    cache = FeatureCache(folder, md, LocalFeatureConfig(), sift=True)
    assert not orphan.exists() and mine.exists()
    image = tmp_path / "a.png"
    image.write_bytes(b"not read")
    cache.put(image, Extracted(0, descriptors=np.ones((3, 128), np.float32), global_raw=np.arange(4, dtype=np.float32)))
    got = cache.get(7, image)
    assert got.index == 7 and got.descriptors.shape == (3, 128) and got.global_raw.tolist() == [0, 1, 2, 3]
    assert sorted(p.name for p in folder.iterdir() if p.suffix == ".tmp") == [mine.name]
