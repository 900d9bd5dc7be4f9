"""Image decoding and feature extraction shared by the builder and the runtime.

Both sides must extract features the same way, so this module is the one place
that decodes images, extracts local features (RootSIFT, optionally over scale-space views, or
ORB: :func:`make_extractor` picks the bundle's kind) and prepares CNN input.  Only numpy and
OpenCV are used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np

from vforest.format.model import LocalFeatureConfig, ModelDescriptor
from vforest.format.validate import CNN_INPUTS

ImageInput = Union[str, os.PathLike, np.ndarray]

# Refuse absurd inputs before OpenCV allocates for them (a 100k x 100k image is 10 GB).  Files are
# checked from their header (vforest.sdk.image_header) before decoding; arrays by their shape.
MAX_IMAGE_PIXELS = 80_000_000
# A file larger than this is refused before it is read into memory.
MAX_IMAGE_FILE_BYTES = 512 << 20


class ImageError(ValueError):
    """An input image is missing, unreadable, empty or of an unsupported layout."""


class ImageTooLargeError(ImageError):
    """An image declares (or has) more than MAX_IMAGE_PIXELS pixels; refused before decoding."""


@dataclass
class LocalFeatures:
    keypoints: np.ndarray  # (n, 4) float32: x, y, size, angle, in the *original* image's pixels
    descriptors: np.ndarray  # (n, 128) float32 (RootSIFT when configured); ORB: (n, 32) uint8 packed bits
    scale: float  # factor applied to the original image before extraction


def load_image(image: ImageInput, *, keep_side: Optional[int] = None, exif_orientation: bool = False) -> np.ndarray:
    """Return an 8-bit BGR image (H, W, 3) from a path or an array.

    Files: JPEG, PNG, BMP, TIFF (8/16-bit), WebP or PNM, at most MAX_IMAGE_PIXELS pixels as
    declared by the header (checked before decoding) and MAX_IMAGE_FILE_BYTES bytes.
    Arrays may be grey (H, W) or (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4),
    uint8 or uint16 (16-bit is scaled to 8-bit), or float with values in [0, 1]
    (other float ranges are refused, not clipped).

    ``keep_side``: a JPEG file may be decoded at 1/2, 1/4 or 1/8 of its size (:func:`jpeg_reduction`), its
    longer side still at least ``keep_side``; arrays and other formats are unaffected.  ``exif_orientation``: a
    JPEG file is turned upright by its EXIF orientation (arrays are taken as upright).
    """
    if isinstance(image, (str, os.PathLike)):
        path = os.fspath(image)
        if not os.path.isfile(path):
            if os.path.isdir(path):
                raise ImageError(f"image path is a directory, not an image file: {path}")
            if os.path.exists(path):
                raise ImageError(f"image path is not a regular file: {path}")
            raise ImageError(f"image file not found: {path}")
        size = os.path.getsize(path)
        if size == 0:
            raise ImageError(f"image file is empty (0 bytes): {path}")
        if size > MAX_IMAGE_FILE_BYTES:
            raise ImageTooLargeError(f"image file is {size} bytes, over the {MAX_IMAGE_FILE_BYTES}-byte limit: {path}")
        try:
            data = np.fromfile(path, dtype=np.uint8)
        except OSError as exc:
            raise ImageError(f"cannot read image file {path}: {exc.strerror or exc}") from None
        return _to_bgr8(decode_image(data, source=path, keep_side=keep_side, exif_orientation=exif_orientation), source=path)
    if isinstance(image, np.ndarray):
        return _to_bgr8(image, source="array")
    raise ImageError(f"unsupported image input of type {type(image).__name__}; pass a path or a numpy array")


# libjpeg's DCT scaling, largest first: decoding at 1/f costs a fraction of a full decode and resize
_JPEG_REDUCED = {8: cv2.IMREAD_REDUCED_COLOR_8, 4: cv2.IMREAD_REDUCED_COLOR_4, 2: cv2.IMREAD_REDUCED_COLOR_2}


def jpeg_reduction(width: int, height: int, keep_side: int) -> int:
    """The largest f in (8, 4, 2) whose reduced decode, ceil(side / f) pixels per side, keeps the longer side at
    least ``keep_side``; 1 when none does."""
    side = max(int(width), int(height))
    for f in _JPEG_REDUCED:
        if -(-side // f) >= int(keep_side):
            return f
    return 1


def decode_image(data, flags: int = cv2.IMREAD_UNCHANGED, *, source: str = "bytes", keep_side: Optional[int] = None,
                 exif_orientation: bool = False) -> np.ndarray:
    """Decode encoded image bytes with OpenCV after checking the header's dimensions.

    ``keep_side``: a JPEG is decoded reduced by :func:`jpeg_reduction` (3-channel, EXIF orientation ignored as
    ``IMREAD_UNCHANGED`` ignores it), replacing ``flags``.  ``exif_orientation``: a JPEG is then turned upright by
    its EXIF orientation (:func:`upright`); else it is used as stored.

    Raises :class:`ImageTooLargeError` when the header declares more than MAX_IMAGE_PIXELS
    pixels and :class:`ImageError` for an unsupported, truncated or undecodable file; never
    lets ``cv2.error`` or ``MemoryError`` through.
    """
    from .image_header import ImageHeaderError, read_image_header

    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    try:
        header = read_image_header(buf)
    except ImageHeaderError as exc:
        raise ImageError(f"cannot decode image ({exc}) [{source}]") from None
    if header.pixels > MAX_IMAGE_PIXELS:
        raise ImageTooLargeError(
            f"image too large: its {header.format} header declares {header.width}x{header.height} pixels "
            f"(limit {MAX_IMAGE_PIXELS}) [{source}]"
        )
    if keep_side is not None and header.format == "JPEG":
        f = jpeg_reduction(header.width, header.height, keep_side)
        if f > 1:
            flags = _JPEG_REDUCED[f]
    if flags != cv2.IMREAD_UNCHANGED:  # which never turns; any other flag would let OpenCV turn it as well
        flags |= cv2.IMREAD_IGNORE_ORIENTATION
    try:
        arr = cv2.imdecode(buf, flags)
    except cv2.error as exc:
        raise ImageError(f"cannot decode image ({_cv_reason(exc)}) [{source}]") from None
    except MemoryError:
        raise ImageError(f"cannot decode image (out of memory for {header.width}x{header.height}) [{source}]") from None
    if arr is None:
        raise ImageError(f"cannot decode image (not an image, or truncated/corrupt) [{source}]")
    return upright(arr, header.orientation) if exif_orientation else arr


def upright(image: np.ndarray, orientation: int) -> np.ndarray:
    """``image`` as stored, turned the way EXIF ``orientation`` (1..8) says it is shown; 1 or an unknown value: as is.
    Ours rather than OpenCV's (``decode_image`` always tells OpenCV to ignore the tag), so that every decode (full,
    reduced) turns by the one rule of SPEC.md §3.8 and the header's orientation is the one applied."""
    o = int(orientation)
    if o == 2:
        return cv2.flip(image, 1)
    if o == 3:
        return cv2.rotate(image, cv2.ROTATE_180)
    if o == 4:
        return cv2.flip(image, 0)
    if o == 5:
        return np.ascontiguousarray(np.swapaxes(image, 0, 1))
    if o == 6:
        return cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)
    if o == 7:
        return np.ascontiguousarray(np.swapaxes(image, 0, 1)[::-1, ::-1])
    if o == 8:
        return cv2.rotate(image, cv2.ROTATE_90_COUNTERCLOCKWISE)
    return image


def _cv_reason(exc: "cv2.error") -> str:
    """The one-line reason of an OpenCV error (its message without the source location)."""
    text = (getattr(exc, "err", "") or str(exc)).strip()
    return (text.splitlines()[-1] if text else "OpenCV error")[:200]


def _to_bgr8(arr: np.ndarray, source: str) -> np.ndarray:
    if arr.size == 0 or arr.ndim < 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ImageError(f"image is empty (shape {arr.shape}) [{source}]")
    if arr.shape[0] * arr.shape[1] > MAX_IMAGE_PIXELS:
        raise ImageTooLargeError(f"image too large: {arr.shape[1]}x{arr.shape[0]} pixels (limit {MAX_IMAGE_PIXELS}) [{source}]")
    if arr.dtype == np.uint16:
        arr = (arr >> 8).astype(np.uint8)
    elif arr.dtype in (np.float32, np.float64):
        if not np.isfinite(arr).all():
            raise ImageError(f"float image contains NaN or inf [{source}]")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ImageError(
                f"float image values must be in [0, 1], got {lo:g}..{hi:g}; "
                f"pass 0..255 data as uint8 (or divide by 255) [{source}]"
            )
        arr = (arr * 255.0 + 0.5).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise ImageError(f"unsupported image dtype {arr.dtype} (use uint8, uint16 or float in [0,1]) [{source}]")
    if arr.ndim == 2:
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
    if arr.ndim == 3:
        c = arr.shape[2]
        if c == 1:
            return cv2.cvtColor(arr[:, :, 0], cv2.COLOR_GRAY2BGR)
        if c == 3:
            return np.ascontiguousarray(arr)
        if c == 4:
            return cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
    raise ImageError(f"unsupported image shape {arr.shape}: expected (H,W), (H,W,1), (H,W,3) or (H,W,4) [{source}]")


def resize_max_side(img: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    h, w = img.shape[:2]
    side = max(h, w)
    if side <= max_side:
        return img, 1.0
    scale = max_side / float(side)
    out = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return out, scale


class FeatureConfigError(ValueError):
    """A local-feature config the extractors cannot honour (unknown kind, settings of another kind)."""


@dataclass(frozen=True)
class PreparedImage:
    """One image as both describers take it (:func:`prepare_image`)."""

    frame: np.ndarray  # 8-bit BGR, as decoded (a JPEG maybe reduced)
    feature_image: np.ndarray  # the frame downscaled to the local features' max_side (the frame itself if smaller)
    scale: float  # feature_image side / frame side
    cnn_image: np.ndarray  # what the CNN input is resized from: the frame or the feature image


def prepare_image(image: ImageInput, max_side: int, cnn_input: str = "frame", *,
                  exif_orientation: bool = False) -> PreparedImage:
    """Decode once and derive both describers' images: the builder and the runtime call this, nothing else
    (SPEC.md §3.8).  ``cnn_input`` "frame" (before format 1.6): full decode, the CNN resizes the frame;
    "feature_image": a JPEG may be decoded reduced (its longer side still >= ``max_side``) and the CNN resizes
    the feature image.  ``exif_orientation`` (format 1.7): a JPEG file is turned upright by its EXIF orientation."""
    if cnn_input not in CNN_INPUTS:
        raise FeatureConfigError(f"cnn_input {cnn_input!r} is not one of {', '.join(CNN_INPUTS)}")
    from_features = cnn_input == "feature_image"
    frame = load_image(image, keep_side=int(max_side) if from_features else None, exif_orientation=exif_orientation)
    small, scale = resize_max_side(frame, int(max_side))
    return PreparedImage(frame, small, float(scale), small if from_features else frame)



def _checked(config: LocalFeatureConfig, kind: str) -> LocalFeatureConfig:
    from vforest.format.validate import check_local_config

    problem = check_local_config(config)
    if problem:
        raise FeatureConfigError(f"local feature config refused: {problem}")
    if config.kind != kind:
        raise FeatureConfigError(f"a {kind!r} extractor cannot extract {config.kind!r} features")
    return config


def make_extractor(config: LocalFeatureConfig) -> "SiftExtractor | OrbExtractor":
    """The extractor of a bundle's local-feature kind (checked: the kind's settings and descriptor layout)."""
    kinds = {"sift": SiftExtractor, "orb": OrbExtractor}
    if config.kind not in kinds:
        raise FeatureConfigError(f"unsupported local feature kind {config.kind!r} (known: {', '.join(kinds)})")
    return kinds[config.kind](config)


def _keypoint_rows(kps, scale: float) -> np.ndarray:
    inv = 1.0 / scale
    return np.array([(k.pt[0] * inv, k.pt[1] * inv, k.size * inv, k.angle) for k in kps], np.float32).reshape(-1, 4)


def _strongest(kps, desc, cap: int):
    """Keep the ``cap`` keypoints of highest response (detectors may return a few more than asked on ties)."""
    if len(kps) <= cap:
        return kps, desc
    order = np.argsort([-k.response for k in kps], kind="stable")[:cap]
    return [kps[i] for i in order], desc[order]


def orb_levels(height: int, width: int, scale_factor: float, n_levels: int) -> int:
    """How many of ORB's ``n_levels`` pyramid levels an image of ``height`` x ``width`` holds: level l is the image
    shrunk by ``scale_factor ** l``, and OpenCV's ORB raises on a level that rounds to zero pixels (a thin or tiny
    image).  Levels under one pixel on a side are dropped; they could hold no keypoint anyway."""
    side = float(min(int(height), int(width)))
    n = 1
    while n < int(n_levels) and side / float(scale_factor) ** n >= 1.0:
        n += 1
    return n


class OrbExtractor:
    """OpenCV ORB (oriented FAST + rotated BRIEF, 256 bits packed in 32 bytes) with the config's settings."""

    def __init__(self, config: LocalFeatureConfig):
        self.config = _checked(config, "orb")
        self._by_levels: dict = {}  # pyramid levels -> cv2.ORB (fewer levels only for thin or tiny images)
        self._detector(int(config.orb_n_levels))  # the usual one, made up front

    def _detector(self, n_levels: int):
        orb = self._by_levels.get(n_levels)
        if orb is None:
            c = self.config
            orb = self._by_levels[n_levels] = cv2.ORB_create(
                nfeatures=int(c.max_features),
                scaleFactor=float(c.orb_scale_factor),
                nlevels=int(n_levels),
                edgeThreshold=int(c.orb_edge_threshold),
                firstLevel=0,
                WTA_K=2,
                scoreType=cv2.ORB_HARRIS_SCORE,
                patchSize=int(c.orb_patch_size),
                fastThreshold=int(c.orb_fast_threshold),
            )
        return orb

    def extract(self, bgr: np.ndarray) -> LocalFeatures:
        small, scale = resize_max_side(bgr, self.config.max_side)
        grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        n = orb_levels(grey.shape[0], grey.shape[1], self.config.orb_scale_factor, self.config.orb_n_levels)
        kps, desc = self._detector(n).detectAndCompute(grey, None)
        if desc is None or len(kps) == 0:
            return LocalFeatures(np.zeros((0, 4), np.float32), np.zeros((0, 32), np.uint8), scale)
        kps, desc = _strongest(kps, desc, self.config.max_features)
        return LocalFeatures(_keypoint_rows(kps, scale), np.ascontiguousarray(desc, dtype=np.uint8), scale)


def scale_view(grey: np.ndarray, s: float) -> np.ndarray:
    """The scale-space view ``s`` (format 1.4) of the first view's grey image; ``s == 1.0`` is that image."""
    if s == 1.0:
        return grey
    h, w = grey.shape[:2]
    return cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


class SiftExtractor:
    """OpenCV SIFT with a feature cap, a maximum side, optional RootSIFT and optional scale-space views.

    With ``view_scales`` SIFT runs on each view with the same settings and the features of all views
    are returned together, view by view, their keypoints in the same frame as those of the first view.
    """

    def __init__(self, config: LocalFeatureConfig):
        self.config = _checked(config, "sift")
        self._sift = cv2.SIFT_create(nfeatures=int(config.max_features))

    def extract(self, bgr: np.ndarray) -> LocalFeatures:
        small, scale = resize_max_side(bgr, self.config.max_side)
        grey = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        rows, descs = [], []
        for s in self.config.view_scales or (1.0,):
            kps, desc = self._sift.detectAndCompute(scale_view(grey, float(s)), None)
            if desc is None or len(kps) == 0:
                continue
            kps, desc = _strongest(kps, desc, self.config.max_features)  # each view keeps at most max_features
            rows.append(_keypoint_rows(kps, scale * float(s)))  # / s: the first view's frame; / scale: the original's
            descs.append(desc.astype(np.float32, copy=False))
        if not rows:
            return LocalFeatures(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32), scale)
        desc = descs[0] if len(descs) == 1 else np.concatenate(descs)
        if self.config.rootsift:
            desc = rootsift(desc)
        keypoints = rows[0] if len(rows) == 1 else np.concatenate(rows)
        return LocalFeatures(keypoints, np.ascontiguousarray(desc, dtype=np.float32), scale)


def rootsift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then square root."""
    l1 = np.abs(desc).sum(axis=1, keepdims=True)
    l1[l1 == 0] = 1.0
    return np.sqrt(desc / l1).astype(np.float32)


def cnn_input(bgr: np.ndarray, model: ModelDescriptor) -> np.ndarray:
    """(1, 3, S, S) float32 network input: resize to S x S, RGB, (x - mean) / std."""
    s = int(model.input_size)
    resized = cv2.resize(bgr, (s, s), interpolation=cv2.INTER_AREA)
    rgb = resized[:, :, ::-1].astype(np.float32)
    mean = np.asarray(model.mean, np.float32)
    std = np.asarray(model.std, np.float32)
    x = (rgb - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])
