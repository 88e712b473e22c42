"""Locks that let several processes share one cache folder: builders one at a time, readers safe.

Two advisory ``flock`` locks sit next to a split's cache folder ``<root>/<name>/``:

* ``<root>/.<name>.lock``, held exclusively by the process that builds the folder
  (:func:`building`): a second ``gamdtp preprocess`` (or a training run that has to convert) waits
  for the first, with a message, and then finds its work done;
* ``<root>/.<name>.readers``, held shared by every process that reads the folder (a
  :class:`~datamodules.dataset.ScenarioDataset` holds a :class:`ReaderLease` while it exists), and
  exclusively, for a moment, by a build that is about to delete the folder's files (:func:`rebuilding`:
  ``--force``, or a cache of another version or options). Such a build gives up with
  :class:`CacheBusyError` while another process reads the folder, so a running training never has its
  files replaced under it, and never reads files of two versions.

Within one process, readers and a rebuild do not exclude each other (the caller owns both). The locks
are released by the kernel when a process dies, so a killed run never leaves a folder locked. Where
``fcntl`` is missing (not POSIX) there are no locks: one run per folder is then the user's job.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from datamodules.atomic import UnwritableFolderError, make_folder, unwritable
from datamodules.cache import WHAT

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

REBUILD_GRACE_S = 5.0
"""How long a rebuild waits for readers to let go before it gives up (a process that only checks a
stale manifest holds the readers' lock for milliseconds)."""


class CacheBusyError(RuntimeError):
    """A cache folder cannot be rebuilt now: another process is reading it.

    Attributes:
        directory: the cache folder.
    """

    def __init__(self, directory: str | os.PathLike[str], why: str) -> None:
        self.directory = str(directory)
        self.why = why
        super().__init__(
            f"{self.directory}: {why}, and another process is reading this cache (a training or evaluation run); "
            "rebuilding it would delete files under that run. Wait until it ends, or give this run another cache "
            "folder (--cache-dir / data.cache_dir)"
        )

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.directory, self.why))


def lock_path(directory: Path, kind: str) -> Path:
    """``<parent>/.<name>.<kind>``: the lock file of a cache folder."""
    return directory.parent / f".{directory.name}.{kind}"


def _open_lock(directory: Path, kind: str) -> BinaryIO:
    """The lock file, made where missing (``UnwritableFolderError`` naming the folder if it cannot be)."""
    path = lock_path(directory, kind)
    make_folder(path.parent, WHAT)
    try:
        return open(path, "a+b")
    except OSError as error:
        raise unwritable(path.parent, WHAT, error) from error


def _open_readers_lock(directory: Path) -> BinaryIO | None:
    """The readers' lock file; opened read-only, or ``None``, where the cache cannot be written (a
    read-only copy can be read, and nobody can rebuild it under this process)."""
    try:
        return _open_lock(directory, "readers")
    except UnwritableFolderError:
        try:
            return open(lock_path(directory, "readers"), "rb")
        except OSError:
            return None


def _flock(handle: BinaryIO, operation: int, waiting: str) -> None:
    """``flock`` without blocking first; if that fails, log ``waiting`` and block."""
    try:
        fcntl.flock(handle.fileno(), operation | fcntl.LOCK_NB)
    except BlockingIOError:
        log.warning("%s", waiting)
        fcntl.flock(handle.fileno(), operation)


@contextlib.contextmanager
def building(directory: Path) -> Iterator[None]:
    """Hold the build lock of ``directory``: two builds of one folder never overlap (the second waits)."""
    with _open_lock(directory, "lock") as handle:
        if fcntl is not None:
            _flock(handle, fcntl.LOCK_EX, f"waiting for another preprocessing run to finish {directory}")
        yield


@dataclass
class _Lease:
    handle: BinaryIO | None  # None: a cache that cannot be written, read without a lock
    count: int
    pid: int


_leases: dict[Path, _Lease] = {}
_guard = threading.Lock()


def _own_lease(directory: Path) -> _Lease | None:
    lease = _leases.get(directory)
    return lease if lease is not None and lease.pid == os.getpid() else None  # not a forked parent's


def acquire_reader(directory: Path) -> None:
    """Start reading ``directory`` (shared lock; waits while another process is rebuilding it)."""
    directory = Path(directory).absolute()
    with _guard:
        lease = _own_lease(directory)
        if lease is not None:
            lease.count += 1
            return
        handle = _open_readers_lock(directory)
        if fcntl is not None and handle is not None:
            try:
                _flock(handle, fcntl.LOCK_SH, f"waiting for another process to finish rebuilding {directory}")
            except BaseException:
                handle.close()
                raise
        _leases[directory] = _Lease(handle, 1, os.getpid())


def release_reader(directory: Path) -> None:
    """Stop reading ``directory`` (the last reader of this process releases the lock)."""
    directory = Path(directory).absolute()
    with _guard:
        lease = _own_lease(directory)
        if lease is None:
            return  # a forked child's copy of its parent's lease: the parent releases it
        lease.count -= 1
        if lease.count == 0:
            del _leases[directory]
            if lease.handle is not None:
                lease.handle.close()  # closing the file releases the lock


class ReaderLease:
    """Owns one reader lease of ``directory`` (taken by :func:`acquire_reader`) until it is released or
    garbage-collected. Copies of the owner share it; a pickled copy (a worker started with spawn) holds
    none: its parent holds the lease."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory).absolute()
        self._finalizer = weakref.finalize(self, release_reader, self.directory)

    def release(self) -> None:
        self._finalizer()

    def __reduce__(self) -> tuple[type, tuple[()]]:
        return (type(None), ())  # unpickles as None


@contextlib.contextmanager
def rebuilding(directory: Path, why: str, grace_s: float | None = None) -> Iterator[None]:
    """Make sure no other process reads ``directory`` while the block deletes its files.

    Call it while holding :func:`building`. Waits up to ``grace_s`` seconds (default :data:`REBUILD_GRACE_S`)
    for readers to let go.

    Raises:
        CacheBusyError: another process still reads the folder; ``why`` says why it was to be rebuilt.
    """
    if fcntl is None:
        yield
        return
    directory = Path(directory).absolute()
    with _guard:
        lease = _own_lease(directory)
        if lease is not None and lease.handle is None:
            lease = None  # read without a lock: the rebuild opens the file for writing (and says if it cannot)
        handle = lease.handle if lease is not None else _open_lock(directory, "readers")
        if lease is not None:  # this process's own readers do not count; the build lock keeps other builds out
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
    deadline = time.monotonic() + (REBUILD_GRACE_S if grace_s is None else grace_s)
    while True:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() < deadline:
                time.sleep(0.05)
                continue
            _end_rebuild(handle, lease)
            raise CacheBusyError(directory, why) from None
    try:
        yield
    finally:
        _end_rebuild(handle, lease)


def _end_rebuild(handle: BinaryIO, lease: _Lease | None) -> None:
    if lease is not None:
        fcntl.flock(handle.fileno(), fcntl.LOCK_SH)  # back to this process's readers' shared lock
    else:
        handle.close()
