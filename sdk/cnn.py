"""Global CNN descriptors at runtime: onnxruntime + numpy only (no torch).

:class:`GlobalDescriber` runs the exported ONNX model (pooling is in the graph) and
applies the bundle's :class:`GlobalDescriptorConfig`: optional whitening
``(x - mean) @ W.T``, then L2 normalisation when ``l2_normalize`` is set.

The model file must be the one the descriptor names: its sha256 is checked against
``ModelDescriptor.onnx_sha256`` and the graph's input/output names and shapes against
the descriptor, so a bundle can never silently be queried with another network.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from typing import Optional, Sequence, Union

import numpy as np

from vforest.format.model import GlobalDescriptorConfig, ModelDescriptor

from .features import ImageInput, cnn_input, load_image

ModelSource = Union[bytes, bytearray, memoryview, str, os.PathLike]

METADATA_KEY = "vforest.model"
# Refuse model files that cannot be a descriptor network before reading them into memory.
MAX_MODEL_BYTES = 2 << 30
_BATCH_CHUNK = 16  # describe_batch runs at most this many images per onnxruntime call


class CnnError(ValueError):
    """Base of the runtime CNN errors."""


class ModelMismatchError(CnnError):
    """The ONNX model is not the one the ModelDescriptor / GlobalDescriptorConfig describes."""


class ModelLoadError(CnnError):
    """The ONNX model cannot be read or loaded (missing, empty, corrupt, unsupported)."""


def _read_model(source: ModelSource) -> bytes:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        origin = "model bytes"
    elif isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if not os.path.isfile(path):
            raise ModelLoadError(f"ONNX model file not found: {path}")
        size = os.path.getsize(path)
        if size > MAX_MODEL_BYTES:
            raise ModelLoadError(f"ONNX model file is {size} bytes, over the {MAX_MODEL_BYTES}-byte limit: {path}")
        with open(path, "rb") as f:
            data = f.read()
        origin = path
    else:
        raise ModelLoadError(f"model must be bytes or a path, got {type(source).__name__}")
    if not data:
        raise ModelLoadError(f"ONNX model is empty (0 bytes): {origin}")
    return data


class ModelExternalDataError(ModelLoadError):
    """The ONNX model references data outside itself (external data); only self-contained models load."""


class ModelOperatorError(ModelLoadError):
    """The ONNX model uses an operator a vforest model may not contain (control flow, value-shaped outputs, ...)."""


def check_self_contained(data: bytes) -> None:
    """Refuse an ONNX model that is not an ONNX model, whose tensors reference external data, or that
    is not a plain feed-forward network (:func:`vforest.sdk.onnx_scan.find_refused_operator`).

    The one check used by export, build and open, before any onnxruntime session sees the bytes.
    """
    from .onnx_scan import MalformedModelError, find_external_data, find_refused_operator

    try:
        ref = find_external_data(data)
        refused = find_refused_operator(data) if ref is None else None
    except MalformedModelError as exc:
        raise ModelLoadError(f"cannot load the ONNX model (corrupt or not an ONNX file): {exc}") from None
    if ref is not None:
        raise ModelExternalDataError(
            f"the ONNX model is not self-contained: {ref} keeps its values in an external file; "
            f"re-save it with all tensors inside the model (onnx.save(..., save_as_external_data=False))"
        )
    if refused is not None:
        raise ModelOperatorError(
            f"the model uses {refused}, which a vforest model may not contain (allowed: plain feed-forward CNN operators)"
        )


MAX_THREADS = 64


def check_threads(threads) -> int:
    """``threads`` when it is an int in 1..MAX_THREADS (onnxruntime's intra-op count), else CnnError."""
    from .query import shown

    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= MAX_THREADS:
        raise CnnError(f"threads must be an integer in 1..{MAX_THREADS}, got {shown(threads)}")
    return threads


# onnxruntime's working memory for the SDK's sessions (intermediate tensors, constant folding at load), per process
# and shared by every open model (each keeps a few MiB of it): a crafted graph whose allowed operators broadcast to a
# huge tensor fails instead of exhausting the device.  Fixed when the first model opens.
MODEL_MEMORY_BYTES = 1 << 30
MODEL_MEMORY_ENV = "VFOREST_MODEL_MEMORY_MB"  # overrides it (a model with inputs over ~1,000 px may need more)
_arena_lock = threading.Lock()
_arena_bytes: Optional[int] = None  # the cap registered with onnxruntime (None: not yet)


def model_memory_bytes() -> int:
    """The working-memory cap: ``$VFOREST_MODEL_MEMORY_MB`` MiB when set, else :data:`MODEL_MEMORY_BYTES`."""
    v = os.environ.get(MODEL_MEMORY_ENV, "").strip()
    if not v:
        return MODEL_MEMORY_BYTES
    mb = int(v) if v.isascii() and v.isdigit() else 0  # plain digits: int() would also take "64_0" or "١٢٨"
    if not 1 <= mb <= 1 << 20:
        raise CnnError(f"{MODEL_MEMORY_ENV} must be a whole number of MiB in 1..{1 << 20}, got {v!r}")
    return mb << 20


def _capped_arena(ort) -> int:
    """Register, once per process, onnxruntime's shared CPU arena capped at :func:`model_memory_bytes`; sessions opt
    in with ``session.use_env_allocators``.  Returns the cap."""
    global _arena_bytes
    with _arena_lock:
        if _arena_bytes is None:
            cap = model_memory_bytes()
            info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
            # max_mem, extend strategy 1 (grow by what is asked, not to the next power of two), defaults otherwise
            ort.create_and_register_allocator(info, ort.OrtArenaCfg(cap, 1, -1, -1))
            _arena_bytes = cap
        return _arena_bytes


def _over_cap(exc: BaseException) -> bool:
    return "BFCArena" in str(exc) or "Available memory" in str(exc)


def _session(data: bytes, threads: int):
    threads = check_threads(threads)
    import onnxruntime as ort

    check_self_contained(data)
    cap = _capped_arena(ort)
    so = ort.SessionOptions()
    so.add_session_config_entry("session.use_env_allocators", "1")
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 4  # fatal only: we raise our own one-line errors (an arena refusal logs an error too)
    so.add_session_config_entry("session.load_model_format", "ONNX")  # never the ORT flatbuffer format
    # idle intra-op threads would spin on the cores the next stages need (benchmarks/results/query_features.md)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])
    except MemoryError:
        raise ModelLoadError("cannot load the ONNX model: out of memory") from None
    except Exception as exc:  # onnxruntime raises InvalidProtobuf, Fail, InvalidGraph, ...
        if _over_cap(exc):
            raise ModelLoadError(_over_cap_message("to load", cap)) from None
        raise ModelLoadError(f"cannot load the ONNX model (corrupt or not an ONNX file): {_first_line(exc)}") from None


def _over_cap_message(doing: str, cap: int) -> str:
    return (f"the ONNX model needs more than the {cap >> 20} MiB of working memory left {doing} (the cap is shared by "
            f"every model open in this process; a crafted graph, or an input size this device cannot afford; "
            f"{MODEL_MEMORY_ENV}, read before the first model opens, sets the cap)")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]


# Bounds on a ModelDescriptor (which a bundle supplies) before its values size any allocation.
MAX_INPUT_SIZE = 4096
MAX_OUTPUT_DIM = 1 << 20


def _check_descriptor(d: ModelDescriptor) -> None:
    """Refuse a descriptor whose values would make preprocessing allocate without bound or broadcast wrongly."""
    try:
        size, dim = int(d.input_size), int(d.output_dim)
        mean = np.asarray(d.mean, dtype=np.float64)
        std = np.asarray(d.std, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelMismatchError("the model descriptor's input_size, output_dim, mean or std is not numeric") from None
    if not 1 <= size <= MAX_INPUT_SIZE:
        raise ModelMismatchError(f"model input_size {size} outside 1..{MAX_INPUT_SIZE}")
    if not 1 <= dim <= MAX_OUTPUT_DIM:
        raise ModelMismatchError(f"model output_dim {dim} outside 1..{MAX_OUTPUT_DIM}")
    if mean.shape != (3,) or std.shape != (3,):
        raise ModelMismatchError(f"model mean and std must have 3 values each, got {mean.size} and {std.size}")
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
        raise ModelMismatchError("model mean and std must be finite, and std positive")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _descriptor_from_session(sess, data: bytes) -> ModelDescriptor:
    meta = sess.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in meta:
        raise ModelMismatchError("the ONNX model carries no vforest model descriptor (not made by `vforest export-model`)")
    try:
        d = json.loads(meta[METADATA_KEY])
        if not isinstance(d, dict):
            raise TypeError(f"it is a JSON {type(d).__name__}, not an object")
        d["mean"] = tuple(float(v) for v in d["mean"])
        d["std"] = tuple(float(v) for v in d["std"])
        d["onnx_sha256"] = sha256_hex(data)
        known = set(ModelDescriptor.__dataclass_fields__)
        return ModelDescriptor(**{k: v for k, v in d.items() if k in known})
    except RecursionError:  # json.loads on nesting deeper than the interpreter's stack
        raise ModelMismatchError("the ONNX model's vforest descriptor is unreadable: JSON nested too deeply") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelMismatchError(f"the ONNX model's vforest descriptor is unreadable: {_first_line(exc)}") from None


def read_model_descriptor(source: ModelSource) -> ModelDescriptor:
    """The ModelDescriptor embedded by `vforest export-model` (metadata ``vforest.model``), with the file's sha256."""
    data = _read_model(source)
    return _descriptor_from_session(_session(data, 1), data)


def finalize_descriptors(raw: np.ndarray, *, mean: np.ndarray | None, matrix_t: np.ndarray | None,
                         l2_normalize: bool) -> np.ndarray:
    """Raw model outputs (n, output_dim) -> final (n, dim) float32: ``(x - mean) @ matrix_t``, then L2.

    The one implementation, used by the runtime and the builder; a zero vector stays zero.
    """
    x = np.asarray(raw, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if matrix_t is not None:
        x = (x - mean) @ matrix_t
    if l2_normalize:
        norms = np.linalg.norm(x, axis=1, keepdims=True)
        x = x / np.maximum(norms, 1e-12)
    return np.ascontiguousarray(x, dtype=np.float32)


class GlobalDescriber:
    """Image -> global descriptor with a real onnxruntime session (thread-safe for concurrent calls)."""

    def __init__(
        self,
        model: ModelSource,
        descriptor: ModelDescriptor,
        config: GlobalDescriptorConfig | None = None,
        *,
        threads: int = 2,
    ):
        check_threads(threads)  # before reading the model
        self._setup(_read_model(model), descriptor, config, threads, None)

    def _setup(self, data: bytes, descriptor: ModelDescriptor, config, threads: int, session) -> None:
        """``threads`` was checked by the caller, before the model was read."""
        digest = sha256_hex(data)
        expected = (descriptor.onnx_sha256 or "").lower()
        if digest != expected:
            raise ModelMismatchError(
                f"ONNX model sha256 {digest} does not match the model descriptor's onnx_sha256 {expected or '<empty>'}"
            )
        _check_descriptor(descriptor)
        self.descriptor = descriptor
        self.sha256 = digest
        self.threads = threads
        self.config = config
        self._mean, self._matrix = self._check_config(config)  # cheap checks before loading the graph
        self._session = session if session is not None else _session(data, self.threads)
        self._check_io()

    def with_config(self, config: GlobalDescriptorConfig | None) -> "GlobalDescriber":
        """A describer with another config that shares this one's onnxruntime session (no reload)."""
        other = object.__new__(GlobalDescriber)
        other.descriptor, other.sha256, other.threads = self.descriptor, self.sha256, self.threads
        other.config = config
        other._mean, other._matrix = other._check_config(config)
        other._session = self._session
        return other

    # -- validation -------------------------------------------------------------------------
    def _check_io(self) -> None:
        d = self.descriptor
        inputs = self._session.get_inputs()
        outputs = self._session.get_outputs()
        if len(inputs) != 1 or inputs[0].name != d.input_name:
            raise ModelMismatchError(
                f"ONNX model inputs {[i.name for i in inputs]} do not match the descriptor's input {d.input_name!r}"
            )
        names = [o.name for o in outputs]
        if d.output_name not in names:
            raise ModelMismatchError(f"ONNX model outputs {names} lack the descriptor's output {d.output_name!r}")
        inp = inputs[0]
        if inp.type != "tensor(float)":
            raise ModelMismatchError(f"ONNX model input {inp.name!r} is {inp.type}, expected tensor(float)")
        shape = list(inp.shape)
        s = int(d.input_size)
        if len(shape) != 4 or any(isinstance(v, int) and v != w for v, w in zip(shape[1:], (3, s, s))):
            raise ModelMismatchError(f"ONNX model input shape {shape} does not match (N, 3, {s}, {s})")
        out = next(o for o in outputs if o.name == d.output_name)
        oshape = list(out.shape)
        if len(oshape) != 2 or (isinstance(oshape[1], int) and oshape[1] != int(d.output_dim)):
            raise ModelMismatchError(f"ONNX model output shape {oshape} does not match (N, {d.output_dim})")

    def _check_config(self, config: GlobalDescriptorConfig | None):
        n = int(self.descriptor.output_dim)
        if config is None:
            return None, None
        mean = config.whitening_mean
        mat = config.whitening_matrix
        if (mean is None) != (mat is None):
            raise ModelMismatchError("GlobalDescriptorConfig needs both whitening_mean and whitening_matrix, or neither")
        if mat is None:
            if int(config.dim) != n:
                raise ModelMismatchError(f"GlobalDescriptorConfig.dim {config.dim} != model output_dim {n} (no whitening)")
            return None, None
        mean = np.asarray(mean, dtype=np.float32).reshape(-1)
        mat = np.asarray(mat, dtype=np.float32)
        if mean.shape != (n,):
            raise ModelMismatchError(f"whitening_mean has shape {mean.shape}, expected ({n},)")
        if mat.ndim != 2 or mat.shape[1] != n or mat.shape[0] != int(config.dim):
            raise ModelMismatchError(f"whitening_matrix has shape {mat.shape}, expected ({config.dim}, {n})")
        if not (np.isfinite(mean).all() and np.isfinite(mat).all()):
            raise ModelMismatchError("whitening parameters contain NaN or inf")
        return mean, np.ascontiguousarray(mat.T)  # x @ W.T

    # -- running ----------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self.config.dim) if self.config is not None else int(self.descriptor.output_dim)

    def preprocess(self, image: ImageInput) -> np.ndarray:
        """(1, 3, S, S) float32 network input for an image (path or BGR/grey array)."""
        return cnn_input(load_image(image), self.descriptor)

    def raw(self, batch: np.ndarray) -> np.ndarray:
        """ONNX output (n, output_dim) float32 for a preprocessed NCHW float32 batch."""
        x = np.asarray(batch)
        s = int(self.descriptor.input_size)
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[1:] != (3, s, s) or x.shape[0] == 0:
            raise ValueError(f"raw() expects a (n, 3, {s}, {s}) batch with n >= 1, got shape {x.shape}")
        x = np.ascontiguousarray(x, dtype=np.float32)
        try:
            out = self._session.run([self.descriptor.output_name], {self.descriptor.input_name: x})[0]
        except MemoryError:
            raise ModelLoadError("out of memory running the ONNX model") from None
        except Exception as exc:  # onnxruntime's Fail / RuntimeException for a graph that cannot run
            if _over_cap(exc):
                raise ModelLoadError(_over_cap_message("to run", _arena_bytes or model_memory_bytes())) from None
            raise ModelLoadError(f"the ONNX model failed to run: {_first_line(exc)}") from None
        out = np.asarray(out, dtype=np.float32)
        n = int(self.descriptor.output_dim)
        if out.size != x.shape[0] * n:
            raise ModelMismatchError(
                f"the ONNX model returned {out.shape} for {x.shape[0]} image(s); its descriptor says output_dim={n}"
            )
        return out.reshape(x.shape[0], n)

    def finalize(self, raw: np.ndarray) -> np.ndarray:
        """Apply the config (whitening, L2) to raw ONNX outputs: (n, output_dim) -> (n, dim) float32."""
        with np.errstate(all="ignore"):  # overflow shows as non-finite values, refused below
            out = finalize_descriptors(raw, mean=self._mean, matrix_t=self._matrix,
                                       l2_normalize=self.config is not None and bool(self.config.l2_normalize))
        if not np.isfinite(out).all():
            raise ModelMismatchError("the model and its settings (input mean/std, whitening) gave a non-finite global "
                                     "descriptor: the bundle's model settings are out of range")
        return out

    def describe(self, image: ImageInput) -> np.ndarray:
        """Final (dim,) float32 descriptor of one image (BGR array or path), resized as it is: for a bundle whose
        ``cnn_input`` is ``feature_image`` pass ``prepare_image(...).cnn_image``, as ``Index.describe`` does."""
        return self.finalize(self.raw(self.preprocess(image)))[0]

    def describe_batch(self, images: Sequence[ImageInput]) -> np.ndarray:
        """Final (n, dim) float32 descriptors; runs in chunks of at most 16 images."""
        images = list(images)
        if not images:
            return np.zeros((0, self.dim), np.float32)
        parts = []
        for i in range(0, len(images), _BATCH_CHUNK):
            batch = np.concatenate([self.preprocess(im) for im in images[i : i + _BATCH_CHUNK]], axis=0)
            parts.append(self.finalize(self.raw(batch)))
        return np.concatenate(parts, axis=0)

    @classmethod
    def from_model_file(
        cls, model: ModelSource, config: GlobalDescriptorConfig | None = None, *, threads: int = 2
    ) -> "GlobalDescriber":
        """Open an exported model using the descriptor embedded in it."""
        check_threads(threads)  # before reading the model (_session checks it again for its other callers)
        data = _read_model(model)
        sess = _session(data, threads)
        self = object.__new__(cls)
        self._setup(data, _descriptor_from_session(sess, data), config, threads, sess)
        return self
