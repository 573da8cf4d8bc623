"""Checks of the files and folders a command writes, before any work (standard library only, so
that the command line can run them without importing JAX)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from mjxgrip.config import InputError

__all__ = ["check_writable_dir", "check_writable_file"]


def _probe(folder: Path, what: str) -> None:
    """Create and remove a temp file in `folder`: the one test that also holds for root, ACLs
    and read-only file systems (`os.access` answers for none of them)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".mjxgrip-probe-", dir=folder)
    except OSError as e:
        raise InputError(f"{what} {str(folder)!r} is not writable: {e.strerror or e}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def check_writable_dir(path: str | Path, what: str = "--out", *, create: bool = True) -> Path:
    """Check that `path` is (or can be made) a folder this process can write into.

    Args:
      path: the output folder.
      what: how the message names it (an option, e.g. "--out").
      create: create the folder (and its parents) if missing; else only check that the nearest
        existing parent is a writable folder.

    Returns:
      `Path(path)`.

    Raises:
      InputError naming `what` and the path: a file (or other non-folder) is in the way, or the
      folder (or its nearest existing parent) cannot be written.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{what} {str(p)!r} is a file, not a folder: give a folder path")
    if p.is_dir():
        _probe(p, what)
        return p
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{what} {str(p)!r}: {str(parent)!r} is a file, not a folder")
    if not create:
        _probe(parent, what)
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{what} {str(p)!r} cannot be created: {e.strerror or e}") from None
    _probe(p, what)
    return p


def check_writable_file(path: str | Path, what: str = "--out") -> Path:
    """Check that the file `path` can be written (created or replaced); creates no file.

    Raises:
      InputError naming `what`: a folder is in the way, or its folder cannot be written.
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{what} {str(p)!r} is a folder, not a file: give a file path")
    check_writable_dir(p.parent if str(p.parent) else ".", what, create=False)
    if p.exists() and not os.access(p, os.W_OK):
        raise InputError(f"{what} {str(p)!r} is not writable")
    return p


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically: a temp file in the same folder, fsync, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
