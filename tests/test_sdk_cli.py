"""`vforest query` and the runtime's dependency promise (no torch / sklearn / scipy / rerun)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import test_sdk_helpers as H
from vforest.format import write_bundle
from vforest.sdk import query_cli
from vforest.sdk.cli import main as vforest_main

BLOCKED = ["torch", "torchvision", "sklearn", "scipy", "rerun", "matplotlib", "onnx", "onnxscript",
           "vforest.builder", "vforest.viewer"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small real bundle (synthetic textured images, 3 clusters) and its query images on disk."""
    import cv2

    d = tmp_path_factory.mktemp("sdkcli")
    imgs = H.synthetic_images(16, seed=3)
    paths = []
    for i, im in enumerate(imgs):
        p = d / f"img{i:02d}.png"
        cv2.imwrite(str(p), im)
        paths.append(str(p))
    ids = [f"img{i:02d}" for i in range(len(imgs))]
    places = [f"room{i // 4}" for i in range(len(imgs))]
    content = H.build_content(paths, ids, places, k=3)
    bundle = d / "small.vfb"
    write_bundle(bundle, content, zstd_level=3)
    grey = d / "grey.png"
    cv2.imwrite(str(grey), np.full((120, 160), 90, np.uint8))
    return {"dir": d, "bundle": str(bundle), "images": paths, "ids": ids, "places": places, "grey": str(grey)}


def test_cli_text(small, capsys):
    rc = query_cli.main([small["bundle"], small["images"][5], small["grey"], "--top-k", "3", "--visit", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"you are here: {small['places'][5]}" in out
    assert small["ids"][5] in out and "timings ms:" in out and "total" in out
    assert "global descriptor only" in out  # the flat grey image


def test_cli_json_and_dispatch(small, capsys):
    rc = vforest_main(["query", small["bundle"], small["images"][0], small["images"][9], "--json",
                       "--budget-ms", "60000", "--top-k", "2"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and len(doc["results"]) == 2
    r0, r1 = doc["results"]
    assert r0["hits"][0]["image_id"] == small["ids"][0] and r1["place"] == small["places"][9]
    assert r0["budget_ms"] == 60000 and not r0["budget_exhausted"] and len(r0["hits"]) == 2
    assert set(r0["timings_ms"]) >= {"decode_resize", "cnn", "local_features", "routing", "descent", "scoring", "merge", "total"}


def test_cli_errors(small, tmp_path, capsys):
    bad = tmp_path / "bad.jpg"
    bad.write_text("no")
    rc = query_cli.main([small["bundle"], str(bad), small["images"][1]])
    cap = capsys.readouterr()
    assert rc == 1 and "cannot decode image" in cap.err and "you are here" in cap.out
    rc = query_cli.main([str(tmp_path / "missing.vfb"), small["images"][1]])
    assert rc == 2 and capsys.readouterr().err.strip() == f"vforest query: error: {tmp_path / 'missing.vfb'}: no such file"
    other = tmp_path / "other.onnx"
    other.write_bytes(H.tiny_onnx_model(seed=7))
    rc = query_cli.main([small["bundle"], small["images"][1], "--model", str(other)])
    assert rc == 2 and "not the model this bundle was built with" in capsys.readouterr().err
    rc = query_cli.main([small["bundle"], small["images"][1], "--visit", "0"])
    assert rc == 2 and "visit must be a positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        query_cli.main([small["bundle"]])  # no image


def test_cli_trace(small, tmp_path, capsys):
    pytest.importorskip("rerun")
    import vforest.viewer  # noqa: F401  (with rerun installed, the viewer must import: a failure here is a bug)
    from rrd_recording import Recording, one

    rrd = tmp_path / "q.rrd"
    rc = query_cli.main([small["bundle"], small["images"][2], small["grey"], "--trace", str(rrd)])
    assert rc == 0, capsys.readouterr()
    rec = Recording(rrd)
    assert [r.application_id for r in rec.recordings] == ["vforest-query"]
    assert {"/query/image", "/query/prediction", "/query/hits_table", "/timings_ms", "/summary"} <= rec.entities
    assert sorted(rec.values("query/image", "EncodedImage:blob")) == [0, 1]  # one entry per query image
    pred = {k: one(v) for k, v in rec.values("query/prediction", "TextDocument:text").items()}
    assert sorted(pred) == [0, 1] and f"# {small['places'][2]}" in pred[0]
    summary = [c for t, c in rec.rows["/summary"] if not t][0]
    assert "queries: 2" in one(summary["TextDocument:text"])


_BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys
    BLOCKED = {blocked!r}

    class _Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            for b in BLOCKED:
                if name == b or name.startswith(b + "."):
                    raise ImportError(f"{{name}} is blocked: the runtime must not need it")
            return None

    sys.meta_path.insert(0, _Block())
    """
)

_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    try:
        import torch
        sys.exit("blocker not active")
    except ImportError:
        pass
    from vforest.sdk import Index
    from vforest.sdk import query_cli
    bundle, img, grey = sys.argv[1:4]
    with Index.open(bundle, threads=1) as idx:
        r = idx.query(img, top_k=3, visit=2)
        g = idx.query(np.full((64, 64), 100, np.uint8))
        b = idx.query(img, budget_ms=60000)
        rs = idx.query_batch([img, grey], workers=2)
    rc = query_cli.main([bundle, img, "--json"])
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "sklearn", "scipy", "rerun", "matplotlib", "onnx")
                    or m.startswith(("vforest.builder", "vforest.viewer")))
    print("RESULT " + json.dumps({"top": r.hits[0].image_id, "place": r.place, "global": g.used_global_only,
                                   "budget": b.budget_exhausted, "batch": len(rs), "rc": rc, "loaded": loaded}))
    """
)


def test_runtime_runs_without_builder_dependencies(small, tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_BLOCKER.format(blocked=BLOCKED))
    script = tmp_path / "run_query.py"
    script.write_text(_SCRIPT)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(site) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, str(script), small["bundle"], small["images"][6], small["grey"]],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout[-2000:]
    res = json.loads(line[-1][len("RESULT "):])
    assert res["top"] == small["ids"][6] and res["place"] == small["places"][6]
    assert res["global"] is True and res["budget"] is False and res["batch"] == 2 and res["rc"] == 0
    assert res["loaded"] == []


def test_trace_without_viewer_says_how_to_install(small, tmp_path):
    """--trace when vforest.viewer / rerun cannot be imported: a clear install hint, exit 2."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_BLOCKER.format(blocked=BLOCKED))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(site)
    proc = subprocess.run(
        [sys.executable, "-m", "vforest.sdk.cli", "query", small["bundle"], small["images"][0], "--trace",
         str(tmp_path / "q.rrd")],
        env=env, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "vforest[viewer]" in proc.stderr
    assert "Traceback" not in proc.stderr


# --- Ctrl-C at the process entry point -------------------------------------------------------------
# A real SIGINT, raised by the process itself at a chosen point, so the outcome does not hang on timing.

_INTERRUPT_SCRIPT = textwrap.dedent('''
    import os, signal, sys, time, types
    sys.path.insert(0, sys.argv[1])
    from vforest.sdk import cli
    cli.COMMANDS["selfstop"] = ("selfstop_cmd", "test command", "")
    sys.argv = ["vforest", "selfstop", sys.argv[2]]
    cli.run()
''')

_SELFSTOP_MODULE = textwrap.dedent('''
    import os, signal, sys, time
    MODE = sys.argv[-1]

    def _sigint_now():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # the handler raises KeyboardInterrupt long before this ends

    if MODE == "during-import":
        _sigint_now()
    if MODE == "extension-init":
        # what a pybind11 extension does when Ctrl-C lands in its initialisation
        try:
            _sigint_now()
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None

    def main(args):
        if MODE == "during-run":
            try:
                _sigint_now()
            finally:
                open(os.environ["SELFSTOP_CLEANED"], "w").close()
        if MODE == "wrapped":
            try:
                _sigint_now()
            except KeyboardInterrupt:
                raise OSError("a library turned Ctrl-C into this") from None
        return 0
''')


@pytest.mark.parametrize("mode", ["during-import", "extension-init", "during-run", "wrapped"])
def test_interrupted_command_says_so_and_dies_by_sigint(tmp_path, mode):
    import signal

    (tmp_path / "selfstop_cmd.py").write_text(_SELFSTOP_MODULE)
    script = tmp_path / "entry.py"
    script.write_text(_INTERRUPT_SCRIPT)
    cleaned = tmp_path / "cleaned"
    env = dict(os.environ, SELFSTOP_CLEANED=str(cleaned))
    proc = subprocess.run([sys.executable, str(script), str(tmp_path), mode], capture_output=True, env=env, timeout=60)
    err = proc.stderr.decode()
    # killed by SIGINT after shutdown: a calling shell sees $? = 130 and stops its own loop too
    assert proc.returncode == -signal.SIGINT, (proc.returncode, err)
    assert err.strip().splitlines() == ["vforest selfstop: interrupted"], err  # no traceback, no "missing dependency"
    if mode == "during-run":
        assert cleaned.exists()  # `finally` blocks ran before the process ended


def test_main_in_process_returns_130_when_interrupted(tmp_path, monkeypatch, capsys):
    from vforest.sdk import cli

    def interrupted(args):
        raise KeyboardInterrupt

    module = type(sys)("fake_interrupted")
    module.main = interrupted
    monkeypatch.setitem(sys.modules, "fake_interrupted", module)
    monkeypatch.setitem(cli.COMMANDS, "stopme", ("fake_interrupted", "", ""))
    assert cli.main(["stopme"]) == 130
    assert "vforest stopme: interrupted" in capsys.readouterr().err


def test_an_uncalibrated_confidence_is_printed_as_a_vote_share(tmp_path):
    """Only a calibrated confidence is a probability; a bundle without a fitted one gets the vote share, labelled."""
    import dataclasses

    from vforest.format import write_bundle
    from vforest.format.testing import make_queryable_content, query_image
    from vforest.sdk import Index
    from vforest.sdk.query_cli import format_result

    p = tmp_path / "plain.vfb"
    write_bundle(p, make_queryable_content(n_images=12, n_clusters=2, dim=8, seed=2, branching=4, depth=3,
                                           words_per_image=20), zstd_level=3)
    with Index.open(p) as idx:
        res = idx.query(query_image(7))
    assert not res.calibrated
    assert f"(vote share {res.confidence:.2f}, not calibrated)" in format_result("q.png", res)
    calibrated = dataclasses.replace(res, calibrated=True)
    assert f"(confidence {res.confidence:.2f})" in format_result("q.png", calibrated)


def test_a_closed_stdout_is_an_error_not_lost_output_and_a_closed_pipe_is_quiet(tmp_path):
    import shlex
    import subprocess
    import sys

    cli = f"{shlex.quote(sys.executable)} -m vforest.sdk.cli"
    closed = subprocess.run(["sh", "-c", f"exec >&-; {cli} --help"], capture_output=True, text=True, timeout=120)
    assert closed.returncode == 2 and closed.stderr.strip() == "vforest: error: standard output is closed"
    # stdout is a pipe whose reader is already gone: no 'Broken pipe' error, no traceback, status 141
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        piped = subprocess.run([sys.executable, "-m", "vforest.sdk.cli", "--help"], stdout=write_end,
                               stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert piped.returncode == 141 and piped.stderr == "", piped.stderr
