"""Self-contained models only: an ONNX model whose tensors live in "external data" files is refused
at export, at build and at open, before onnxruntime could read a file outside the bundle."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import threading

import numpy as np
import pytest

import hostile_inputs as HI
import test_sdk_helpers as H
from vforest.sdk.cnn import GlobalDescriber, ModelExternalDataError, ModelLoadError, read_model_descriptor
from vforest.sdk.onnx_scan import MalformedModelError, find_external_data


@pytest.fixture(scope="module")
def external():
    data, values = HI.external_data_onnx(H.tiny_onnx_model())
    return data, values, H.model_descriptor(data)


def test_scan_finds_external_tensors_and_passes_inline_ones(external):
    data, _, _ = external
    assert find_external_data(H.tiny_onnx_model()) is None
    assert find_external_data(data) == "tensor 'W' -> 'secret.bin'"
    with pytest.raises(MalformedModelError):
        find_external_data(b"\x08\x07garbage" * 50)
    with pytest.raises(MalformedModelError, match="no graph"):
        find_external_data(b"")


def test_scan_finds_external_tensors_in_subgraphs():
    """A Constant node inside an If branch whose tensor attribute points at an external file."""
    import onnx
    from onnx import TensorProto, helper

    t = helper.make_tensor("k", TensorProto.FLOAT, [4], vals=[0.0] * 4)
    t.ClearField("float_data")
    t.data_location = TensorProto.EXTERNAL
    e = t.external_data.add()
    e.key, e.value = "location", "../../etc/passwd"
    branch = helper.make_graph([helper.make_node("Constant", [], ["y"], value=t)], "then", [],
                               [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4])])
    other = helper.make_graph([helper.make_node("Constant", [], ["y"], value=helper.make_tensor("z", TensorProto.FLOAT, [4], [1.0] * 4))],
                              "else", [], [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4])])
    node = helper.make_node("If", ["c"], ["out"], then_branch=branch, else_branch=other)
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("c", TensorProto.BOOL, [])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, [4])])
    data = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]).SerializeToString()
    assert find_external_data(data) == "tensor 'k' -> '../../etc/passwd'"
    with pytest.raises(ModelExternalDataError):
        read_model_descriptor(data)


def test_onnxruntime_would_read_the_secret_but_the_runtime_refuses(external, tmp_path, monkeypatch):
    """Without the check onnxruntime loads ./secret.bin into the weights (the attack is real);
    the runtime refuses the model and never opens the file (a FIFO no reader ever opened)."""
    import onnxruntime as ort

    data, values, md = external
    monkeypatch.chdir(tmp_path)
    x = np.full((1, 3, H.INPUT_SIZE, H.INPUT_SIZE), 0.5, np.float32)
    np.full_like(values, 7.0).tofile("secret.bin")
    raw = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    honest = ort.InferenceSession(H.tiny_onnx_model(), providers=["CPUExecutionProvider"])
    assert not np.allclose(raw.run(None, {"image": x})[0], honest.run(None, {"image": x})[0])
    os.unlink("secret.bin")

    os.mkfifo("secret.bin")
    opened = threading.Event()

    def writer():
        with open("secret.bin", "wb"):  # blocks until someone opens the FIFO for reading
            opened.set()

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    for attempt in (lambda: GlobalDescriber(data, md), lambda: read_model_descriptor(data),
                    lambda: GlobalDescriber.from_model_file(data)):
        with pytest.raises(ModelExternalDataError, match="not self-contained") as ei:
            attempt()
        assert "secret.bin" in str(ei.value) and isinstance(ei.value, ModelLoadError)
        assert isinstance(ei.value, ValueError)
    th.join(timeout=0.2)
    assert not opened.is_set()
    with open("secret.bin", "rb"):  # release the writer thread
        pass
    th.join(timeout=5)


def test_open_refuses_a_bundle_embedding_an_external_data_model(external, tmp_path, monkeypatch):
    from vforest.format import write_bundle
    from vforest.sdk import Index

    data, values, md = external
    content = H.build_content(H.synthetic_images(8, seed=4), [f"i{i}" for i in range(8)], [f"p{i // 4}" for i in range(8)], k=2)
    content = dataclasses.replace(content, onnx_model=data, model=dataclasses.replace(content.model, onnx_sha256=md.onnx_sha256))
    bundle = tmp_path / "evil.vfb"
    write_bundle(bundle, content, zstd_level=3)
    monkeypatch.chdir(tmp_path)
    values.tofile("secret.bin")
    with pytest.raises(ModelExternalDataError, match="tensor 'W'"):
        Index.open(bundle)
    # the same through the CLI: one line, no traceback
    from vforest.sdk.cli import main

    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["query", str(bundle), str(tmp_path / "none.jpg")])
    assert rc != 0 and "not self-contained" in err.getvalue() and "Traceback" not in err.getvalue()


def test_build_refuses_an_external_data_model(external, tmp_path):
    import json

    from vforest.builder.errors import ModelFileError
    from vforest.builder.extract import load_model

    data, _, md = external
    model = tmp_path / "ext.onnx"
    model.write_bytes(data)
    (tmp_path / "ext.onnx.json").write_text(json.dumps(dataclasses.asdict(md)))  # a sidecar does not help
    with pytest.raises(ModelFileError, match="not self-contained"):
        load_model(model)


def test_export_refuses_to_write_an_external_data_model(external, tmp_path):
    from vforest.builder.export import ExportError, _finalise

    data, values, md = external
    src = tmp_path / "src.onnx"
    src.write_bytes(data)
    values.tofile(tmp_path / "secret.bin")  # present beside the model: it must still not be pulled in
    dst = tmp_path / "out.onnx"
    with pytest.raises(ExportError, match="not self-contained"):
        _finalise(str(src), str(dst), md, {})
    assert not dst.exists()
    # an inline model goes through
    src.write_bytes(H.tiny_onnx_model())
    out = _finalise(str(src), str(dst), md, {})
    assert dst.read_bytes() == out
    # the written model carries the descriptor, and the sha256 the runtime records is that of the written bytes
    got = read_model_descriptor(dst)
    assert got.onnx_sha256 == hashlib.sha256(dst.read_bytes()).hexdigest()
    assert dataclasses.replace(got, onnx_sha256=md.onnx_sha256) == md


def _dynamic_output_model() -> bytes:
    """The tiny test CNN with a (1, D) output computed at run time: onnxruntime cannot know D before running."""
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.load_from_string(H.tiny_onnx_model())
    g = m.graph
    g.node[-1].output[0] = "flat"
    g.node.extend([
        helper.make_node("Shape", ["flat"], ["shape"]),
        helper.make_node("ReduceProd", ["shape"], ["total"], keepdims=1),
        helper.make_node("Concat", ["one", "total"], ["new_shape"], axis=0),
        helper.make_node("Reshape", ["flat", "new_shape"], ["descriptor"]),
    ])
    g.initializer.append(numpy_helper.from_array(np.array([1], np.int64), "one"))
    g.output[0].type.tensor_type.shape.dim[1].dim_param = "D"
    return m.SerializeToString()


def test_descriptor_values_are_bounded_before_they_size_anything():
    from vforest.format.model import GlobalDescriptorConfig
    from vforest.sdk.cnn import ModelMismatchError

    data = _dynamic_output_model()
    md = H.model_descriptor(data)
    for field, value, msg in [("input_size", 10**6, "input_size"), ("output_dim", 0, "output_dim"),
                              ("mean", (1.0, 2.0), "3 values"), ("std", (1.0, 0.0, 1.0), "std positive"),
                              ("mean", (float("nan"), 0.0, 0.0), "finite")]:
        with pytest.raises(ModelMismatchError, match=msg):
            GlobalDescriber(data, dataclasses.replace(md, **{field: value}))
    # output_dim 64 for a graph that really returns 128: refused at the first run, not broadcast
    md64 = dataclasses.replace(md, output_dim=64)
    cfg = GlobalDescriptorConfig("compact", "l2", True, 8, np.zeros(64, np.float32), np.eye(8, 64, dtype=np.float32))
    g = GlobalDescriber(data, md64, cfg)
    with pytest.raises(ModelMismatchError, match="output_dim=64"):
        g.describe(np.zeros((40, 40, 3), np.uint8))
