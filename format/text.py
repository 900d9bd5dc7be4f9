"""Strings from a bundle made safe to print on a terminal.

A bundle is untrusted: its place labels, image ids, producer and model strings could carry
ESC sequences (clear the screen, retitle the window, fake output), BEL, or bidirectional
overrides that reorder what a reader sees.  :func:`printable` shows every such character
escaped instead (``\\x1b``, ``\\u202e``), leaving ordinary text, accents included, as it is.

:func:`strict_json` writes JSON that strict parsers accept (no NaN or Infinity tokens).
"""

from __future__ import annotations

import unicodedata

# control (Cc), format (Cf: bidi overrides, zero-width), surrogate, private-use, line/paragraph separators
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Co", "Zl", "Zp"})


def _escape(ch: str) -> str:
    o = ord(ch)
    return f"\\x{o:02x}" if o < 0x100 else (f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}")


def printable(value: object) -> str:
    """``str(value)`` with control and format characters escaped; one line, nothing a terminal acts on."""
    text = value if isinstance(value, str) else str(value)
    if text.isprintable() and text.isascii():
        return text
    return "".join(_escape(c) if unicodedata.category(c) in _UNSAFE_CATEGORIES else c for c in text)


def _finite_only(value):
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {k: _finite_only(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_only(v) for v in value]
    return value


def strict_json(value, **dumps_kw) -> str:
    """``json.dumps`` that any JSON parser reads: a NaN or infinite float (a mean over no queries, say) is
    written as null, since the NaN and Infinity tokens Python writes by default are not JSON."""
    import json

    return json.dumps(_finite_only(value), allow_nan=False, **dumps_kw)
