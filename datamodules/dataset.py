"""The cached scenario dataset of one split: parallel, resumable, versioned preprocessing.

:class:`ScenarioDataset` is a PyG :class:`~torch_geometric.data.Dataset`. On construction it makes
sure the split's cache (:mod:`datamodules.cache`) is complete and current, converting what is
missing with :func:`build_cache`; afterwards ``len`` and ``get`` use only the manifest and the cache
files, never the raw data.

:func:`build_cache` lists the split's keys (:mod:`datamodules.sources`), leaves out those whose
file is already there (resume), and converts the rest in ``num_workers`` processes: each worker
reads a group of keys, builds the graph (:func:`datamodules.graph.build_graph`) and writes each
scenario atomically. A scenario whose reader raises
:class:`~datamodules.errors.ScenarioSkipped` is counted as skipped with its reason; a
:class:`~datamodules.errors.ScenarioReadError` stops the run (``on_error="raise"``, the default:
the error names the file) or is counted as a skip (``on_error="skip"``). Skips are reported at the
end and recorded in the manifest. Any other exception is a bug and always stops the run, with the
scenario and the worker's traceback in the message.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import torch
from torch_geometric.data import Dataset

from datamodules import cache
from datamodules.atomic import UnwritableFolderError, make_folder, unwritable
from datamodules.benchmarks import make_source
from datamodules.cache_locks import ReaderLease, acquire_reader, building, rebuilding, release_reader
from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.sources import ScenarioSource, check_key

log = logging.getLogger(__name__)

OnError = Literal["raise", "skip"]


class CacheNotReadyError(RuntimeError):
    """The cache of a split is missing or stale and building it was not allowed."""


@dataclass(frozen=True)
class Skip:
    """One scenario left out of the cache, and why."""

    key: str
    path: str
    reason: str


@dataclass
class PreprocessReport:
    """What one :func:`build_cache` call did."""

    dataset: str
    split: str
    cache_dir: Path
    total: int = 0  # keys in the split
    written: int = 0  # converted by this call
    reused: int = 0  # already in the cache (resume)
    skipped: list[Skip] = field(default_factory=list)
    seconds: float = 0.0
    bytes_written: int = 0
    num_workers: int = 0
    rebuilt_reason: str | None = None  # why an existing cache was discarded, if it was

    @property
    def scenarios_per_second(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else 0.0

    def skip_reasons(self) -> Counter[str]:
        return Counter(skip.reason for skip in self.skipped)

    def summary(self) -> str:
        """A few lines for people: counts, skips grouped by reason, time and speed."""
        lines = [
            f"{self.dataset} {self.split}: {self.total} scenarios, {self.written} written, "
            f"{self.reused} already cached, {len(self.skipped)} skipped -> {self.cache_dir}",
            f"  {self.seconds:.1f} s, {self.scenarios_per_second:.2f} scenarios/s "
            + (f"with {self.num_workers} worker(s)" if self.num_workers > 0 else "in one process")
            + f", {self.bytes_written / max(self.written, 1) / 1024:.1f} KiB per written scenario",
        ]
        if self.rebuilt_reason:
            lines.append(f"  rebuilt: {self.rebuilt_reason}")
        for reason, count in self.skip_reasons().most_common():
            example = next(skip for skip in self.skipped if skip.reason == reason)
            lines.append(f"  skipped {count} x {reason} (e.g. {example.path})")
        return "\n".join(lines)


def split_cache_dir(cache_dir: str | Path, source: ScenarioSource) -> Path:
    """The folder holding one source's cache inside ``cache_dir``."""
    return Path(cache_dir).expanduser() / source.cache_name


# ------------------------------------------------------------------------------------------
# workers


@dataclass(frozen=True)
class _Result:
    key: str
    status: Literal["ok", "skipped", "error", "unwritable", "failed"]
    size: int = 0
    error: ScenarioReadError | ScenarioSkipped | UnwritableFolderError | None = None
    message: str = ""


_worker_state: dict[str, Any] = {}
_PRELOAD = (
    "datamodules.dataset",
    "datamodules.graph",
    "datamodules.readers.av2",
    "datamodules.readers.argoverse1",
    "datamodules.readers.interaction",
)
"""Imported once by the forkserver (a module that fails to import is left out)."""


def _init_worker(source: ScenarioSource, directory: Path, fingerprint: str) -> None:
    torch.set_num_threads(1)  # the workers share the cores; one thread each
    _worker_state.update(source=source, directory=directory, fingerprint=fingerprint)


def _convert(keys: Sequence[str]) -> list[_Result]:
    """Read, build and write the given keys of one group (runs in a worker or in-process)."""
    from datamodules.graph import build_graph, graph_to_dict

    source: ScenarioSource = _worker_state["source"]
    directory: Path = _worker_state["directory"]
    results = []
    try:
        for key, raw in source.read_many(keys):
            if isinstance(raw, ScenarioSkipped):
                results.append(_Result(key, "skipped", error=raw))
                continue
            if isinstance(raw, ScenarioReadError):
                results.append(_Result(key, "error", error=raw))
                continue
            try:
                data = graph_to_dict(build_graph(raw))
            except ScenarioSkipped as error:
                results.append(_Result(key, "skipped", error=error))
                continue
            except ScenarioReadError as error:
                results.append(_Result(key, "error", error=error))
                continue
            try:
                size = cache.save_scenario(directory / cache.file_name(key), key, _worker_state["fingerprint"], data)
            except UnwritableFolderError as error:  # a full or read-only disk: no point going on
                results.append(_Result(key, "unwritable", error=error))
                break
            results.append(_Result(key, "ok", size=size))
    except Exception:  # a bug, not bad data: report it with the worker's traceback
        done = {result.key for result in results}
        failed = next((key for key in keys if key not in done), keys[-1])
        results.append(_Result(failed, "failed", message=traceback.format_exc()))
    return results


def _tasks(source: ScenarioSource, keys: Iterable[str]) -> list[list[str]]:
    """Keys grouped by source group, each group cut into chunks of at most ``source.task_size`` keys."""
    chunk = source.task_size
    groups: dict[str, list[str]] = {}
    for key in keys:
        groups.setdefault(source.group(key), []).append(key)
    return [members[i : i + chunk] for members in groups.values() for i in range(0, len(members), chunk)]


def _run(
    source: ScenarioSource, directory: Path, fingerprint: str, tasks: list[list[str]], num_workers: int, mp_context: str
) -> Iterator[list[_Result]]:
    if not tasks:
        return
    if num_workers <= 0:
        _worker_state.update(source=source, directory=directory, fingerprint=fingerprint)
        try:
            for task in tasks:
                yield _convert(task)
        finally:
            _worker_state.clear()
        return
    context = multiprocessing.get_context(mp_context)
    if mp_context == "forkserver":  # workers fork from a server that has imported the pipeline once
        context.set_forkserver_preload([*_PRELOAD, type(source).__module__])
    workers = min(num_workers, len(tasks))
    pool = ProcessPoolExecutor(workers, context, initializer=_init_worker, initargs=(source, directory, fingerprint))
    pending = set()
    try:
        queue = iter(tasks)
        for task in itertools.islice(queue, 2 * workers):
            pending.add(pool.submit(_convert, task))
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                yield future.result()
                for task in itertools.islice(queue, 1):
                    pending.add(pool.submit(_convert, task))
    except BrokenProcessPool as error:
        raise RuntimeError(
            f"a preprocessing worker died (killed, out of memory, or failed to start: see its error above): "
            f"{error}; the scenarios written so far are complete, run again to resume"
        ) from error
    finally:
        for future in pending:
            future.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


class _Progress:
    """A rich progress bar on stderr (or nothing when quiet / not needed)."""

    def __init__(self, description: str, total: int, quiet: bool) -> None:
        self._bar: Any = None
        if quiet or total == 0:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(file=sys.stderr),
            transient=False,
        )
        self._task = self._bar.add_task(description, total=total)
        self._bar.start()

    def advance(self, count: int) -> None:
        if self._bar is not None:
            self._bar.advance(self._task, count)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


# ------------------------------------------------------------------------------------------
# building


def _prepare_folder(directory: Path, header: dict[str, Any], force: bool) -> str | None:
    """Make ``directory`` a cache folder for ``header``; return why an old cache was discarded."""
    make_folder(directory, cache.WHAT)
    reason = None
    if force:
        reason = "rebuild requested"
    else:
        old = cache.read_json(directory / cache.HEADER_NAME)
        if old is None:
            if any(entry.name.endswith(cache.SUFFIX) for entry in os.scandir(directory)):
                reason = f"{directory} holds scenario files but no {cache.HEADER_NAME}"
        elif old.get("fingerprint") != header["fingerprint"]:
            reason = _difference(old, header)
    ours = (cache.HEADER_NAME, cache.MANIFEST_NAME)
    outdated = [
        entry.path
        for entry in os.scandir(directory)  # only the cache's own files: nothing else is ever deleted
        if reason is not None and (entry.name.endswith(cache.SUFFIX) or entry.name in ours)
    ]
    if outdated:
        why = "a rebuild was requested" if force else f"the cache is out of date ({reason})"
        with rebuilding(directory, why):  # never under another process that reads the folder
            log.warning("cache %s is out of date (%s): rebuilding it", directory, reason)
            for path in outdated:
                os.unlink(path)
    elif reason is not None:
        log.warning("cache %s is out of date (%s): rebuilding it", directory, reason)
    for entry in os.scandir(directory):
        if cache.is_temporary(entry.name):  # temporary files are left by interrupted runs
            os.unlink(entry.path)
    cache.write_json(directory / cache.HEADER_NAME, header)
    return reason


def _difference(old: dict[str, Any], new: dict[str, Any]) -> str:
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


def _header(source: ScenarioSource) -> dict[str, Any]:
    options = source.options()
    return {
        "format": cache.MANIFEST_FORMAT,
        "cache_version": cache.CACHE_VERSION,
        "graph_layout": cache.graph_layout_version(),
        "dataset": source.dataset,
        "split": source.split,
        "options": options,
        "fingerprint": cache.fingerprint(source.dataset, source.split, options),
    }


def read_manifest(source: ScenarioSource, cache_dir: str | Path) -> tuple[dict[str, Any] | None, str | None]:
    """The split's manifest if it is complete and current, else ``None`` and the reason."""
    directory = split_cache_dir(cache_dir, source)
    manifest = cache.read_json(directory / cache.MANIFEST_NAME)
    if manifest is None:
        return None, f"no {cache.MANIFEST_NAME} in {directory} (not preprocessed, or interrupted)"
    header = _header(source)
    if manifest.get("fingerprint") != header["fingerprint"]:
        return None, f"{directory} was built differently: {_difference(manifest, header)}"
    return manifest, None


def build_cache(
    source: ScenarioSource,
    cache_dir: str | Path,
    *,
    num_workers: int = 0,
    on_error: OnError = "raise",
    force: bool = False,
    quiet: bool = False,
    mp_context: str | None = None,
) -> PreprocessReport:
    """Convert the missing scenarios of ``source`` into the cache and write the manifest.

    Args:
        source: the raw split.
        cache_dir: the cache root; the split goes to :func:`split_cache_dir`.
        num_workers: worker processes (``0``: convert in this process).
        on_error: ``"raise"`` stops at the first unreadable scenario with its error (naming the
            file); ``"skip"`` counts it as a skip instead.
        force: discard the existing cache and convert everything again.
        quiet: no progress bar.
        mp_context: multiprocessing start method (default ``forkserver`` where available, else
            ``spawn``; never ``fork``, which is unsafe once torch has started threads).

    Returns:
        the :class:`PreprocessReport` (also written into the manifest).
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise RuntimeError(
            "build_cache was called while a preprocessing worker imported the main script: put the script's "
            "code under `if __name__ == '__main__':` (Python's rule for multiprocessing)"
        )
    start = time.perf_counter()
    header = _header(source)
    directory = split_cache_dir(cache_dir, source)
    keys = [check_key(key) for key in source.keys()]
    if len(set(keys)) != len(keys):
        duplicates = [key for key, count in Counter(keys).items() if count > 1]
        raise ValueError(f"{source}: duplicate scenario keys {duplicates[:5]}")
    report = PreprocessReport(source.dataset, source.split, directory, total=len(keys), num_workers=num_workers)
    with building(directory):  # the whole conversion, so that two runs never overlap
        try:
            report.rebuilt_reason = _prepare_folder(directory, header, force)
            (directory / cache.MANIFEST_NAME).unlink(missing_ok=True)
        except OSError as error:  # a read-only folder, for example
            raise unwritable(directory, cache.WHAT, error) from error
        present = {entry.name for entry in os.scandir(directory)}
        missing = [key for key in keys if cache.file_name(key) not in present]
        report.reused = len(keys) - len(missing)
        context = mp_context or ("forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn")
        progress = _Progress(f"{source.dataset} {source.split}", len(missing), quiet)
        try:
            for results in _run(
                source, directory, header["fingerprint"], _tasks(source, missing), num_workers, context
            ):
                for result in results:
                    _account(report, source, result, on_error)
                progress.advance(len(results))
        finally:
            progress.close()
        skipped = {skip.key for skip in report.skipped}
        sizes = {
            entry.name: entry.stat().st_size for entry in os.scandir(directory) if entry.name.endswith(cache.SUFFIX)
        }
        kept = [key for key in keys if key not in skipped]
        absent = [key for key in kept if cache.file_name(key) not in sizes]
        if absent:
            raise RuntimeError(f"{directory}: {len(absent)} converted scenarios have no file (e.g. {absent[0]})")
        manifest = {
            **header,
            "root": str(source.root),
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "keys": kept,
            "sizes": [sizes[cache.file_name(key)] for key in kept],
            "skipped": [vars(skip) for skip in report.skipped],
        }
        cache.write_json(directory / cache.MANIFEST_NAME, manifest)
    report.seconds = time.perf_counter() - start
    return report


def default_cache_dir(source: ScenarioSource) -> Path:
    """``<root>/processed``: where a cache goes when no ``cache_dir`` is given."""
    return source.root / "processed"


def ensure_cache(
    source: ScenarioSource,
    cache_dir: str | Path,
    *,
    build: bool = True,
    force: bool = False,
    rescan: bool = False,
    hold: bool = False,
    **options: Any,
) -> tuple[dict[str, Any], PreprocessReport | None]:
    """The split's current manifest, building the cache first where needed.

    A complete, current cache is used as it is, without listing the raw split again; ``rescan``
    lists it anyway and converts the scenarios added since (the others are kept), ``force``
    converts everything again. Returns the manifest and the :class:`PreprocessReport` (``None``
    when nothing had to be done). ``options`` go to :func:`build_cache`.

    With ``hold``, the caller is a reader: on return it holds a reader lease on the folder
    (:func:`datamodules.cache_locks.acquire_reader`; end it with ``release_reader``), taken before
    the manifest was read, so that no other process can rebuild the folder under it.

    Raises:
        CacheNotReadyError: the cache is missing or stale and ``build`` is False; the message
            gives the command that builds it.
        datamodules.cache_locks.CacheBusyError: the cache has to be rebuilt but another process
            reads it.
    """
    directory = split_cache_dir(cache_dir, source)
    report = None
    if force and not build:
        raise _not_ready(source, cache_dir, "rebuild requested")
    if build and (force or rescan):
        report = build_cache(source, cache_dir, force=force, **options)
    for attempt in range(2):  # a second try when another process rebuilt the folder differently in between
        if hold:
            acquire_reader(directory)
        try:
            manifest, reason = read_manifest(source, cache_dir)
        except BaseException:
            if hold:
                release_reader(directory)
            raise
        if manifest is not None:
            return manifest, report
        if hold:
            release_reader(directory)  # a reader of a stale cache must not stop its rebuild
        if not build:
            raise _not_ready(source, cache_dir, reason)
        if attempt == 0:
            report = build_cache(source, cache_dir, **options)
    raise RuntimeError(f"the cache was built but is not readable: {reason}")


def _not_ready(source: ScenarioSource, cache_dir: str | Path, reason: str | None) -> CacheNotReadyError:
    return CacheNotReadyError(
        f"the {source.dataset} {source.split} cache is not ready: {reason}. Run "
        f"`gamdtp preprocess --dataset {source.dataset} --root {source.root} --split {source.split} "
        f"--cache-dir {cache_dir}` first"
    )


def _account(report: PreprocessReport, source: ScenarioSource, result: _Result, on_error: OnError) -> None:
    """Add one worker result to the report, raising for errors that must stop the run."""
    if result.status == "ok":
        report.written += 1
        report.bytes_written += result.size
    elif result.status == "unwritable":
        assert result.error is not None
        raise result.error
    elif result.status == "failed":
        raise RuntimeError(
            f"{source.dataset} {source.split} scenario {result.key!r} ({source.path(result.key)}) failed "
            f"with an unexpected error (a bug; please report it):\n{result.message}"
        )
    else:
        assert result.error is not None
        if result.status == "error" and on_error == "raise":
            error = result.error
            error.add_note(
                f"scenario {result.key!r} of {source.dataset} {source.split}; use on_error='skip' "
                "(gamdtp preprocess --on-error skip) to count such scenarios as skips instead"
            )
            raise error
        report.skipped.append(Skip(result.key, result.error.path, result.error.reason))


# ------------------------------------------------------------------------------------------
# the dataset


class ScenarioDataset(Dataset):
    """The cached scenarios of one split, as :class:`~datamodules.graph.ScenarioData` graphs.

    Args:
        root: the dataset folder (see :mod:`datamodules.sources` for the layouts).
        dataset: ``"av2"``, ``"argoverse1"`` or ``"interaction"``, or a ready
            :class:`~datamodules.sources.ScenarioSource` (then ``root`` and ``split`` must be
            ``None`` or equal to the source's).
        split: the split folder under ``root``.
        transform: applied to each graph on access (augmentation, targets).
        cache_dir: the cache root (default ``<root>/processed``).
        num_workers: preprocessing processes (``0``: in this process).
        on_error: what an unreadable scenario does: ``"raise"`` or ``"skip"`` (counted).
        force_reload: rebuild the cache even if it is complete and current.
        build: convert missing scenarios (``False``: raise :class:`CacheNotReadyError` instead,
            for example on the ranks of a distributed run that should only read).
        quiet: no progress bar.
        mp_context: multiprocessing start method (see :func:`build_cache`).
        **source_options: options of the dataset's source (``num_historical_steps``,
            ``num_future_steps``, ``map_dir``, ``window_stride``, ...).
    """

    def __init__(
        self,
        root: str | Path | None,
        dataset: str | ScenarioSource,
        split: str | None,
        transform: Callable[[Any], Any] | None = None,
        *,
        cache_dir: str | Path | None = None,
        num_workers: int = 0,
        on_error: OnError = "raise",
        force_reload: bool = False,
        build: bool = True,
        quiet: bool = False,
        mp_context: str | None = None,
        **source_options: Any,
    ) -> None:
        if isinstance(dataset, ScenarioSource):
            if source_options:
                raise ValueError("pass source options to the source, not to ScenarioDataset")
            for name, value in (("root", root), ("split", split)):
                if value is not None and str(value) != str(getattr(dataset, name)):
                    raise ValueError(f"{name}={value!r} differs from the source's {getattr(dataset, name)!r}")
            self.source = dataset
        else:
            if root is None or split is None:
                raise ValueError("root and split are required when dataset is a name")
            self.source = make_source(dataset, root, split, **source_options)
        self.cache_root = default_cache_dir(self.source) if cache_dir is None else Path(cache_dir).expanduser()
        self.manifest, self.report = ensure_cache(
            self.source,
            self.cache_root,
            build=build,
            num_workers=num_workers,
            on_error=on_error,
            force=force_reload,
            quiet=quiet,
            mp_context=mp_context,
            hold=True,
        )
        self._lease = ReaderLease(split_cache_dir(self.cache_root, self.source))  # while this dataset lives
        if self.report is not None and self.report.skipped:
            log.warning("%s", self.report.summary())
        self.keys: list[str] = list(self.manifest["keys"])
        self._fingerprint: str = self.manifest["fingerprint"]
        super().__init__(str(self.source.root), transform, log=False)

    @property
    def processed_dir(self) -> str:
        return str(split_cache_dir(self.cache_root, self.source))

    @property
    def raw_dir(self) -> str:
        return str(self.source.split_dir)

    @property
    def raw_file_names(self) -> list[str]:
        return []

    @property
    def processed_file_names(self) -> list[str]:
        return [cache.file_name(key) for key in self.keys]

    @property
    def skipped(self) -> list[Skip]:
        """Scenarios left out of the cache, from the manifest."""
        return [Skip(**entry) for entry in self.manifest["skipped"]]

    @property
    def sizes(self) -> list[int]:
        """Cache file size in bytes of each scenario."""
        return list(self.manifest["sizes"])

    def len(self) -> int:
        return len(self.keys)

    def get(self, idx: int) -> Any:
        from datamodules.graph import graph_from_dict

        path = Path(self.processed_dir) / cache.file_name(self.keys[idx])
        return graph_from_dict(cache.load_scenario(path, self._fingerprint))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.source.dataset}, {self.source.split!r}, {len(self)} scenarios)"
