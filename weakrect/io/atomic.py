"""Atomic writes: a file is written under a temporary name, flushed to disk and renamed into place,
so a crash never leaves a file under its final name that looks complete but is not."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import InputError

PARTIAL_SUFFIX = ".partial"


def partial_path(path: str | os.PathLike) -> Path:
    """The temporary name ``path`` is written under: ``<name>.partial``."""
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


def why(exc: BaseException, path: str | os.PathLike) -> str:
    """Why writing ``path`` failed, for a message: the error's own reason (its ``strerror``, or its
    first line) and the space left on the disk that holds ``path``."""
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).splitlines()[0]
    try:
        return f"{reason}; {shutil.disk_usage(Path(path).parent).free / 2**20:.0f} MiB free on its disk"
    except OSError:
        return reason


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, unique: bool = False, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; on success it is renamed to ``path``, on
    an exception it is deleted. ``unique`` adds the process id to the temporary name, for files that
    several processes may write at once (the same content either way). ``durable`` flushes the file
    and the rename to disk; caches that are checked when read and recomputed when damaged skip it."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}{PARTIAL_SUFFIX}") if unique else partial_path(path)
    try:
        yield tmp
        if durable:
            fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if durable:
        fsync_dir(path.parent)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, data: Any, indent: int | None = 2) -> None:
    """Write ``data`` as JSON (with a final newline) to ``path`` atomically."""
    write_text(path, json.dumps(data, indent=indent) + "\n")


def fsync(path: str | os.PathLike) -> None:
    """Flush a file's content to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename) to disk, where the filesystem allows it."""
    with contextlib.suppress(OSError):  # some filesystems refuse fsync on directories
        fsync(path)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, replace: bool = False) -> Iterator[Path]:
    """Build a folder under a fresh hidden name beside ``path`` (``.NAME.XXXX.partial``, never a
    folder of the user's) and rename it to ``path`` when the block ends without an exception; else
    remove it. InputError unless ``path`` is new or an empty folder, or ``replace`` (the caller has
    checked that the folder is its own to replace): then the old folder is moved aside only once the
    new one is complete, and removed after the new one took its name. The folder gets the permissions
    of one made by ``mkdir`` (not ``mkdtemp``'s 0700)."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or (any(path.iterdir()) and not replace)):
        raise InputError(f"{path} exists and is not an empty folder")
    for above in [path.parent, *path.parent.parents]:  # the nearest existing folder above must be one
        if above.exists():
            if not above.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(above))
            break
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        yield tmp
        old = None
        if path.exists():
            if any(path.iterdir()):
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
                os.replace(path, old / path.name)
            else:
                path.rmdir()
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
