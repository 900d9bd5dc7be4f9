"""Exception types of the bundle format.

Everything a reader raises because of the *bytes* of a bundle is a
:class:`BundleError` (a :class:`ValueError`), with a message saying what is
wrong and where.  :class:`InvalidContentError` is raised by the writer for a
:class:`~vforest.format.model.BundleContent` it refuses to serialise.
"""

from __future__ import annotations


class BundleError(ValueError):
    """A bundle file cannot be read: base class of every reader error."""


class BundleIOError(BundleError):
    """The path cannot be opened as a file (missing, a directory, no permission)."""


class ForeignFileError(BundleError):
    """The file is not a vforest bundle (wrong magic or file identifier)."""


class TruncatedBundleError(BundleError):
    """The file is shorter than its header says (or too short to hold a header)."""


class CorruptBundleError(BundleError):
    """A checksum, offset, length, count, shape or dtype is inconsistent."""


class UnsupportedVersionError(BundleError):
    """The bundle's major format version is newer than this reader's."""


class DecompressionError(CorruptBundleError):
    """A compressed section is malformed or decodes to a size other than declared."""


class BundleLimitError(BundleError):
    """The bundle declares more than this reader allows (a size limit, or memory it cannot get)."""


class BundleClosedError(BundleError):
    """The bundle was used after :meth:`Bundle.close`."""


class InvalidContentError(ValueError):
    """The writer refuses a BundleContent (inconsistent shapes, counts, dtypes...)."""
