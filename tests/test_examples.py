"""The README's first command and the examples, run as written (real export, build, queries, .rrd)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_example(*args: str, cwd: Path, timeout: int = 600) -> str:
    proc = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc.stdout


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    """Exactly what the README's first command runs after setup: `python examples/quickstart.py`.

    Run from a scratch folder so its default output folder `out/quickstart` lands there."""
    cwd = tmp_path_factory.mktemp("readme")
    out = run_example(str(EXAMPLES / "quickstart.py"), cwd=cwd)
    return cwd, out


def test_readme_first_command_builds_and_answers(quickstart):
    cwd, out = quickstart
    bundle = cwd / "out" / "quickstart" / "sample.vfb"
    assert bundle.is_file() and (cwd / "out" / "quickstart" / "efficientnet-lite0-int8.onnx").is_file()
    assert "[1/3] exported efficientnet-lite0" in out and "int8" in out and "[2/3] built" in out
    answers = re.findall(r"you are here: (\S+)\s.*?(OK |MISS) truth (\S+)", out)
    assert len(answers) == 16  # every held-back frame gets an answer
    for said, verdict, truth in answers:
        assert (verdict == "OK ") == (said == truth)
    m = re.search(r"(\d+)/16 queries answered with the right place", out)
    assert m, out
    # Six places: chance is 1/6.  Real ImageNet features + SIFT must do far better.
    assert int(m.group(1)) >= 8, out

    from vforest.format import open_bundle

    with open_bundle(bundle) as b:
        b.verify()
        assert b.n_images == 81 and b.n_clusters == 3
        assert b.model.architecture == "efficientnet-lite0" and not b.model.is_random_init
        assert b.onnx_model_bytes() is not None  # self-contained


def test_handheld_app_smooths_a_walk(quickstart):
    cwd, _ = quickstart
    out = run_example(str(EXAMPLES / "handheld_app.py"), "--bundle", "out/quickstart/sample.vfb", "--budget-ms", "500",
                      cwd=cwd)
    rows = [line for line in out.splitlines() if re.match(r"^(glitch\()?\S+\.jpg\)?\s", line)]
    assert len(rows) == 17  # 16 frames + the injected glitch
    m = re.search(r"raw single-frame answers right: (\d+)/17; smoothed: (\d+)/17", out)
    assert m, out
    assert int(m.group(2)) >= 6
    fps = re.search(r"([\d.]+) frames per second", out)
    assert fps and float(fps.group(1)) > 0, out
    unsure = re.search(r"'not sure' frames \(confidence below 0.5; .*\): (\d+)/17", out)
    assert unsure, out
    assert int(unsure.group(1)) == sum("not sure (" in ln for ln in rows)


def test_handheld_app_builds_the_fast_orb_sample_by_default(quickstart):
    cwd, _ = quickstart  # reuses the quickstart's exported model; builds out/quickstart/sample_orb.vfb
    out = run_example(str(EXAMPLES / "handheld_app.py"), "--budget-ms", "500", cwd=cwd)
    assert "sample_orb.vfb: orb local features" in out, out
    m = re.search(r"raw single-frame answers right: (\d+)/17; smoothed: (\d+)/17", out)
    assert m and int(m.group(2)) >= 6, out
    assert re.search(r"[\d.]+ frames per second", out), out
    # the walk model on look-alike floors: unknown floor first, settled on floor4 once the hint arrives
    walk = out.split("walk model (", 1)[1].splitlines()[2:]
    assert len(walk) == 6 and all(ln.startswith("  f04_hallway_") for ln in walk), walk
    assert "floor unknown" in walk[0]
    assert "<- hint" in walk[3] and all("hallway, floor4" in ln for ln in walk[3:])


def test_trace_debugging_writes_a_recording_that_explains_misses(quickstart):
    cwd, _ = quickstart
    out = run_example(str(EXAMPLES / "trace_debugging.py"), "--bundle", "out/quickstart/sample.vfb", "-o", "why.rrd",
                      cwd=cwd)
    rrd = cwd / "why.rrd"
    assert rrd.is_file() and "16 queries" in out
    n_wrong = int(re.search(r"(\d+) wrong answers", out).group(1))
    assert len(re.findall(r"said .*?, truth ", out)) == n_wrong
    # each miss gets one cause, and a right top hit is not blamed on scoring
    assert len(re.findall(r"\((routing|scoring|verification and fusion)\)", out)) == n_wrong
    assert "ranked 1 (scoring)" not in out

    import rerun as rr

    paths = {str(chunk.entity_path) for chunk in rr.chunk.RrdReader(str(rrd)).stream().to_chunks()}
    # the query view, the ground-truth verdicts and real thumbnails of the hits (image_root resolved)
    assert {"/query/image", "/query/image/keypoints", "/query/centroid_similarity", "/metrics/correct",
            "/query/hits/0/thumbnail"} <= paths, sorted(paths)
