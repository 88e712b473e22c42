"""The cached scenario dataset of one split.

:class:`ScenarioDataset` is a PyG :class:`~torch_geometric.data.Dataset`. On construction it makes
sure the split's cache (:mod:`datamodules.cache`) is complete and current, converting what is
missing (:func:`datamodules.cache_build.ensure_cache`); afterwards ``len`` and ``get`` use only the
manifest and the cache files, never the raw data.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torch_geometric.data import Dataset

from datamodules import cache
from datamodules.benchmarks import make_source
from datamodules.cache import default_cache_dir, split_cache_dir
from datamodules.cache_build import OnError, Skip, ensure_cache
from datamodules.cache_locks import ReaderLease
from datamodules.sources import ScenarioSource

log = logging.getLogger(__name__)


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
