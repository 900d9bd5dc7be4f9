"""vforest bundle format: one memory-mappable file holding a whole vocabulary forest.

>>> from vforest.format import write_bundle, open_bundle
>>> write_bundle("site.vfb", content)          # atomic, deterministic
>>> with open_bundle("site.vfb") as b:           # O(1): header + metadata only
...     b.cluster(0).inverted.offsets           # decoded lazily, LRU-cached

See SPEC.md for the byte layout.
"""

from .errors import (
    BundleClosedError,
    BundleError,
    BundleIOError,
    BundleLimitError,
    CorruptBundleError,
    DecompressionError,
    ForeignFileError,
    InvalidContentError,
    TruncatedBundleError,
    UnsupportedVersionError,
)
from .layout import FILE_IDENTIFIER, FORMAT_VERSION, MAGIC
from .reader import Bundle, ClusterInfo, Header, Section, open_bundle
from .writer import write_bundle

__all__ = [
    "FILE_IDENTIFIER",
    "FORMAT_VERSION",
    "MAGIC",
    "Bundle",
    "BundleClosedError",
    "BundleError",
    "BundleIOError",
    "BundleLimitError",
    "ClusterInfo",
    "CorruptBundleError",
    "DecompressionError",
    "ForeignFileError",
    "Header",
    "InvalidContentError",
    "Section",
    "TruncatedBundleError",
    "UnsupportedVersionError",
    "open_bundle",
    "write_bundle",
]
