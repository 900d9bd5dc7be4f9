"""`vforest trace` / `view` / `query --trace` robustness: a recording replaces its target only when it is
complete and the command succeeded (the atomic writer's temporary file otherwise, then removed); bad options
and bad recordings give one stderr line.  The CLI runs as a subprocess; recordings are read back with
Rerun's own reader."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

rr = pytest.importorskip("rerun")

import test_sdk_helpers as H  # noqa: E402
from rrd_recording import Recording  # noqa: E402
from vforest.format import write_bundle  # noqa: E402
from vforest.viewer import QueryTracer, TraceError  # noqa: E402
from vforest.viewer import blueprints as bp  # noqa: E402


@pytest.fixture(scope="module")
def w(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer_cli")
    imgs = H.synthetic_images(8, seed=9)
    content = H.build_content(imgs, [f"img{i}" for i in range(8)], [f"room{i // 4}" for i in range(8)], k=2)
    bundle = d / "b.vfb"
    write_bundle(bundle, content, zstd_level=3)
    cv2.imwrite(str(d / "q.png"), imgs[1])
    cv2.imwrite(str(d / "q2.png"), imgs[5])
    good = d / "good.rrd"
    r = _vforest(["trace", bundle, "q.png", "q2.png", "-o", good], d)
    assert r.returncode == 0, r.stderr
    return {"d": d, "bundle": bundle, "good": good}


def _vforest(args, cwd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vforest.sdk.cli", *map(str, args)], cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=300, **kw)


def _env() -> dict:
    env = dict(os.environ)
    for var in ("VFOREST_TRACEBACK", "RUST_LOG"):
        env.pop(var, None)
    return env


def _temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp"))


def _one_line(r: subprocess.CompletedProcess) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "\x1b" not in r.stderr
    return lines[0]


def test_a_successful_trace_reads_back(w):
    out = w["d"] / "ok.rrd"
    r = _vforest(["trace", w["bundle"], "q.png", "q2.png", "-o", out], w["d"])
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert f"wrote {out}: 2 queries" in r.stdout and "KiB per query" in r.stdout
    rec = Recording(out)
    assert [e.application_id for e in rec.recordings] == ["vforest-query"]
    assert sorted(rec.values(bp.Q_LOG, "TextLog:text")) == [0, 1]  # one log line per query
    assert _temporaries(w["d"]) == []


@pytest.mark.parametrize("option,message", [
    (["--visit", "0"], "vforest trace: error: --visit must be a positive integer, got 0"),
    (["--budget-ms", "nan"], "vforest trace: error: --budget-ms must be a positive number of milliseconds, got nan"),
    (["--top-k", "0"], "vforest trace: error: --top-k must be a positive integer, got 0"),
])
def test_a_bad_option_is_one_line_and_the_old_recording_survives(w, option, message):
    before = w["good"].read_bytes()
    r = _vforest(["trace", w["bundle"], "q.png", "q2.png", "-o", w["good"], *option], w["d"])
    assert r.returncode == 2
    assert _one_line(r) == message  # once, not once per image
    assert "wrote" not in r.stdout and "per query" not in r.stdout
    assert w["good"].read_bytes() == before
    assert _temporaries(w["d"]) == []


def test_no_query_traced_writes_nothing(w):
    before = w["good"].read_bytes()
    r = _vforest(["trace", w["bundle"], "missing.png", "-o", w["good"]], w["d"])
    assert r.returncode == 2
    assert _one_line(r).startswith("missing.png: error: ")
    assert "wrote" not in r.stdout and "per query" not in r.stdout
    assert w["good"].read_bytes() == before
    fresh = w["d"] / "fresh.rrd"
    r = _vforest(["trace", w["bundle"], "missing.png", "-o", fresh], w["d"])
    assert r.returncode == 2 and not fresh.exists()
    assert _temporaries(w["d"]) == []


def test_some_images_failing_still_writes_the_others(w):
    out = w["d"] / "part.rrd"
    r = _vforest(["trace", w["bundle"], "missing.png", "q.png", "-o", out], w["d"])
    assert r.returncode == 1
    assert _one_line(r).startswith("missing.png: error: ")
    assert f"wrote {out}: 1 query," in r.stdout
    assert sorted(Recording(out).values(bp.Q_LOG, "TextLog:text")) == [0]


def test_a_failed_query_trace_leaves_no_file(w):
    out = w["d"] / "q5.rrd"
    r = _vforest(["query", w["bundle"], "q.png", "--trace", out, "--budget-ms", "0"], w["d"])
    assert r.returncode == 2
    assert "budget_ms must be a positive number" in _one_line(r)
    assert not out.exists()
    assert _temporaries(w["d"]) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and /dev/full are Linux's")
@pytest.mark.parametrize("target,message", [("/proc/q.rrd", "cannot write trace /proc/q.rrd"),
                                            ("/dev/full", "cannot write /dev/full: it is not a regular file")])
def test_an_unwritable_trace_fails_before_rerun_starts(w, target, message):
    r = _vforest(["query", w["bundle"], "q.png", "--trace", target], w["d"])
    assert r.returncode == 2
    line = _one_line(r)  # no rerun log line ("Dropping data in MemorySink")
    assert line.startswith("vforest query: error: ") and message in line


def test_view_of_a_truncated_recording_is_one_line(w):
    cut = w["d"] / "tr1.rrd"
    data = w["good"].read_bytes()
    assert len(data) > 100_000
    cut.write_bytes(data[:100_000])
    r = _vforest(["view", "--no-spawn", cut], w["d"])
    assert r.returncode == 2
    line = _one_line(r)  # no RerunWarning lines before it
    assert line.startswith("vforest view: error: cannot read recording") and "truncated" in line


def test_view_of_a_recording_without_footer_is_not_a_valid_one(w):
    # whole messages but no footer: what a writer killed mid-stream leaves
    path = w["d"] / "nofooter.rrd"
    rec = rr.RecordingStream("vforest-query")
    rec.save(str(path), write_footer=False)
    rec.set_time("query", sequence=0)
    rec.log("log", rr.TextLog("hello"))
    rec.disconnect()
    r = _vforest(["view", "--no-spawn", path], w["d"])
    assert r.returncode == 2
    line = _one_line(r)
    assert "truncated or incomplete" in line and "entities" not in r.stdout


def test_sigterm_during_trace_leaves_the_target_and_no_temporary(w):
    before = w["good"].read_bytes()
    images = ["q.png", "q2.png"] * 400
    proc = subprocess.Popen([sys.executable, "-m", "vforest.sdk.cli", "trace", str(w["bundle"]), *images,
                             "-o", str(w["good"])], cwd=w["d"], env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not _temporaries(w["d"]) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _temporaries(w["d"]), "the trace never started its recording"
        time.sleep(0.3)  # a few queries logged
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGTERM, err
    assert "Traceback" not in err
    assert w["good"].read_bytes() == before
    assert _temporaries(w["d"]) == []


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="the recording pump needs os.mkfifo (POSIX)")
def test_a_failed_write_is_one_error_not_a_hang(w):
    """rerun 0.41's own file sink blocks forever once a write fails; the recording's pump reports it instead.
    A file-size limit below the recording's size makes every write past it fail, as a full disk does."""
    import resource

    target = w["d"] / "limited.rrd"
    target.write_bytes(b"the previous trace")
    limit = w["good"].stat().st_size // 2

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run([sys.executable, "-m", "vforest.sdk.cli", "trace", str(w["bundle"]), "q.png", "q2.png",
                        "-o", str(target)], cwd=w["d"], env=_env(), capture_output=True, text=True, timeout=120,
                       preexec_fn=limit_file_size)
    line = _one_line(r)
    assert r.returncode != 0 and "File too large" in line and "limited.rrd" in line, line
    assert target.read_bytes() == b"the previous trace"
    assert _temporaries(w["d"]) == []  # neither the staged file nor the pipe is left


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="the recording pump needs os.mkfifo (POSIX)")
def test_no_file_descriptors_left_is_one_error_at_once(w, tmp_path):
    """Whichever descriptor runs out (the staged file, the pipe's ends, rerun's own), the tracer fails at once."""
    code = ("import resource, sys, time\n"
            "from vforest.viewer import QueryTracer, TraceError\n"
            "import rerun\n"
            "hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]\n"
            "slowest, refusals = 0.0, set()\n"
            "for limit in range(12, 28):\n"
            "    resource.setrlimit(resource.RLIMIT_NOFILE, (limit, hard))\n"
            "    tracers = []\n"
            "    try:\n"
            "        for i in range(30):\n"
            "            t0 = time.time()\n"
            "            tracers.append(QueryTracer(f'{sys.argv[1]}/{limit}-{i}.rrd'))\n"
            "    except TraceError as exc:\n"
            "        slowest = max(slowest, time.time() - t0)\n"
            "        refusals.add('Too many open files' in str(exc))\n"
            "    resource.setrlimit(resource.RLIMIT_NOFILE, (4096, hard))\n"
            "    for tr in tracers:\n"
            "        tr.close(success=False)\n"
            "print('SLOWEST', round(slowest, 1), 'REFUSALS', sorted(refusals))\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "REFUSALS [True]" in r.stdout, r.stdout + r.stderr[-1500:]
    assert float(r.stdout.split()[1]) < 10, r.stdout  # it waited 60 s for a pipe end that could not open
    assert _temporaries(tmp_path) == []


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="the recording pump needs os.mkfifo (POSIX)")
def test_a_killed_tracer_leaves_orphans_the_next_trace_of_its_target_removes(w, tmp_path):
    target = tmp_path / "walk.rrd"
    code = ("import sys, time, cv2\n"
            "from vforest.viewer import QueryTracer\n"
            "tr = QueryTracer(sys.argv[1])\n"
            "tr.log_query(cv2.imread(sys.argv[2]), None)\n"
            "print('ready', flush=True)\n"
            "time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(target), str(w["d"] / "q.png")], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()[-1500:]
        proc.kill()
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    orphans = _temporaries(tmp_path)
    assert len(orphans) == 2 and any(stat.S_ISFIFO((tmp_path / o).lstat().st_mode) for o in orphans), orphans
    with QueryTracer(target) as tr:
        tr.log_query(cv2.imread(str(w["d"] / "q.png")), None)
    assert _temporaries(tmp_path) == [] and Recording(target).recordings


# ---- the tracer API the CLIs use -----------------------------------------------------------
def test_a_tracer_commits_on_close_and_discards_on_failure(tmp_path, w):
    target = tmp_path / "t.rrd"
    target.write_bytes(w["good"].read_bytes())
    before = target.read_bytes()
    img = cv2.imread(str(w["d"] / "q.png"))
    with pytest.raises(RuntimeError, match="boom"):
        with QueryTracer(target) as tr:
            tr.log_query(img, None)
            raise RuntimeError("boom")
    assert target.read_bytes() == before and _temporaries(tmp_path) == []
    tr = QueryTracer(target)
    tr.log_query(img, None)
    tr.close(success=False)
    tr.close()  # the first close decided
    assert target.read_bytes() == before and _temporaries(tmp_path) == []
    tr = QueryTracer(tmp_path / "never_closed.rrd")
    tr.log_query(img, None)
    del tr  # never closed: not known complete, so no file
    assert not (tmp_path / "never_closed.rrd").exists() and _temporaries(tmp_path) == []
    with QueryTracer(target) as tr:
        tr.log_query(img, None)
    assert target.read_bytes() != before and _temporaries(tmp_path) == []
    assert [e.application_id for e in Recording(target).recordings] == ["vforest-query"]
    with pytest.raises(TraceError, match="not a regular file|directory"):
        QueryTracer(tmp_path)


def test_a_rename_that_fails_is_a_trace_error(tmp_path, w):
    target = tmp_path / "t.rrd"
    tr = QueryTracer(target)
    tr.log_query(cv2.imread(str(w["d"] / "q.png")), None)
    target.mkdir()  # something made a folder where the trace goes, while it was recording
    (target / "keep").write_text("x")
    with pytest.raises(TraceError, match="t.rrd was left as it was"):
        tr.close()
    assert (target / "keep").read_text() == "x" and _temporaries(tmp_path) == []
