"""Atomic file writes, and one clear error for a folder that cannot be written.

Every file gamdtp writes for a user (cache files, checkpoints, submission files and their parts) goes
through :func:`atomic_path`: the content is written to a hidden temporary file in the target's own
folder, made durable with ``fsync`` and moved into place with ``os.replace``. A reader therefore sees
the old file or the new one, never a half-written one; when the write fails (a full disk, a
read-only folder, a file where the folder should be), the temporary file is removed, the old file is
left as it was, and the ``OSError`` becomes an :class:`UnwritableFolderError` whose one-line message
names the folder and the problem.
"""

from __future__ import annotations

import contextlib
import errno
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

TMP_MARK = ".tmp"
"""Every temporary file is ``.<name>.<pid>.<random>.tmp<suffix>``."""


class UnwritableFolderError(OSError):
    """A folder that gamdtp has to write into cannot be written (full, read-only, not a folder, ...).

    It is an ``OSError`` with the original ``errno``; ``folder`` is the folder and ``what`` the kind
    of file that was being written.
    """

    def __init__(self, folder: str | os.PathLike[str], what: str, reason: str, code: int | None = None) -> None:
        super().__init__(code, reason)
        self.folder, self.what, self.reason = str(folder), what, reason
        self.code = code

    def __str__(self) -> str:
        return (
            f"cannot write {self.what} into {self.folder}: {self.reason}; free space there or make it writable, or "
            "choose another folder (nothing was left half-written)"
        )

    def __reduce__(self) -> tuple[type, tuple[str, str, str, int | None]]:
        return (type(self), (self.folder, self.what, self.reason, self.code))


def unwritable(folder: str | os.PathLike[str], what: str, error: OSError) -> UnwritableFolderError:
    """The :class:`UnwritableFolderError` for ``error``, raised while writing ``what`` into ``folder``."""
    if isinstance(error, UnwritableFolderError):
        return error
    if isinstance(error, (FileExistsError, NotADirectoryError)) and error.filename:
        reason = f"{error.filename} is in the way (a file, not a folder)"
    else:
        name = errno.errorcode.get(error.errno or 0)
        reason = f"{error.strerror or error}" + (f" [{name}]" if name else "")
    return UnwritableFolderError(folder, what, reason, error.errno)


def make_folder(folder: str | os.PathLike[str], what: str) -> Path:
    """``mkdir -p folder``, raising :class:`UnwritableFolderError` when it cannot be made."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise unwritable(folder, what, error) from error
    return folder


def temporary_name(path: Path, suffix: str = "") -> Path:
    """A fresh hidden temporary file next to ``path``."""
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}{TMP_MARK}{suffix}")


def is_temporary(name: str) -> bool:
    """Whether a file name is one of :func:`temporary_name`'s."""
    return name.startswith(".") and TMP_MARK in name


def _fsync(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], what: str, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write; when the block ends it replaces ``path`` atomically.

    ``suffix`` ends the temporary name (for writers that insist on an extension, e.g. ``.npz``).
    The folder is made when missing. On any failure the temporary file is removed and ``path`` is
    untouched; an ``OSError`` is raised as :class:`UnwritableFolderError` naming the folder.
    """
    path = Path(path)
    make_folder(path.parent, what)
    temporary = temporary_name(path, suffix)
    try:
        yield temporary
        _fsync(temporary)
        os.replace(temporary, path)
        _fsync(path.parent)
    except BaseException as error:
        temporary.unlink(missing_ok=True)
        if isinstance(error, OSError):
            raise unwritable(path.parent, what, error) from error
        raise
