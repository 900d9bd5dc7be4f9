"""What a model must be to load: a plain feed-forward CNN (no loops, branches or value-shaped outputs),
readable metadata, and a bounded thread count.  Each refusal is the project's ValueError with one line,
raised before any onnxruntime session is created; real models on disk, real sessions, real bundles."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from vforest.format.model import ModelDescriptor  # noqa: E402
from vforest.format.testing import make_queryable_content, tiny_onnx_model  # noqa: E402
from vforest.sdk.cnn import (  # noqa: E402
    CnnError,
    GlobalDescriber,
    ModelMismatchError,
    ModelOperatorError,
    read_model_descriptor,
)
from vforest.sdk.onnx_scan import find_refused_operator, model_operators  # noqa: E402
from vforest.sdk.query import shown  # noqa: E402

SIZE, DIM = 32, 32  # format.testing.tiny_onnx_model's defaults
REFUSED = "which a vforest model may not contain (allowed: plain feed-forward CNN operators)"


def _descriptor(data: bytes) -> ModelDescriptor:
    return ModelDescriptor("tiny", "random-init:seed=0", SIZE, (127.0,) * 3, (128.0,) * 3, "mac", DIM, "fp32",
                           hashlib.sha256(data).hexdigest())


def _with_metadata(data: bytes, text: str) -> bytes:
    m = onnx.load_from_string(data)
    e = m.metadata_props.add()
    e.key, e.value = "vforest.model", text
    return m.SerializeToString()


def _tiny_plus(nodes: list, initializers: list = ()) -> bytes:
    """The tiny test CNN whose output is ``feat`` plus whatever ``nodes`` make of the image (as ``extra``)."""
    m = onnx.load_from_string(tiny_onnx_model(input_size=SIZE, output_dim=DIM))
    g = m.graph
    g.node[-1].output[0] = "feat"
    g.node.extend(nodes + [helper.make_node("Add", ["feat", "extra"], ["descriptor"])])
    g.initializer.extend(initializers)
    data = m.SerializeToString()
    return _with_metadata(data, json.dumps({k: v for k, v in dataclasses.asdict(_descriptor(data)).items()
                                            if k != "onnx_sha256"}))


def loop_model(trips: int = 10**15) -> bytes:
    """The audit's model: a Loop of ``trips`` iterations adding 1 to a scalar, added to the descriptor
    (as /tmp/audit_hostile/mkloop.py builds it); onnxruntime would run it for ever."""
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]), helper.make_node("Add", ["acc_in", "one"], ["acc_out"])],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []), helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("acc_in", TensorProto.FLOAT, [])],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []), helper.make_tensor_value_info("acc_out", TensorProto.FLOAT, [])],
        initializer=[numpy_helper.from_array(np.array(1.0, np.float32), "one")])
    return _tiny_plus(
        [helper.make_node("ReduceMean", ["image"], ["s0"], keepdims=0),
         helper.make_node("Loop", ["M", "cond", "s0"], ["extra"], body=body)],
        [numpy_helper.from_array(np.array(trips, np.int64), "M"), numpy_helper.from_array(np.array(True), "cond")])


def value_shaped_model() -> bytes:
    """A ConstantOfShape sized by the image's shape, known only at run time."""
    return _tiny_plus([helper.make_node("Shape", ["image"], ["shape"]),
                       helper.make_node("ConstantOfShape", ["shape"], ["zeros"]),
                       helper.make_node("ReduceMean", ["zeros"], ["extra"], keepdims=0)])


def _all_loads(data: bytes, tmp_path) -> list:
    path = tmp_path / "m.onnx"
    path.write_bytes(data)
    return [lambda: GlobalDescriber(data, _descriptor(data)), lambda: GlobalDescriber(path, _descriptor(data)),
            lambda: read_model_descriptor(path), lambda: GlobalDescriber.from_model_file(path)]


def _bundle(tmp_path, onnx_bytes: bytes):
    from vforest.format import write_bundle

    c = make_queryable_content(n_images=12, n_clusters=2, dim=DIM // 2)
    c = dataclasses.replace(c, onnx_model=onnx_bytes,
                            model=dataclasses.replace(c.model, onnx_sha256=hashlib.sha256(onnx_bytes).hexdigest()))
    path = tmp_path / "site.vfb"
    write_bundle(path, c, zstd_level=1)
    return path


def test_a_loop_is_refused_before_onnxruntime_sees_it(tmp_path):
    import onnxruntime as ort

    from vforest.sdk import Index

    data = loop_model()
    ort.InferenceSession(data, providers=["CPUExecutionProvider"])  # onnxruntime itself would load it
    for load in _all_loads(data, tmp_path):
        with pytest.raises(ModelOperatorError) as ei:
            load()
        assert str(ei.value) == f"the model uses operator 'Loop', {REFUSED}"
    with pytest.raises(ModelOperatorError, match="operator 'Loop'"):  # embedded in a bundle whose sha256 matches
        Index.open(_bundle(tmp_path, data))


def test_a_loop_in_a_repeated_graph_field_is_refused():
    """protobuf merges a message field given twice: a second ``graph`` adds its nodes to the first."""
    loop = onnx.load_from_string(loop_model())
    extra = onnx.ModelProto()
    extra.graph.node.extend(n for n in loop.graph.node if n.op_type == "Loop")
    data = tiny_onnx_model(input_size=SIZE, output_dim=DIM) + extra.SerializeToString()
    assert [n.op_type for n in onnx.load_from_string(data).graph.node][-1] == "Loop"
    with pytest.raises(ModelOperatorError, match="operator 'Loop'"):
        read_model_descriptor(data)


def test_a_value_shaped_operator_is_refused(tmp_path):
    data = value_shaped_model()
    for load in _all_loads(data, tmp_path):
        with pytest.raises(ModelOperatorError, match=r"^the model uses operator 'ConstantOfShape' with a shape that is "
                                                     r"not a constant of the model, which a vforest model may not contain"):
            load()


@pytest.mark.parametrize("nodes,initializers,expected", [
    ([helper.make_node("Shape", ["image"], ["s"]), helper.make_node("Expand", ["image", "s"], ["e"]),
      helper.make_node("ReduceMean", ["e"], ["extra"], keepdims=0)], [], "operator 'Expand'"),
    ([helper.make_node("NonZero", ["image"], ["z"]), helper.make_node("Cast", ["z"], ["zf"], to=TensorProto.FLOAT),
      helper.make_node("ReduceMean", ["zf"], ["extra"], keepdims=0)], [], "operator 'NonZero'"),
    ([helper.make_node("Relu", ["image"], ["extra0"], domain="com.microsoft"),
      helper.make_node("ReduceMean", ["extra0"], ["extra"], keepdims=0)], [], "operator 'Relu' (domain 'com.microsoft')"),
    # the padding chain of the EfficientNet export is accepted only with small constant pads
    ([helper.make_node("Pad", ["image", "pads"], ["padded"]), helper.make_node("ReduceMean", ["padded"], ["extra"], keepdims=0)],
     [numpy_helper.from_array(np.array([0, 0, 10**6, 10**6, 0, 0, 10**6, 10**6], np.int64), "pads")],
     "operator 'Pad' with pads that are not small constants"),
    ([helper.make_node("Conv", ["image", "W", "B"], ["wide"], kernel_shape=[4, 4], pads=[10**6] * 4),
      helper.make_node("ReduceMean", ["wide"], ["extra"], keepdims=0)], [], "operator 'Conv' with pads over 64"),
])
def test_other_refusals_name_the_operator(nodes, initializers, expected):
    data = _tiny_plus(nodes, initializers)
    assert find_refused_operator(data).startswith(expected)
    with pytest.raises(ModelOperatorError, match=f"^the model uses {expected}".replace("(", r"\(").replace(")", r"\)")):
        read_model_descriptor(data)


def test_small_constant_pads_load_and_run():
    data = _tiny_plus([helper.make_node("Constant", [], ["pads"], value=numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], np.int64))),
                       helper.make_node("Cast", ["pads"], ["pads64"], to=TensorProto.INT64),
                       helper.make_node("Pad", ["image", "pads64"], ["padded"]),
                       helper.make_node("ReduceMean", ["padded"], ["extra"], keepdims=0)])
    out = GlobalDescriber.from_model_file(data).describe(np.full((40, 40, 3), 90, np.uint8))
    assert out.shape == (DIM,) and np.isfinite(out).all()


def test_a_real_export_loads_and_describes(vgg16_gem64):
    path, model = vgg16_gem64
    assert find_refused_operator(path.read_bytes()) is None
    g = GlobalDescriber.from_model_file(path)
    assert g.descriptor == model
    img = np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    d = g.describe(img)
    assert d.shape == (model.output_dim,) and np.isfinite(d).all() and np.abs(d).max() > 0


def test_the_efficientnet_export_with_its_padding_chain_loads(tmp_path):
    """fp32 EfficientNet-Lite0 keeps torch's "same" padding as Constant -> ConstantOfShape -> ... -> Pad."""
    pytest.importorskip("torch")
    pytest.importorskip("efficientnet_lite_pytorch")
    from vforest.builder.export import export_model

    res = export_model("efficientnet-lite0", tmp_path / "eff.onnx", random_init_seed=0, input_size=64,
                       quantize=False, evaluate=False)
    ops = {op for _, op in model_operators((tmp_path / "eff.onnx").read_bytes())}
    assert {"ConstantOfShape", "Pad"} <= ops
    d = GlobalDescriber(res.path, res.model).describe(np.full((64, 64, 3), 100, np.uint8))
    assert d.shape == (res.model.output_dim,) and np.isfinite(d).all()


@pytest.mark.parametrize("text,message", [
    ("[" * 100_000 + "]" * 100_000, "JSON nested too deeply"),
    ("[1, 2]", "it is a JSON list, not an object"),
])
def test_unreadable_metadata_is_the_projects_error(text, message, tmp_path):
    data = _with_metadata(tiny_onnx_model(input_size=SIZE, output_dim=DIM), text)
    for load in (lambda: read_model_descriptor(data), lambda: GlobalDescriber.from_model_file(data)):
        with pytest.raises(ModelMismatchError) as ei:
            load()
        assert str(ei.value) == f"the ONNX model's vforest descriptor is unreadable: {message}"


@pytest.mark.parametrize("threads", [0, 65, 2**31, True])
def test_threads_outside_1_to_64_are_refused(threads, tmp_path):
    data = tiny_onnx_model(input_size=SIZE, output_dim=DIM)
    meta = _with_metadata(data, json.dumps({k: v for k, v in dataclasses.asdict(_descriptor(data)).items()}))
    message = f"^threads must be an integer in 1..64, got {shown(threads)}$"
    for load in (lambda: GlobalDescriber(data, _descriptor(data), threads=threads),
                 lambda: GlobalDescriber.from_model_file(meta, threads=threads)):
        with pytest.raises(CnnError, match=message):
            load()
    from vforest.sdk import Index, QueryError

    with pytest.raises(QueryError, match=message):  # the same check, as the Index's argument error
        Index.open(_bundle(tmp_path, data), threads=threads)
    assert GlobalDescriber(data, _descriptor(data), threads=1).threads == 1


def test_damaged_model_bytes_are_refused_by_the_project_or_pass_the_scan():
    """300 seeded mutations (byte changes, cuts, insertions, truncations) of a real model: the scans either pass
    or raise the project's CnnError, never a foreign exception."""
    import random

    from vforest.sdk.cnn import check_self_contained

    base = tiny_onnx_model(input_size=SIZE, output_dim=DIM)
    rng = random.Random(20261222)
    outcomes = {"refused": 0, "passed": 0}
    for _ in range(300):
        b = bytearray(base)
        for _ in range(rng.choice((1, 2, 4, 16))):
            pos, r = rng.randrange(len(b)), rng.random()
            if r < 0.5:
                b[pos] = rng.randrange(256)
            elif r < 0.7:
                del b[pos:pos + rng.randrange(1, 64)]
            elif r < 0.85:
                b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
            else:
                del b[pos:]
            b = b or bytearray(b"\0")
        try:
            check_self_contained(bytes(b))
            outcomes["passed"] += 1
        except CnnError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0 and outcomes["passed"] > 0, outcomes


def test_model_settings_that_overflow_are_the_bundles_fault_not_the_callers(tmp_path):
    """A bundle whose input std is tiny (valid: finite and > 0) makes the descriptor overflow; the query says the
    bundle's model settings are out of range (it used to blame the caller's features, or answer nothing)."""
    from vforest.format import write_bundle
    from vforest.format.testing import query_image
    from vforest.sdk import Index

    c = make_queryable_content(n_images=12, n_clusters=2, dim=8, seed=3)
    c = dataclasses.replace(c, model=dataclasses.replace(c.model, std=(1e-40, 1e-40, 1e-40)))
    write_bundle(tmp_path / "tiny_std.vfb", c, zstd_level=1)
    with Index.open(tmp_path / "tiny_std.vfb") as idx, np.errstate(all="ignore"):
        with pytest.raises(ModelMismatchError, match="non-finite global descriptor"):
            idx.query(query_image(2))


_BLOWUP_CHILD = r"""
import resource, sys
sys.path.insert(0, {tests!r})
import numpy as np
from onnx import helper, numpy_helper
from test_model_intake import _tiny_plus
from vforest.sdk.cnn import GlobalDescriber, ModelLoadError

n = 20000  # an (n, n) float32 tensor: 1.6 GB from a model of 160 kB
a, b = numpy_helper.from_array(np.zeros((n, 1), np.float32), "a"), numpy_helper.from_array(np.zeros((1, n), np.float32), "b")
if {at_run!r}:  # sized through the image, so only running it makes the tensor
    nodes = [helper.make_node("ReduceMean", ["image"], ["s0"], keepdims=0), helper.make_node("Add", ["b", "s0"], ["row"]),
             helper.make_node("Add", ["a", "row"], ["big"])]
else:  # two constants: onnxruntime's constant folding makes it while loading
    nodes = [helper.make_node("Add", ["a", "b"], ["big"])]
data = _tiny_plus(nodes + [helper.make_node("ReduceMean", ["big"], ["extra"], keepdims=0)], [a, b])
try:
    GlobalDescriber.from_model_file(data).describe(np.full((40, 40, 3), 90, np.uint8))
    print("RAN")
except ModelLoadError as exc:
    print("REFUSED", exc)
# this process's own peak (VmHWM): ru_maxrss would also count the pytest process it was forked from
peak = [line for line in open("/proc/self/status") if line.startswith("VmHWM:")]
print("MAXRSS_MB", int(peak[0].split()[1]) // 1024 if peak else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""


@pytest.mark.parametrize("at_run", [False, True])
def test_a_graph_that_broadcasts_to_a_huge_tensor_is_refused_within_the_memory_cap(at_run):
    """Allowed operators can still broadcast (n, 1) + (1, n) to n^2 values; onnxruntime's working memory is capped,
    so such a model is a one-line ModelLoadError, at load or at run, and the process never holds the tensor."""
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in __import__("os").environ.items() if k != "VFOREST_MODEL_MEMORY_MB"}
    code = _BLOWUP_CHILD.format(tests=str(Path(__file__).resolve().parent), at_run=at_run)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    out = r.stdout
    assert r.returncode == 0, r.stderr[-2000:]
    # two constants may be folded while loading, or added at the first run: either way within the cap
    assert "REFUSED" in out and ("the 1024 MiB of working memory left to run" in out
                                 or not at_run and "the 1024 MiB of working memory left to load" in out), out
    assert "\x1b" not in r.stderr and "BFCArena" not in r.stderr  # onnxruntime's own log stays quiet
    assert int(out.rsplit("MAXRSS_MB", 1)[1]) < 700, out


def test_the_memory_cap_setting_is_checked(monkeypatch):
    from vforest.sdk.cnn import CnnError, model_memory_bytes

    monkeypatch.setenv("VFOREST_MODEL_MEMORY_MB", "512")
    assert model_memory_bytes() == 512 << 20
    for bad in ("0", "lots", "-3", str(1 << 21), "64_0", "\u0661\u0662\u0668", "+5"):
        monkeypatch.setenv("VFOREST_MODEL_MEMORY_MB", bad)
        with pytest.raises(CnnError, match="VFOREST_MODEL_MEMORY_MB must be"):
            model_memory_bytes()
