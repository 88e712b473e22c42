"""``GAMDTPDataModule``: one LightningDataModule for Argoverse 2, Argoverse 1 and INTERACTION.

The dataset is an argument, not a subclass: the splits are :class:`~datamodules.dataset.ScenarioDataset`
caches of the dataset's :mod:`~datamodules.sources`, and the loaders batch
:class:`~datamodules.graph.ScenarioData` graphs with PyG's ``DataLoader``.

* ``prepare_data`` (run once per node by Lightning) converts the raw splits into the cache, in
  ``preprocess_workers`` processes; with ``preprocess=False`` it only checks that the caches are
  complete and current (run ``gamdtp preprocess`` beforehand, as is best for multi-GPU jobs).
* ``setup`` opens the caches; training graphs go through the augmentations and the target
  builder (:meth:`GAMDTPDataModule.train_transform`), evaluation graphs through the target
  builder alone (:meth:`GAMDTPDataModule.eval_transform`).
* ``split_options`` passes source options to one role only, for example the time-based split of
  INTERACTION recordings: ``train_split = val_split = "recorded_trackfiles"`` with
  ``split_options = {"train": {"windows": "train"}, "val": {"windows": "val"}}``.

Example config (LightningCLI ``data:`` section)::

    data:
      root: data/argoverse1
      dataset: argoverse1
      test_split: test_obs
      num_historical_steps: 20
      num_future_steps: 30
      train_batch_size: 4
      agent_occlusion_ratio: 0.05
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.pytorch import LightningDataModule
from torch_geometric.loader import DataLoader
from torch_geometric.transforms import BaseTransform, Compose

from datamodules.dataset import ScenarioDataset, default_cache_dir, ensure_cache, read_manifest
from datamodules.loader import ResumableDataLoader
from datamodules.sources import SOURCES, ScenarioSource, make_source
from datamodules.transforms import AgentOcclusion, HorizontalFlip, LaneOcclusion, TargetBuilder
from gamdtp.distributed import UnrepeatedDistributedSampler

log = logging.getLogger(__name__)

Role = Literal["train", "val", "test", "predict"]
ROLES: tuple[Role, ...] = ("train", "val", "test", "predict")
_STAGE_ROLES: dict[str, tuple[Role, ...]] = {
    "fit": ("train", "val"),
    "validate": ("val",),
    "test": ("test",),
    "predict": ("predict",),
}


class GAMDTPDataModule(LightningDataModule):
    """Cached scenario graphs of one dataset, with train / val / test / predict loaders.

    Args:
        root: the dataset folder (layouts in :mod:`datamodules.sources`).
        dataset: ``"av2"``, ``"argoverse1"`` or ``"interaction"``.
        train_split, val_split, test_split: split folder names under ``root`` (``None``: unused).
        predict_split: the split ``predict`` runs on (default: ``test_split``).
        cache_dir: the cache root (default ``<root>/processed``).
        num_historical_steps: observed steps (AV2 50, Argoverse 1 20, INTERACTION 10).
        num_future_steps: steps to predict (AV2 60, Argoverse 1 30, INTERACTION 30).
        train_batch_size, val_batch_size, test_batch_size: scenarios per batch (predict uses
            ``test_batch_size``).
        shuffle: shuffle the training scenarios each epoch.
        num_workers: DataLoader worker processes.
        pin_memory: pin batches in memory (for GPU training).
        persistent_workers: keep the DataLoader workers between epochs (needs ``num_workers > 0``).
        preprocess: let ``prepare_data`` convert missing scenarios (``False``: only check).
        preprocess_workers: processes for the conversion (default: every core).
        on_error: an unreadable scenario stops preprocessing (``"raise"``) or is skipped and counted.
        flip_p: probability of the horizontal flip in training.
        agent_occlusion_ratio: share of visible historical agent steps hidden in training.
        lane_occlusion_ratio: share of lanes occluded in training.
        num_visible_steps: an agent is predicted at step ``t`` when visible at the last
            ``num_visible_steps`` steps ending at ``t`` (HPNet: 2 for Argoverse, 3 for INTERACTION).
        source_options: options of the dataset's source for every split (``map_dir``,
            ``window_stride``, ...).
        split_options: further source options for one role (``"train"``, ``"val"``, ``"test"``,
            ``"predict"``), merged over ``source_options``.
    """

    def __init__(
        self,
        root: str,
        dataset: str = "av2",
        train_split: str | None = "train",
        val_split: str | None = "val",
        test_split: str | None = "test",
        predict_split: str | None = None,
        cache_dir: str | None = None,
        num_historical_steps: int = 50,
        num_future_steps: int = 60,
        train_batch_size: int = 4,
        val_batch_size: int = 4,
        test_batch_size: int = 4,
        shuffle: bool = True,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        preprocess: bool = True,
        preprocess_workers: int | None = None,
        on_error: Literal["raise", "skip"] = "raise",
        flip_p: float = 0.5,
        agent_occlusion_ratio: float = 0.0,
        lane_occlusion_ratio: float = 0.2,
        num_visible_steps: int = 2,
        source_options: dict[str, Any] | None = None,
        split_options: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        super().__init__()
        if dataset not in SOURCES:
            raise ValueError(f"data.dataset must be one of {sorted(SOURCES)}, got {dataset!r}")
        unknown_roles = set(split_options or {}) - set(ROLES)
        if unknown_roles:
            raise ValueError(f"data.split_options keys must be among {ROLES}, got {sorted(unknown_roles)}")
        for name, size in (("train", train_batch_size), ("val", val_batch_size), ("test", test_batch_size)):
            if size < 1:
                raise ValueError(f"data.{name}_batch_size must be >= 1, got {size}")
        self.save_hyperparameters()
        self.root = Path(root).expanduser()
        self.dataset = dataset
        self.splits: dict[Role, str | None] = {
            "train": train_split,
            "val": val_split,
            "test": test_split,
            "predict": predict_split if predict_split is not None else test_split,
        }
        self.cache_dir = None if cache_dir is None else Path(cache_dir).expanduser()
        self.num_historical_steps = num_historical_steps
        self.num_future_steps = num_future_steps
        self.batch_sizes: dict[Role, int] = {
            "train": train_batch_size,
            "val": val_batch_size,
            "test": test_batch_size,
            "predict": test_batch_size,
        }
        self.shuffle = shuffle
        self.num_workers = num_workers
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers
        self.preprocess = preprocess
        self.preprocess_workers = (os.cpu_count() or 1) if preprocess_workers is None else preprocess_workers
        self.on_error = on_error
        self.flip_p = flip_p
        self.agent_occlusion_ratio = agent_occlusion_ratio
        self.lane_occlusion_ratio = lane_occlusion_ratio
        self.num_visible_steps = num_visible_steps
        self.source_options = dict(source_options or {})
        self.split_options = {role: dict(options) for role, options in (split_options or {}).items()}
        self._check_time_split()
        self.datasets: dict[Role, ScenarioDataset] = {}

    def _check_time_split(self) -> None:
        """Refuse a time split of one recording split whose other part is missing (one role takes a
        part, the other all windows): the training windows would then share frames with the validation
        windows. Equal parts (e.g. evaluating on the training windows) are deliberate and allowed."""
        split = self.splits["train"]
        if split is None or split != self.splits["val"]:
            return
        windows = {role: self._options(role).get("windows", "all") for role in ("train", "val")}
        if windows["train"] == windows["val"] or "all" not in windows.values():
            return
        raise ValueError(
            f"data.split_options: split {split!r} is used for training with windows={windows['train']!r} and for "
            f"validation with windows={windows['val']!r}, so training windows overlap validation windows; set "
            "data.split_options.train.windows: train and data.split_options.val.windows: val (a command-line "
            "override of one key, e.g. --data.split_options.train.window_stride, replaces the role's whole "
            "dict: pass --data.split_options.train '{windows: train, window_stride: 2}')"
        )

    # --- sources and transforms ----------------------------------------------------------------

    def source(self, role: Role) -> ScenarioSource:
        """The raw source of one role's split."""
        split = self.splits[role]
        if split is None:
            raise ValueError(f"no {role} split is configured (set data.{role}_split)")
        return make_source(
            self.dataset,
            self.root,
            split,
            num_historical_steps=self.num_historical_steps,
            num_future_steps=self.num_future_steps,
            **self._options(role),
        )

    def _options(self, role: Role) -> dict[str, Any]:
        """The source options of one role: ``split_options[role]`` over ``source_options``."""
        return {**self.source_options, **self.split_options.get(role, {})}

    def _cache_dir(self, source: ScenarioSource) -> Path:
        return self.cache_dir if self.cache_dir is not None else default_cache_dir(source)

    def train_transform(self) -> BaseTransform:
        """Flip, agent occlusion, lane occlusion, then the targets (HPNet's order)."""
        return Compose(
            [
                HorizontalFlip(self.flip_p),
                AgentOcclusion(self.agent_occlusion_ratio),
                LaneOcclusion(self.lane_occlusion_ratio),
                TargetBuilder(self.num_visible_steps),
            ]
        )

    def eval_transform(self) -> BaseTransform:
        """The targets only: no augmentation."""
        return TargetBuilder(self.num_visible_steps)

    # --- Lightning hooks -----------------------------------------------------------------------

    def _roles(self) -> list[Role]:
        """Configured roles, each split once (predict shares the test split's cache)."""
        seen: set[tuple[str, str]] = set()
        roles = []
        for role in ROLES:
            if self.splits[role] is None:
                continue
            source = self.source(role)
            if (source.cache_name, str(self._cache_dir(source))) not in seen:
                seen.add((source.cache_name, str(self._cache_dir(source))))
                roles.append(role)
        return roles

    def prepare_data(self) -> None:
        """Convert (or, with ``preprocess=False``, check) the cache of every configured split.

        A split whose raw folder does not exist and whose cache is not ready is left out here
        (with a log line); ``setup`` reports it if a stage needs it. A missing ``root`` with no
        ready cache at all is an error.
        """
        roles = self._roles()
        ready = {
            role: read_manifest(self.source(role), self._cache_dir(self.source(role)))[0] is not None for role in roles
        }
        if not self.root.is_dir() and not any(ready.values()):
            raise FileNotFoundError(
                f"data.root {self.root} does not exist and no cache is ready: set data.root to the {self.dataset} "
                f"folder holding the split folders {sorted({str(self.splits[role]) for role in roles})}"
            )
        for role in roles:
            source = self.source(role)
            if not source.split_dir.is_dir() and not ready[role]:
                log.info(
                    "%s split %r: no raw folder %s and no cache; left out", self.dataset, source.split, source.split_dir
                )
                continue
            _, report = ensure_cache(
                source,
                self._cache_dir(source),
                build=self.preprocess,
                num_workers=self.preprocess_workers,
                on_error=self.on_error,
            )
            if report is not None:
                log.info("%s", report.summary())

    def setup(self, stage: str | None = None) -> None:
        """Open the caches the stage needs (all configured splits when ``stage`` is ``None``)."""
        roles = [role for role in (_STAGE_ROLES[stage] if stage else ROLES) if self.splits[role] is not None]
        distributed = self.trainer is not None and self.trainer.world_size > 1
        for role in roles:
            if role in self.datasets:
                continue
            source = self.source(role)
            self.datasets[role] = ScenarioDataset(
                None,
                source,
                None,
                transform=self.train_transform() if role == "train" else self.eval_transform(),
                cache_dir=self._cache_dir(source),
                num_workers=self.preprocess_workers,
                on_error=self.on_error,
                build=self.preprocess and not distributed,  # ranks only read what prepare_data built
            )

    def _loader(self, role: Role) -> DataLoader:
        if role not in self.datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test", "predict": "predict"}[role])
        if role not in self.datasets:
            raise ValueError(f"no {role} split is configured (set data.{role}_split)")
        if role == "train" and (self.trainer is None or self.trainer.world_size == 1):
            # resumable mid-epoch; under DDP Lightning injects its own distributed sampler instead
            return ResumableDataLoader(
                self.datasets[role],
                batch_size=self.batch_sizes[role],
                shuffle=self.shuffle,
                num_workers=self.num_workers,
                pin_memory=self.pin_memory,
                persistent_workers=self.persistent_workers and self.num_workers > 0,
            )
        sampler = None
        if role != "train" and self.trainer is not None and self.trainer.world_size > 1:
            # evaluation under DDP: every scene on exactly one rank (Lightning's sampler pads with
            # repeated scenes, which the metric sums would count twice)
            sampler = UnrepeatedDistributedSampler(
                self.datasets[role], num_replicas=self.trainer.world_size, rank=self.trainer.global_rank, shuffle=False
            )
        return DataLoader(
            self.datasets[role],
            batch_size=self.batch_sizes[role],
            shuffle=self.shuffle and role == "train" and sampler is None,
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            generator=torch.Generator().manual_seed(0),  # workers' base seeds: the global generator is not drawn
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict")
