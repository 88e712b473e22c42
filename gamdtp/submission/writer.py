"""Lightning prediction writers for the three leaderboards, correct under DDP.

Use them with ``trainer.predict`` (``gamdtp predict --trainer.callbacks+=...``): the model's
``predict_step`` returns one :class:`~gamdtp.prediction.Predictions` per batch, in world coordinates.

Every rank saves its predictions as part files ``<output>.parts/rank<r>-<n>.npz`` (per batch with
``write_interval="batch"``, which streams, or once with ``"epoch"``). In ``on_predict_end``, after a
barrier, rank 0 calls :func:`merge_parts`: it reads all parts, keeps the first copy of every
scenario key ``(scenario_id, case_id)`` (a padding ``DistributedSampler`` repeats samples), writes
the leaderboard file atomically and removes the parts. With ``write_interval="batch"`` pass
``return_predictions=False`` to ``trainer.predict`` so that nothing is held in memory.

Example::

    writer = InteractionSubmissionWriter("submission/interaction.zip")
    Trainer(callbacks=[writer]).predict(model, datamodule=data, return_predictions=False)
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import BasePredictionWriter

from gamdtp.benchmarks import BENCHMARKS, load
from gamdtp.prediction import Predictions
from gamdtp.submission.argoverse2 import Tracks
from gamdtp.submission.parts import concatenate, drop_duplicate_scenarios, load_part, save_part

log = logging.getLogger(__name__)


@dataclass
class MergeResult:
    """What :func:`merge_parts` wrote."""

    path: Path
    num_scenarios: int
    num_duplicates: int


def merge_parts(part_paths: Sequence[str | Path], output_path: str | Path, dataset: str, **options: Any) -> MergeResult:
    """Merge prediction part files into one leaderboard file, dropping repeated scenarios.

    Args:
        part_paths: part files from :func:`~gamdtp.submission.parts.save_part` (any ranks, any order;
            the first copy of a scenario in this order is kept).
        output_path: the leaderboard file to write.
        dataset: ``"argoverse1"``, ``"av2"`` or ``"interaction"``; must match the predictions.
        options: passed to the format's writer (:attr:`gamdtp.benchmarks.Benchmark.write`; ``tracks=`` for av2).
    """
    if dataset not in BENCHMARKS:
        raise ValueError(f"unknown submission format {dataset!r}; choose one of {sorted(BENCHMARKS)}")
    if not part_paths:
        raise ValueError(
            f"no prediction parts to merge into {output_path}: did predict produce any batch? (with "
            "write_interval='epoch', call trainer.predict(..., return_predictions=True) or use 'batch')"
        )
    parts = [load_part(path) for path in part_paths]
    for path, part in zip(part_paths, parts):
        if part.dataset != dataset:
            raise ValueError(f"{path}: predictions of dataset {part.dataset!r} cannot go into a {dataset!r} submission")
    merged, duplicates = drop_duplicate_scenarios(concatenate(parts))
    path = load(BENCHMARKS[dataset].write)(merged, output_path, **options)
    return MergeResult(path=Path(path), num_scenarios=len(merged.scenario_ids), num_duplicates=duplicates)


def _flatten(predictions: Any) -> list[Predictions]:
    """Predictions of ``write_on_epoch_end`` (a list per dataloader, or one list) as a flat list."""
    if predictions is None:  # a predict_step with nothing to report for this batch
        return []
    if isinstance(predictions, Predictions):
        return [predictions]
    if isinstance(predictions, (list, tuple)):
        return [p for item in predictions for p in _flatten(item)]
    raise TypeError(f"predict_step must return gamdtp.prediction.Predictions, got {type(predictions).__name__}")


class SubmissionWriter(BasePredictionWriter):
    """Base class: per-rank part files, merged by rank 0 into ``output_path`` at the end of predict."""

    dataset: str = ""

    def __init__(self, output_path: str | Path, write_interval: Literal["batch", "epoch"] = "batch") -> None:
        if write_interval not in ("batch", "epoch"):
            raise ValueError(f"write_interval must be 'batch' or 'epoch', got {write_interval!r}")
        super().__init__(write_interval)
        self.output_path = Path(output_path)
        self._num_parts = 0
        self.result: MergeResult | None = None

    @property
    def parts_dir(self) -> Path:
        return self.output_path.with_name(f"{self.output_path.name}.parts")

    def options(self) -> dict[str, Any]:
        """Keyword options of the format writer."""
        return {}

    def _save(self, trainer: Trainer, predictions: list[Predictions]) -> None:
        if not predictions:
            return
        part = self.parts_dir / f"rank{trainer.global_rank:03d}-{self._num_parts:06d}.npz"
        save_part(part, concatenate(predictions))
        self._num_parts += 1

    def on_predict_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._num_parts = 0
        self.result = None
        if trainer.is_global_zero and self.parts_dir.exists():
            shutil.rmtree(self.parts_dir)  # parts of an earlier, interrupted run
        trainer.strategy.barrier()

    def write_on_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        prediction: Any,
        batch_indices: Sequence[int] | None,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int,
    ) -> None:
        self._save(trainer, _flatten(prediction))

    def write_on_epoch_end(
        self, trainer: Trainer, pl_module: LightningModule, predictions: Sequence[Any], batch_indices: Sequence[Any]
    ) -> None:
        self._save(trainer, _flatten(list(predictions)))

    def on_predict_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        trainer.strategy.barrier()
        if trainer.is_global_zero:
            parts = sorted(self.parts_dir.glob("rank*.npz"))
            self.result = merge_parts(parts, self.output_path, self.dataset, **self.options())
            shutil.rmtree(self.parts_dir)
            log.info(
                "wrote %s: %d scenarios (%d repeated scenarios dropped)",
                self.result.path,
                self.result.num_scenarios,
                self.result.num_duplicates,
            )
        trainer.strategy.barrier()


class Argoverse1SubmissionWriter(SubmissionWriter):
    """Writes the Argoverse 1 h5 file (focal agent, ``argoverse_forecasting`` rows).

    Args:
        compression_level: gzip level, 9 as the official code (slow: see
            :func:`~gamdtp.submission.argoverse1.write_argoverse1_h5`).
    """

    dataset = "argoverse1"

    def __init__(
        self, output_path: str | Path, compression_level: int = 9, write_interval: Literal["batch", "epoch"] = "batch"
    ) -> None:
        super().__init__(output_path, write_interval)
        self.compression_level = compression_level

    def options(self) -> dict[str, Any]:
        return {"compression_level": self.compression_level}


class Argoverse2SubmissionWriter(SubmissionWriter):
    """Writes the Argoverse 2 parquet through ``ChallengeSubmission``.

    Args:
        tracks: ``"focal"`` (single-agent challenge) or ``"all"`` predicted agents (multi-world).
        verify: read the file back with av2's loader and check the numbers before keeping it.
    """

    dataset = "av2"

    def __init__(
        self,
        output_path: str | Path,
        tracks: Tracks = "focal",
        verify: bool = True,
        write_interval: Literal["batch", "epoch"] = "batch",
    ) -> None:
        super().__init__(output_path, write_interval)
        self.tracks = tracks
        self.verify = verify

    def options(self) -> dict[str, Any]:
        return {"tracks": self.tracks, "verify": self.verify}


class InteractionSubmissionWriter(SubmissionWriter):
    """Writes the INTERACTION zip of ``<location>_sub.csv`` files; the yaw is the predictions' own (the
    module's ``submission_yaw`` rule, see :func:`~gamdtp.submission.interaction.interaction_tables`)."""

    dataset = "interaction"

    def __init__(
        self,
        output_path: str | Path,
        write_interval: Literal["batch", "epoch"] = "batch",
    ) -> None:
        super().__init__(output_path, write_interval)
