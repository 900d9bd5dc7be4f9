"""The one atomic file writer of the project: temporary file beside the target, fsync, rename.

Every file vforest writes (bundles, signatures, keys, models, reports, CSVs, plots, feature cache
entries, and Rerun recordings, which rerun-sdk writes to a :func:`staged_path`) goes through
:func:`atomic_output`, :func:`write_atomic` or :func:`staged_path`, so a reader of the target sees the
old file or the new one, never a partial one.

The temporary file is ``.<name>.<pid>-<random>.tmp`` in the target's folder.  A process killed
before its rename (SIGKILL, power loss) leaves that file behind; the next write of the same
target removes every such file whose process id is no longer running (a live writer's file is
left alone).  The pid in the name is what makes an orphan recognisable.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import BinaryIO, Iterator, Union

PathLike = Union[str, "os.PathLike[str]"]

_SUFFIX = ".tmp"


def temp_name(target: Path, pid: int | None = None) -> str:
    """The temporary file name a write of ``target`` by process ``pid`` uses."""
    return f".{target.name}.{os.getpid() if pid is None else int(pid)}-{secrets.token_hex(4)}{_SUFFIX}"


def _pid_of(name: str, target_name: str | None) -> int | None:
    """The writer's pid encoded in a temporary file name of ``target_name`` (any target when None), or None."""
    if not (name.startswith(".") and name.endswith(_SUFFIX)):
        return None
    if target_name is not None:
        prefix = f".{target_name}."
        if not name.startswith(prefix):
            return None
        middle = name[len(prefix) : -len(_SUFFIX)]
    else:
        middle = name[:-len(_SUFFIX)].rpartition(".")[2]
    pid, dash, tag = middle.partition("-")
    if not dash or not pid.isdigit() or len(tag) != 8:
        return None
    return int(pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's), or we cannot tell: keep its file
    return True


def remove_stale_temporaries(target: PathLike) -> list[Path]:
    """Remove the temporary files of ``target`` left by writers that are no longer running.

    Returns the removed paths.  Does nothing on Windows, where a pid cannot be probed safely.
    """
    target = Path(target)
    return _remove_stale(target.parent if str(target.parent) else Path("."), target.name)


def remove_stale_temporaries_in(folder: PathLike) -> list[Path]:
    """Remove the temporary files of every target in ``folder`` whose writers are no longer running
    (for a folder of many small files written with ``atomic_output(..., clean_stale=False)``)."""
    return _remove_stale(Path(folder), None)


def _remove_stale(parent: Path, target_name: str | None) -> list[Path]:
    if os.name == "nt":
        return []
    removed: list[Path] = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for entry in entries:
        pid = _pid_of(entry.name, target_name)
        if pid is None or pid == os.getpid() or _alive(pid):
            continue
        try:
            mode = entry.stat(follow_symlinks=False).st_mode
            if stat.S_ISREG(mode) or stat.S_ISFIFO(mode):  # a FIFO: a killed trace's pipe (viewer's SinkPump)
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


def _fsync_folder(parent: Path) -> None:
    """Make a rename in ``parent`` durable (best effort: not all platforms allow opening a folder)."""
    try:
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


class OutputPathError(ValueError):
    """An output path vforest will not write: an existing directory, device, FIFO or socket, or a folder that
    does not exist."""


def check_output_path(target: PathLike) -> Path:
    """``target`` as a Path when a file may be written there atomically, else :class:`OutputPathError`.

    Writers call it before their work (a command fails in a second, not after the job); :func:`staged_path`
    calls it again before every write.  Renaming over a device node would replace the node itself (as root,
    ``--json /dev/full`` turned /dev/full into a JSON file), so only a regular file (or a link, which the
    rename replaces) may already be there."""
    path = Path(target)
    if not str(path) or path.name in ("", ".", ".."):
        raise OutputPathError(f"{str(path)!r} is not a file path to write")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputPathError(f"cannot write {path}: {exc.strerror or exc}") from None
    if st is not None and not (stat.S_ISREG(st.st_mode) or stat.S_ISLNK(st.st_mode)):
        what = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise OutputPathError(f"cannot write {path}: it is {what}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputPathError(f"cannot write {path}: its folder does not exist")
    return path


@contextlib.contextmanager
def atomic_output(target: PathLike, *, clean_stale: bool = True) -> Iterator[BinaryIO]:
    """Yield a binary file; when the block ends normally it replaces ``target`` atomically.

    The data is fsynced before the rename and the folder after it (best effort).  If the block
    raises (or is interrupted), the temporary file is removed and ``target`` is left untouched.
    Stale temporary files of ``target`` from dead writers are removed first (``clean_stale``; a
    writer of many files in one folder cleans it once with :func:`remove_stale_temporaries_in`).
    """
    target = Path(target)
    with staged_path(target, clean_stale=clean_stale) as tmp:
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)  # umask applies
        except OSError as exc:
            why = "its folder does not exist" if isinstance(exc, FileNotFoundError) else (exc.strerror or str(exc))
            raise type(exc)(exc.errno, f"cannot write {target}: {why}") from None
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


@contextlib.contextmanager
def staged_path(target: PathLike, *, clean_stale: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``target`` for a writer that writes, rereads and rewrites a whole file by
    name (the builder: bundle, self-test, bundle again); when the block ends normally the file there replaces
    ``target`` atomically, and if the block raises (or is interrupted) it is removed and ``target`` is left
    untouched.  The path has the helper's temporary-file name, so a killed writer's file is an orphan the next
    write of ``target`` removes (``clean_stale``: as for :func:`atomic_output`)."""
    target = check_output_path(target)
    parent = target.parent if str(target.parent) else Path(".")
    if clean_stale:
        remove_stale_temporaries(target)
    tmp = parent / temp_name(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_folder(parent)


def write_atomic(target: PathLike, data: Union[bytes, bytearray, memoryview, str], *, encoding: str = "utf-8") -> None:
    """Write ``data`` (bytes, or text encoded with ``encoding``) to ``target`` atomically."""
    payload = data.encode(encoding) if isinstance(data, str) else data
    with atomic_output(target) as f:
        f.write(payload)
