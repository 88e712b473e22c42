"""The workers that convert raw scenarios into cache files: one group of keys per task.

:func:`run_tasks` runs the tasks of :func:`group_tasks` in ``num_workers`` processes (a
``forkserver`` that has imported the pipeline once, where available) or in this process. Each task
reads its keys with one :meth:`~datamodules.sources.ScenarioSource.read_many` call, builds each graph
(:func:`datamodules.graph.build_graph`) and writes each scenario atomically
(:func:`datamodules.cache.save_scenario`); what happened to every key comes back as a
:class:`WorkerResult`, which :func:`datamodules.cache_build.build_cache` accounts for.
"""

from __future__ import annotations

import itertools
import multiprocessing
import traceback
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from datamodules import cache
from datamodules.atomic import UnwritableFolderError
from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.sources import ScenarioSource


@dataclass(frozen=True)
class WorkerResult:
    """What happened to one key: written (with its size), skipped, a data error, or a failure."""

    key: str
    status: Literal["ok", "skipped", "error", "unwritable", "failed"]
    size: int = 0
    error: ScenarioReadError | ScenarioSkipped | UnwritableFolderError | None = None
    message: str = ""


_worker_state: dict[str, Any] = {}
_PRELOAD = (
    "datamodules.cache_workers",
    "datamodules.graph",
    "datamodules.readers.av2",
    "datamodules.readers.argoverse1",
    "datamodules.readers.interaction",
    "datamodules.readers.interaction_recordings",
)
"""Imported once by the forkserver (a module that fails to import is left out)."""


def _init_worker(source: ScenarioSource, directory: Path, fingerprint: str) -> None:
    torch.set_num_threads(1)  # the workers share the cores; one thread each
    _worker_state.update(source=source, directory=directory, fingerprint=fingerprint)


def _convert(keys: Sequence[str]) -> list[WorkerResult]:
    """Read, build and write the given keys of one group (runs in a worker or in-process)."""
    from datamodules.graph import build_graph, graph_to_dict

    source: ScenarioSource = _worker_state["source"]
    directory: Path = _worker_state["directory"]
    results = []
    try:
        for key, raw in source.read_many(keys):
            if isinstance(raw, ScenarioSkipped):
                results.append(WorkerResult(key, "skipped", error=raw))
                continue
            if isinstance(raw, ScenarioReadError):
                results.append(WorkerResult(key, "error", error=raw))
                continue
            try:
                data = graph_to_dict(build_graph(raw))
            except ScenarioSkipped as error:
                results.append(WorkerResult(key, "skipped", error=error))
                continue
            except ScenarioReadError as error:
                results.append(WorkerResult(key, "error", error=error))
                continue
            try:
                size = cache.save_scenario(directory / cache.file_name(key), key, _worker_state["fingerprint"], data)
            except UnwritableFolderError as error:  # a full or read-only disk: no point going on
                results.append(WorkerResult(key, "unwritable", error=error))
                break
            results.append(WorkerResult(key, "ok", size=size))
    except Exception:  # a bug, not bad data: report it with the worker's traceback
        done = {result.key for result in results}
        failed = next((key for key in keys if key not in done), keys[-1])
        results.append(WorkerResult(failed, "failed", message=traceback.format_exc()))
    return results


def group_tasks(source: ScenarioSource, keys: Iterable[str]) -> list[list[str]]:
    """Keys grouped by source group, each group cut into chunks of at most ``source.task_size`` keys."""
    chunk = source.task_size
    groups: dict[str, list[str]] = {}
    for key in keys:
        groups.setdefault(source.group(key), []).append(key)
    return [members[i : i + chunk] for members in groups.values() for i in range(0, len(members), chunk)]


def run_tasks(
    source: ScenarioSource, directory: Path, fingerprint: str, tasks: list[list[str]], num_workers: int, mp_context: str
) -> Iterator[list[WorkerResult]]:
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
