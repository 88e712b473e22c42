"""What each benchmark is on the model side: one :class:`Benchmark` per dataset, registered once.

A record holds what the model, the evaluation and the submission code need to know about a
dataset: whether its predictions are joint (one winner-takes-all mode per scene, joint metrics),
which agents its metrics score and which the leaderboard file holds, its metrics, its submission
writer, format writer and validator, and its file names. The data side (source, steps, source
options, predict-mask rule) is :mod:`datamodules.benchmarks` under the same name
(:attr:`Benchmark.data`); ``tests/test_benchmarks.py`` checks that both registries hold the same
names and that every entry is complete.

The callables are named by ``"module:attribute"`` references (:func:`load`), imported on first use:
``gamdtp validate-submission`` reads this registry without importing Lightning or torchmetrics, and
the modules named here can read the registry themselves without an import cycle.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Literal

from datamodules.benchmarks import DataBenchmark, Registry, data_benchmark

Ref = str
"""``"module:attribute"``: a callable imported on first use by :func:`load`."""

AgentMask = Literal["focal_mask", "scored_mask"]


def load(ref: Ref) -> Any:
    """The object a ``"module:attribute"`` reference names."""
    module, _, attribute = ref.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class Benchmark:
    """One dataset, model side.

    Attributes:
        name: the dataset's name (``data.dataset``, ``model.dataset``, ``Predictions.dataset``).
        joint: one joint prediction per scene: the loss's winner-takes-all mode is chosen per scene
            and the metrics are joint (INTERACTION).
        scored_agents: the agent mask the metrics read (among the agents with a target;
            :func:`gamdtp.evaluation.evaluated_agents`).
        submitted_agents: the agent masks whose union (visible at the current step) the leaderboard
            file holds.
        metrics: ``() -> {name: torchmetrics.Metric}``, the benchmark's metrics (logged as
            ``<stage>_<name>``).
        writer: the :class:`~gamdtp.submission.SubmissionWriter` callback ``gamdtp predict`` adds.
        write: ``write(predictions, path, **options) -> Path``, the leaderboard format writer.
        check: ``check(path, num_modes, expected, max_bytes) -> (problems, summary)``, the check of
            ``gamdtp validate-submission``.
        submission_file: the leaderboard file's name under ``<trainer.default_root_dir>/submission/``.
        submission_suffixes: the file extensions ``gamdtp validate-submission`` reads as this format.
        num_modes: the modes ``gamdtp validate-submission`` requires by default (``None``: any number
            the format allows).
    """

    name: str
    joint: bool
    scored_agents: AgentMask
    submitted_agents: tuple[AgentMask, ...]
    metrics: Ref
    writer: Ref
    write: Ref
    check: Ref
    submission_file: str
    submission_suffixes: tuple[str, ...]
    num_modes: int | None

    @property
    def data(self) -> DataBenchmark:
        """The data-side record of the same name."""
        return data_benchmark(self.name)


BENCHMARKS: Registry[Benchmark] = Registry()
"""Dataset name -> model-side record, in the order of :data:`datamodules.benchmarks.BENCHMARKS`."""

register = BENCHMARKS.register
benchmark = BENCHMARKS.record


register(
    Benchmark(
        "av2",
        joint=False,
        scored_agents="focal_mask",
        submitted_agents=("scored_mask", "focal_mask"),
        metrics="gamdtp.evaluation:single_agent_metrics",
        writer="gamdtp.submission.writer:Argoverse2SubmissionWriter",
        write="gamdtp.submission.argoverse2:write_argoverse2_parquet",
        check="gamdtp.submission.validate:check_av2",
        submission_file="av2_submission.parquet",
        submission_suffixes=(".parquet",),
        num_modes=6,
    )
)
register(
    Benchmark(
        "argoverse1",
        joint=False,
        scored_agents="focal_mask",
        submitted_agents=("focal_mask",),
        metrics="gamdtp.evaluation:single_agent_metrics",
        writer="gamdtp.submission.writer:Argoverse1SubmissionWriter",
        write="gamdtp.submission.argoverse1:write_argoverse1_h5",
        check="gamdtp.submission.validate:check_argoverse1",
        submission_file="argoverse1_submission.h5",
        submission_suffixes=(".h5", ".hdf5"),
        num_modes=6,
    )
)
register(
    Benchmark(
        "interaction",
        joint=True,
        scored_agents="scored_mask",
        submitted_agents=("scored_mask", "focal_mask"),
        metrics="gamdtp.evaluation:joint_metrics",
        writer="gamdtp.submission.writer:InteractionSubmissionWriter",
        write="gamdtp.submission.interaction:write_interaction_zip",
        check="gamdtp.submission.validate:check_interaction",
        submission_file="interaction_submission.zip",
        submission_suffixes=(".zip", ".csv"),
        num_modes=None,
    )
)
