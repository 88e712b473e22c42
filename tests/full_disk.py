"""Simulated full and read-only disks, for the tests of folders that cannot be written.

The tests run as root, for whom ``chmod`` makes nothing read-only, and a real full disk cannot be
made in a test. :func:`full_disk` therefore patches Python's ``open`` (``builtins.open`` and
``io.open``, which ``zipfile``, ``numpy`` and ``fsspec`` use): files opened for writing under a
folder accept ``room`` more bytes in all, then every write fails with ``ENOSPC`` after writing what
still fits, as a real full disk does. The folder is also made to look like another file system:
``os.rename`` / ``os.replace`` between it and any other folder fail with ``EXDEV``, as they do on a
cluster whose ``/tmp`` is local and whose run folders are on a network disk. :func:`read_only_disk`
makes every open for writing under the folder fail with ``EROFS``. Writers outside Python's
``open`` (``h5py``, ``pyarrow``, ``torch.save`` to a path) are not covered: a regular file in place of
the folder is the real unwritable path that covers them.
"""

from __future__ import annotations

import builtins
import errno
import io
import os
import shutil
from pathlib import Path
from typing import Any, Self

import pytest

_OPEN = builtins.open
_RENAME, _REPLACE = os.rename, os.replace


def _inside(path: Any, folder: Path) -> bool:
    try:
        return Path(os.fspath(path)).absolute().is_relative_to(folder)
    except TypeError:  # a file descriptor
        return False


def _writing(mode: str) -> bool:
    return any(flag in mode for flag in "wax+")


class _FullFile:
    """A file on the full disk: ``write`` stores what fits in the shared ``room`` and then fails."""

    def __init__(self, handle: Any, room: list[int], name: str) -> None:
        self._handle, self._room, self._name = handle, room, name

    def write(self, data: Any) -> int:
        size = len(data) if isinstance(data, str) else memoryview(data).nbytes
        if size <= self._room[0]:
            self._room[0] -= size
            return self._handle.write(data)
        fits = self._room[0]
        if fits:
            self._handle.write(data[:fits] if isinstance(data, str) else memoryview(data).cast("B")[:fits])
        self._room[0] = 0
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self._name)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self._handle.close()

    def __iter__(self) -> Any:
        return iter(self._handle)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._handle, name)


def _cross_device(real: Any, folder: Path) -> Any:
    def move(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
        if _inside(src, folder) != _inside(dst, folder):
            raise OSError(errno.EXDEV, os.strerror(errno.EXDEV), os.fspath(src), None, os.fspath(dst))
        real(src, dst, *args, **kwargs)

    return move


def full_disk(monkeypatch: pytest.MonkeyPatch, folder: Path, room: int = 0) -> list[int]:
    """Make ``folder`` a full disk with ``room`` bytes left; returns the mutable ``[bytes left]``."""
    folder = Path(folder).absolute()
    left = [room]

    def fake_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        handle = _OPEN(file, mode, *args, **kwargs)
        if _writing(mode) and _inside(file, folder):
            return _FullFile(handle, left, os.fspath(file))
        return handle

    for target in (builtins, io):
        monkeypatch.setattr(target, "open", fake_open)
    monkeypatch.setattr(shutil, "_USE_CP_SENDFILE", False)  # copies go through write(), not the kernel
    monkeypatch.setattr(os, "rename", _cross_device(_RENAME, folder))
    monkeypatch.setattr(os, "replace", _cross_device(_REPLACE, folder))
    return left


def read_only_disk(monkeypatch: pytest.MonkeyPatch, folder: Path) -> None:
    """Make every open for writing under ``folder`` fail with ``EROFS``."""
    folder = Path(folder).absolute()

    def fake_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if _writing(mode) and _inside(file, folder):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(file))
        return _OPEN(file, mode, *args, **kwargs)

    for target in (builtins, io):
        monkeypatch.setattr(target, "open", fake_open)
