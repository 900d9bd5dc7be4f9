"""`vforest` console script: one entry point, one module per subcommand.

Each subcommand lives next to the code it drives and exposes
``main(argv: list[str]) -> int``.  Modules are imported lazily so that the
runtime subcommands work on a device without the builder's dependencies.
"""

from __future__ import annotations

import importlib
import os
import sys

# subcommand -> (module, one-line help, needs extra)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "inspect": ("vforest.format.inspect", "print a bundle's header, model, clusters and sections; verify checksums", ""),
    "query": ("vforest.sdk.query_cli", "answer 'where am I?' for images against a bundle", ""),
    "export-model": ("vforest.builder.export", "export VGG16 / EfficientNet-Lite0 to int8 ONNX", "build"),
    "build": ("vforest.builder.build", "build a vocabulary-forest bundle from images (+ metadata CSV)", "build"),
    "sweep": ("vforest.builder.sweep", "distortion / balance curves over k for the decomposition", "build"),
    "eval": ("vforest.builder.evaluation", "evaluate a bundle on a dataset (Recall@k, mAP, latency)", "build"),
    "trace": ("vforest.viewer.cli", "write a Rerun trace of queries against a bundle", "viewer"),
    "view": ("vforest.viewer.cli", "open a .rrd recording in the Rerun viewer", "viewer"),
    "keygen": ("vforest.format.signing", "make an Ed25519 key pair for signing bundles", "sign"),
    "sign": ("vforest.format.signing", "sign a bundle with an Ed25519 key (writes BUNDLE.sig)", "sign"),
    "verify": ("vforest.format.signing", "check that a bundle is signed by a trusted key", "sign"),
}
# subcommands whose module serves several commands: it gets the command name as argv[0]
_NAMED = {"trace", "view", "keygen", "sign", "verify"}


def _usage() -> str:
    lines = ["usage: vforest COMMAND [ARGS...]", "", "commands:"]
    for name, (_, help_, extra) in COMMANDS.items():
        note = f"  [needs vforest[{extra}]]" if extra else ""
        lines.append(f"  {name:<13} {help_}{note}")
    lines.append("")
    lines.append("Run `vforest COMMAND --help` for a command's options.")
    return "\n".join(lines)


BROKEN_PIPE = 141  # the shell's status for a process ended by SIGPIPE (128 + 13)


def _dispatch(argv: list[str]) -> int:
    """Run one subcommand; a KeyboardInterrupt propagates (after the one-line message).  When the reader of
    stdout goes away (``vforest inspect B | head -1``) the command ends quietly with :data:`BROKEN_PIPE`."""
    try:
        return _dispatch_command(argv)
    except BrokenPipeError:
        _drop_stdout()
        return BROKEN_PIPE


def _drop_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush does not fail on the closed pipe again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _dispatch_command(argv: list[str]) -> int:
    if sys.stdout is None:  # started with stdout closed (`vforest inspect B >&-`): its output would be lost
        if sys.stderr is not None:
            print("vforest: error: standard output is closed", file=sys.stderr)
        return 2
    if not argv:
        print(_usage(), file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from importlib.metadata import version

        print(version("vforest"))
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"vforest: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _, extra = COMMANDS[name]
    args = [name, *argv[1:]] if name in _NAMED else argv[1:]
    try:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            if _SIGINT_SEEN.is_set():
                # Ctrl-C inside a compiled extension's initialisation surfaces as an ImportError
                # ("initialization failed"); it is an interruption, not a missing dependency.
                raise KeyboardInterrupt from None
            hint = f" (install it with: pip install 'vforest[{extra}]')" if extra else ""
            print(f"vforest {name}: a dependency is missing: {exc}{hint}", file=sys.stderr)
            return 2
        try:
            return int(module.main(args) or 0)
        except BrokenPipeError:
            raise
        except (ValueError, OSError) as exc:
            if _SIGINT_SEEN.is_set():
                raise KeyboardInterrupt from None
            # Our own errors (BundleError, ImageError, BuildError, ...) subclass these;
            # the message says what is wrong, so no traceback.
            print(_one_line(f"vforest {name}: error: {exc}"), file=sys.stderr)
            return 2
        except MemoryError:
            if _SIGINT_SEEN.is_set():
                raise KeyboardInterrupt from None
            print(f"vforest {name}: error: out of memory", file=sys.stderr)
            return 2
        except Exception as exc:  # a library's own exception type (cv2.error, csv.Error, ...) that escaped
            if _SIGINT_SEEN.is_set():
                raise KeyboardInterrupt from None
            if os.environ.get("VFOREST_TRACEBACK"):
                raise
            print(_one_line(f"vforest {name}: error: {type(exc).__module__}.{type(exc).__name__}: {exc} "
                            f"(an unexpected error; VFOREST_TRACEBACK=1 shows where)"), file=sys.stderr)
            return 70
    except KeyboardInterrupt:
        print(f"vforest {name}: interrupted", file=sys.stderr)
        raise


def _one_line(text: str) -> str:
    """An error message as one line with control characters escaped (it may quote bundle strings)."""
    from vforest.format.text import printable

    return printable(" ".join(str(text).split("\n")).strip())


def _quiet_libraries() -> None:
    """OpenCV logs decoder complaints on stderr; the CLI reports errors itself, one line each.  cv2 is already
    imported (by vforest.sdk), so its environment variable is read too late: set the level directly, unless the
    user chose one."""
    if "OPENCV_LOG_LEVEL" in os.environ:
        return
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def _printable_streams() -> None:
    """A terminal or pipe that cannot encode a character (PYTHONIOENCODING=ascii, a place named 'café') gets
    it as an escape; otherwise the command computed its answer and then failed printing it."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):
            pass


def main(argv: list[str] | None = None) -> int:
    """Run ``vforest ARGS...`` in this process and return its exit status (130 when interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    _printable_streams()
    _quiet_libraries()
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:
        return 130


class _SigintFlag:
    """Set by the process entry point's SIGINT handler, so a Ctrl-C that a library turned into another
    exception is still reported as an interruption."""

    def __init__(self) -> None:
        self._seen = False

    def set(self) -> None:
        self._seen = True

    def is_set(self) -> bool:
        return self._seen


_SIGINT_SEEN = _SigintFlag()


def _on_sigint(signum, frame):  # pragma: no cover - exercised through subprocesses
    _SIGINT_SEEN.set()
    raise KeyboardInterrupt


def _quiet_keyboard_interrupt_hook(exc_type, exc, tb):  # pragma: no cover - runs at interpreter exit
    if issubclass(exc_type, KeyboardInterrupt):
        return  # the one-line "interrupted" message was already printed
    sys.__excepthook__(exc_type, exc, tb)


def run() -> None:
    """The ``vforest`` console script.

    An interrupted command (Ctrl-C / SIGINT) prints one line, lets every ``finally`` clean up (a build
    removes its temporary file), and then ends the process the conventional way, killed by SIGINT
    after normal interpreter shutdown, so a calling shell or script sees an interruption (``$?`` is 130)
    and stops too.  Doing this deliberately, rather than returning 130, keeps the exit deterministic:
    CPython also ends by SIGINT whenever a KeyboardInterrupt once escaped code run by a C extension.
    """
    import signal

    signal.signal(signal.SIGINT, _on_sigint)
    _printable_streams()
    _quiet_libraries()
    try:
        code = _dispatch(list(sys.argv[1:]))
    except KeyboardInterrupt:
        sys.excepthook = _quiet_keyboard_interrupt_hook
        raise
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
