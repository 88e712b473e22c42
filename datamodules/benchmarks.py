"""What each benchmark is on the data side: one :class:`DataBenchmark` per dataset, registered once.

A record holds the dataset's facts that the data code needs: the :class:`~datamodules.sources.ScenarioSource`
that lists and reads a split (and with it the default observed / predicted steps), HPNet's
predict-mask rule (``num_visible_steps``) and the source options beyond the steps (which
``gamdtp preprocess`` accepts for this dataset only). The model side (metrics, scored and submitted
agents, leaderboard files) is :mod:`gamdtp.benchmarks`, keyed by the same names; ``tests/test_benchmarks.py``
checks that the two registries hold the same names and that every entry is complete.

Adding a dataset: a source (and its reader) in one new module, one :func:`register` call below, and
one registration in :mod:`gamdtp.benchmarks`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from datamodules.sources import Argoverse1Source, AV2Source, InteractionSource, ScenarioSource

STEP_OPTIONS: tuple[str, ...] = ("num_historical_steps", "num_future_steps")
"""Source options every dataset takes."""


@dataclass(frozen=True)
class DataBenchmark:
    """One dataset, data side.

    Attributes:
        name: the dataset's name in configs and on the command line (``data.dataset``); equal to
            ``source.dataset``.
        title: the benchmark's name in prose.
        source: the class listing and reading a raw split.
        num_visible_steps: HPNet's predict-mask rule: an agent is predicted at step ``t`` when visible
            at the last ``num_visible_steps`` steps ending at ``t`` (2 for Argoverse, 3 for INTERACTION).
        source_options: the source's options beyond :data:`STEP_OPTIONS` that ``gamdtp preprocess``
            takes as flags (``map_dir`` -> ``--map-dir``).
    """

    name: str
    title: str
    source: type[ScenarioSource]
    num_visible_steps: int
    source_options: tuple[str, ...] = ()

    @property
    def num_historical_steps(self) -> int:
        """The default observed steps (the source's)."""
        return self.source.default_num_historical_steps

    @property
    def num_future_steps(self) -> int:
        """The default steps to predict (the source's)."""
        return self.source.default_num_future_steps


class _Named(Protocol):
    name: str


Record = TypeVar("Record", bound=_Named)


class Registry(dict[str, Record], Generic[Record]):
    """Dataset name -> record, in registration order; each name registers once (also the model side's)."""

    def register(self, record: Record) -> Record:
        if record.name in self:
            raise ValueError(f"dataset {record.name!r} is already registered")
        self[record.name] = record
        return record

    def record(self, dataset: str) -> Record:
        """The record of ``dataset``; ``ValueError`` naming the registered ones otherwise."""
        if dataset not in self:
            raise ValueError(f"unknown dataset {dataset!r}: choose one of {sorted(self)}")
        return self[dataset]


BENCHMARKS: Registry[DataBenchmark] = Registry()
"""Dataset name -> data-side record."""


def register(benchmark: DataBenchmark) -> DataBenchmark:
    """Add ``benchmark`` to :data:`BENCHMARKS` (its name must be its source's)."""
    if benchmark.source.dataset != benchmark.name:
        source = benchmark.source
        raise ValueError(f"dataset {benchmark.name!r}: its source {source.__name__} reads {source.dataset!r}")
    return BENCHMARKS.register(benchmark)


data_benchmark = BENCHMARKS.record


def make_source(dataset: str, root: str | Path, split: str, **options: Any) -> ScenarioSource:
    """The source of ``dataset`` (``av2``, ``argoverse1``, ``interaction``) for one split."""
    return data_benchmark(dataset).source(root, split, **options)


register(DataBenchmark("av2", "Argoverse 2 motion forecasting", AV2Source, num_visible_steps=2))
register(
    DataBenchmark(
        "argoverse1",
        "Argoverse 1.1 motion forecasting",
        Argoverse1Source,
        num_visible_steps=2,
        source_options=("map_dir", "map_radius"),
    )
)
register(
    DataBenchmark(
        "interaction",
        "INTERACTION multi-agent",
        InteractionSource,
        num_visible_steps=3,
        source_options=(
            "map_dir",
            "window_stride",
            "windows",
            "val_fraction",
            "gap_frames",
            "train_fraction",
            "files",
            "case_range",
        ),
    )
)
