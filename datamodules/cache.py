"""The on-disk scenario cache: file format, atomic writes, versioning and the manifest.

A cache folder holds one split of one dataset::

    <cache_dir>/<dataset>_<split>/
        cache.json        header, written first: format version and the options fingerprint
        <key>.pt          one scenario each (see below)
        manifest.json     written last, atomically: the keys in order, file sizes, counted skips

Every file is written to a hidden temporary file in the same folder, flushed to disk with
``fsync`` and moved into place with ``os.replace``, so a reader never sees a half-written file:
after a crash a scenario file is either complete or absent (a leftover ``.*.tmp`` is removed on the
next run). A folder that cannot be written (full, read-only, a file in its place) stops the run with
:class:`~datamodules.atomic.UnwritableFolderError`, one line naming the folder, and leaves nothing
half-written. ``manifest.json`` is written only once every key of its build has been converted or
counted as a skip, and lists exactly those, so a split's length is known without looking at the raw
files again. A build that deletes files (a rebuild) removes the manifest first; one that only adds the
missing scenarios to a current folder leaves the previous manifest, still true, until it replaces it
(another process reading the folder meanwhile finds a complete cache).

A scenario file is ``torch.save`` of a plain dictionary (strings, ints and tensors only)::

    {"format": "gamdtp-scenario", "version": CACHE_VERSION, "graph_layout": LAYOUT_VERSION,
     "fingerprint": <hex>, "key": <key>, "data": graph_to_dict(ScenarioData)}

and is loaded with ``torch.load(weights_only=True)``: nothing in a cache is unpickled, so a
crafted file is refused (:class:`CacheFileError`) instead of running code. A file of another cache
version or graph layout is refused too (one line naming both and "rebuild the cache"), even read
without its build's fingerprint; files written before ``graph_layout`` was recorded are checked by
the fingerprint alone.

The *fingerprint* hashes :data:`CACHE_VERSION`, the graph layout version (when
:mod:`datamodules.graph` defines ``LAYOUT_VERSION``), the dataset, the split and the source's
options. Bump :data:`CACHE_VERSION` whenever the cached layout changes: an existing cache with
another fingerprint is then rebuilt, with a message that says why.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from datamodules import atomic
from datamodules.atomic import TMP_MARK, atomic_path

if TYPE_CHECKING:
    from datamodules.sources import ScenarioSource

CACHE_VERSION = 1
"""Version of the cached scenario layout; bump it when graph.py's output or this format changes."""

FILE_FORMAT = "gamdtp-scenario"
MANIFEST_FORMAT = "gamdtp-cache-manifest"
HEADER_NAME = "cache.json"
MANIFEST_NAME = "manifest.json"
SUFFIX = ".pt"
TMP_SUFFIX = TMP_MARK
WHAT = "the scenario cache"
"""What the cache writes, in :class:`~datamodules.atomic.UnwritableFolderError` messages."""


class CacheFileError(ValueError):
    """A cache file cannot be used: refused by the safe loader, corrupt, or from another build.

    Attributes:
        path: the file.
        reason: what is wrong with it, in words.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.path, self.reason))


def graph_layout_version() -> object:
    """``datamodules.graph.LAYOUT_VERSION`` if the graph builder defines one, else ``None``."""
    from datamodules import graph

    return getattr(graph, "LAYOUT_VERSION", None)


def fingerprint(dataset: str, split: str, options: Mapping[str, Any]) -> str:
    """A hex digest of everything that decides the content of a cache folder."""
    identity = {
        "cache_version": CACHE_VERSION,
        "graph_layout": graph_layout_version(),
        "dataset": dataset,
        "split": split,
        "options": dict(options),
    }
    text = json.dumps(identity, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def atomic_write(path: Path, write: Any) -> int:
    """Write ``path`` atomically (:func:`datamodules.atomic.atomic_path`): ``write(file)`` fills a buffer
    whose bytes go to a temporary file in the same folder that then replaces ``path``; returns the
    number of bytes. (The buffer first: ``torch.save`` into a file that fails to grow reports a vague
    ``RuntimeError``, a plain write the ``OSError`` itself.)

    Raises:
        UnwritableFolderError: naming the folder, when it cannot be written (no temporary file is
            left behind).
    """
    buffer = io.BytesIO()
    write(buffer)
    with atomic_path(path, WHAT) as temporary, open(temporary, "wb") as handle:
        handle.write(buffer.getbuffer())
    return buffer.getbuffer().nbytes


def write_json(path: Path, content: Mapping[str, Any]) -> None:
    """Write a JSON file atomically (and make the rename durable)."""
    text = json.dumps(content, indent=1, sort_keys=True).encode()
    atomic_write(path, lambda handle: handle.write(text))


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``, ``None`` if it does not exist; ``CacheFileError`` if corrupt."""
    try:
        content = json.loads(path.read_text())
    except (FileNotFoundError, NotADirectoryError):  # no such file (or a file where its folder should be)
        return None
    except (OSError, ValueError) as error:
        raise CacheFileError(path, f"unreadable cache metadata ({error}); delete the folder to rebuild") from error
    if not isinstance(content, dict):
        raise CacheFileError(path, "cache metadata is not a JSON object; delete the folder to rebuild")
    return content


def save_scenario(path: Path, key: str, fingerprint_: str, data: Mapping[str, Any]) -> int:
    """Save one scenario dictionary atomically; returns the file size in bytes."""
    payload = {
        "format": FILE_FORMAT,
        "version": CACHE_VERSION,
        "graph_layout": graph_layout_version(),
        "fingerprint": fingerprint_,
        "key": key,
        "data": dict(data),
    }
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def load_scenario(path: str | os.PathLike[str], expected_fingerprint: str | None = None) -> dict[str, Any]:
    """Load a scenario file with ``torch.load(weights_only=True)`` and return its ``data`` dict.

    Raises:
        CacheFileError: naming the file, when the safe loader refuses it (a pickle of arbitrary
            objects, for example a crafted file), when it is truncated or corrupt, when it is not a
            gamdtp scenario file, when it is of another cache version or graph layout, or when it
            belongs to another cache build.
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CacheFileError(
            path,
            "refused to load: torch.load(weights_only=True) rejects its content, so it is not a gamdtp "
            f"cache file (it may be a crafted pickle; nothing in it was run): {first_line}",
        ) from error
    except FileNotFoundError as error:
        raise CacheFileError(path, "cache file is missing; rebuild the cache (gamdtp preprocess --force)") from error
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError) as error:
        raise CacheFileError(path, f"corrupt cache file ({type(error).__name__}: {error})") from error
    if (
        not isinstance(payload, dict)
        or payload.get("format") != FILE_FORMAT
        or not isinstance(payload.get("data"), dict)
    ):
        raise CacheFileError(path, f"not a gamdtp scenario file (expected a dict with format={FILE_FORMAT!r})")
    if payload.get("version") != CACHE_VERSION:
        raise CacheFileError(
            path, f"cache version {payload.get('version')!r}, this gamdtp reads {CACHE_VERSION}; rebuild the cache"
        )
    if "graph_layout" in payload and payload["graph_layout"] != graph_layout_version():
        raise CacheFileError(
            path,
            f"graph layout {payload['graph_layout']!r}, this gamdtp reads {graph_layout_version()!r}; rebuild the cache",
        )
    if expected_fingerprint is not None and payload.get("fingerprint") != expected_fingerprint:
        raise CacheFileError(path, "file belongs to another cache build (fingerprint differs); rebuild the cache")
    return payload["data"]


is_temporary = atomic.is_temporary
"""Whether a file name is a temporary file of an interrupted write (removed on the next run)."""


def file_name(key: str) -> str:
    return f"{key}{SUFFIX}"


# ------------------------------------------------------------------------------------------
# a split's folder, header and manifest


def split_cache_dir(cache_dir: str | Path, source: ScenarioSource) -> Path:
    """The folder holding one source's cache inside ``cache_dir``."""
    return Path(cache_dir).expanduser() / source.cache_name


def default_cache_dir(source: ScenarioSource) -> Path:
    """``<root>/processed``: where a cache goes when no ``cache_dir`` is given."""
    return source.root / "processed"


def cache_header(source: ScenarioSource) -> dict[str, Any]:
    """A source's ``cache.json``: format and layout versions, dataset, split, options and their fingerprint."""
    options = source.options()
    return {
        "format": MANIFEST_FORMAT,
        "cache_version": CACHE_VERSION,
        "graph_layout": graph_layout_version(),
        "dataset": source.dataset,
        "split": source.split,
        "options": options,
        "fingerprint": fingerprint(source.dataset, source.split, options),
    }


def header_difference(old: dict[str, Any], new: dict[str, Any]) -> str:
    """Words for what changed between two cache headers."""
    changes = []

    def short(value: object) -> str:
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."

    for name in ("cache_version", "graph_layout", "dataset", "split"):
        if old.get(name) != new.get(name):
            changes.append(f"{name} {short(old.get(name))} -> {short(new.get(name))}")
    old_options, new_options = old.get("options") or {}, new["options"]
    for name in sorted(set(old_options) | set(new_options)):
        if old_options.get(name) != new_options.get(name):
            changes.append(f"option {name} {short(old_options.get(name))} -> {short(new_options.get(name))}")
    return ", ".join(changes) or "fingerprint differs"


def read_manifest(source: ScenarioSource, cache_dir: str | Path) -> tuple[dict[str, Any] | None, str | None]:
    """The split's manifest if it is complete and current, else ``None`` and the reason."""
    directory = split_cache_dir(cache_dir, source)
    manifest = read_json(directory / MANIFEST_NAME)
    if manifest is None:
        return None, f"no {MANIFEST_NAME} in {directory} (not preprocessed, or interrupted)"
    header = cache_header(source)
    if manifest.get("fingerprint") != header["fingerprint"]:
        return None, f"{directory} was built differently: {header_difference(manifest, header)}"
    return manifest, None
