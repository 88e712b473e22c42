"""Building a split's cache: parallel, resumable, versioned preprocessing.

:func:`build_cache` lists the split's keys (:mod:`datamodules.sources`), leaves out those whose
file is already there (resume), and converts the rest in ``num_workers`` processes
(:mod:`datamodules.cache_workers`): each worker reads a group of keys, builds the graph
(:func:`datamodules.graph.build_graph`) and writes each scenario atomically. A scenario whose reader
raises :class:`~datamodules.errors.ScenarioSkipped` is counted as skipped with its reason; a
:class:`~datamodules.errors.ScenarioReadError` stops the run (``on_error="raise"``, the default:
the error names the file) or is counted as a skip (``on_error="skip"``). Skips are reported at the
end (:class:`PreprocessReport`) and recorded in the manifest. Any other exception is a bug and always
stops the run, with the scenario and the worker's traceback in the message.

:func:`ensure_cache` is what readers call: the current manifest, building the cache first where
needed (or :class:`CacheNotReadyError` when building is not allowed).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from datamodules import cache
from datamodules.atomic import make_folder, unwritable
from datamodules.cache import cache_header, header_difference, read_manifest, split_cache_dir
from datamodules.cache_locks import acquire_reader, building, rebuilding, release_reader
from datamodules.cache_workers import WorkerResult, group_tasks, run_tasks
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
            reason = header_difference(old, header)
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
    header = cache_header(source)
    directory = split_cache_dir(cache_dir, source)
    keys = [check_key(key) for key in source.keys()]
    if len(set(keys)) != len(keys):
        duplicates = [key for key, count in Counter(keys).items() if count > 1]
        raise ValueError(f"{source}: duplicate scenario keys {duplicates[:5]}")
    report = PreprocessReport(source.dataset, source.split, directory, total=len(keys), num_workers=num_workers)
    with building(directory):  # the whole conversion, so that two runs never overlap
        try:  # a rebuild deletes the manifest with the files; a build that only adds files keeps it to the end
            report.rebuilt_reason = _prepare_folder(directory, header, force)
        except OSError as error:  # a read-only folder, for example
            raise unwritable(directory, cache.WHAT, error) from error
        present = {entry.name for entry in os.scandir(directory)}
        missing = [key for key in keys if cache.file_name(key) not in present]
        report.reused = len(keys) - len(missing)
        context = mp_context or ("forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn")
        progress = _Progress(f"{source.dataset} {source.split}", len(missing), quiet)
        try:
            for results in run_tasks(
                source, directory, header["fingerprint"], group_tasks(source, missing), num_workers, context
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


def _account(report: PreprocessReport, source: ScenarioSource, result: WorkerResult, on_error: OnError) -> None:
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
