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
* ``parts`` gives a role several named sources (splits with their own options, one cache each):
  training concatenates them; validation and test get one loader per part, and the model logs each
  part's metrics (``val_<part>_minJointFDE``) and all parts together (``val_minJointFDE``). For
  example EP0 recording windows and held-out cases of a second location::

      parts:
        train:
          - {name: ep0, split: recorded_trackfiles, options: {windows: train, window_stride: 2}}
          - {name: gl, split: train, options: {files: [DR_USA_Intersection_GL_train], case_range: [1, 32]}}
        val:
          - {name: ep0, split: recorded_trackfiles, options: {windows: val}}
          - {name: gl, split: train, options: {files: [DR_USA_Intersection_GL_train], case_range: [33, 40]}}

* ``part_weights`` mixes the training parts in set proportions instead of concatenating them:
  ``{ep0: 1, gl: 1}`` (shares ``w / sum(w)``) or ``balanced`` (equal shares); an epoch is then
  ``epoch_samples`` samples (default: the total size of the training parts), part by part the rounded
  shares of it, a part smaller than its share repeating its samples
  (:class:`~datamodules.samplers.Mixture`: reproducible from the seed, resumable mid-epoch, the same
  number of batches on every DDP rank). The per-epoch count of each part is printed and logged
  (``train_samples_<part>``). Without ``part_weights`` and ``epoch_samples`` training draws one
  permutation of all the parts' samples per epoch, as with one part.
* ``max_batch_memory`` (and / or ``max_batch_agents``, ``max_batch_lanes``) makes the training batches
  memory-bounded instead of ``train_batch_size`` scenes each: every batch's predicted training-step memory
  stays within the budget, the same number of batches every epoch and on every DDP rank, every scene once
  per epoch, resumable (:mod:`datamodules.memory_batches`; the memory model: ``memory_model``, or fit at the
  start of the run, :mod:`datamodules.memory_plan`).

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
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.pytorch import LightningDataModule
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import ConcatDataset
from torch_geometric.loader import DataLoader
from torch_geometric.transforms import BaseTransform, Compose

from datamodules.benchmarks import BENCHMARKS, make_source
from datamodules.cache import default_cache_dir, read_manifest
from datamodules.cache_build import ensure_cache
from datamodules.dataset import ScenarioDataset
from datamodules.loader import ResumableDataLoader
from datamodules.memory_batches import BatchPlan, Limits, check_memory_options, parse_memory
from datamodules.memory_plan import memory_loader
from datamodules.samplers import (
    DistributedMixtureSampler,
    Mixture,
    MixtureDataLoader,
    UnrepeatedDistributedSampler,
    check_part_weights,
)
from datamodules.sources import ScenarioSource
from datamodules.transforms import AgentOcclusion, HorizontalFlip, LaneOcclusion, TargetBuilder

log = logging.getLogger(__name__)

Role = Literal["train", "val", "test", "predict"]
ROLES: tuple[Role, ...] = ("train", "val", "test", "predict")
PART_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9]*$")


@dataclass(frozen=True)
class Part:
    """One source of a role: a split folder with its own source options (over ``source_options``).

    ``name`` is ``None`` for a role given by ``<role>_split`` (one part); otherwise the part's name
    in metric keys (letters and digits).
    """

    name: str | None
    split: str
    options: dict[str, Any] = field(default_factory=dict)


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
        parts: several sources for a role, ``{role: [{name, split, options}, ...]}`` (see the module
            docstring); a role listed here ignores its ``<role>_split`` and ``split_options``.
        part_weights: sampling weights of the training parts, ``{part name: weight >= 0}`` naming every
            part of ``parts.train``, or ``"balanced"`` (equal shares); ``None``: no mixing.
        epoch_samples: samples per training epoch under ``part_weights`` (default: the total size of the
            training parts); set alone, the parts are drawn in proportion to their sizes.
        max_batch_memory: the most bytes a training batch's step may keep for its backward, as the memory
            model predicts them (bytes, or a size such as ``"20GiB"``); training batches then hold as many
            scenes as fit, and ``train_batch_size`` is not used. ``None``: batches of ``train_batch_size``.
        max_batch_agents, max_batch_lanes: the most agents / lanes a training batch may hold (alone or with
            ``max_batch_memory``).
        over_budget: a training scene over a batch limit on its own stops the run before training
            (``"error"``) or is left out, counted and logged (``"skip"``).
        memory_model: a memory model file (JSON, from ``benchmarks/fit_memory_model.py``); ``None``: fit one
            at the start of the run from measured training steps of the trainer's module, kept in the cache.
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
        parts: dict[str, list[dict[str, Any]]] | None = None,
        part_weights: dict[str, float] | Literal["balanced"] | None = None,
        epoch_samples: int | None = None,
        max_batch_memory: int | str | None = None,
        max_batch_agents: int | None = None,
        max_batch_lanes: int | None = None,
        over_budget: Literal["error", "skip"] = "error",
        memory_model: str | None = None,
    ) -> None:
        super().__init__()
        if dataset not in BENCHMARKS:
            raise ValueError(f"data.dataset must be one of {sorted(BENCHMARKS)}, got {dataset!r}")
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
        self.role_parts = _parse_parts(parts)
        if part_weights is not None and "train" not in self.role_parts:
            raise ValueError("data.part_weights weighs the parts of data.parts.train, which is not set")
        self.part_weights, self.epoch_samples = part_weights, epoch_samples
        check_part_weights([name or "train" for name in self.part_names("train")], part_weights, epoch_samples)
        self.mixture: Mixture | None = None  # set by train_mixture()
        self.limits = Limits(parse_memory(max_batch_memory), max_batch_agents, max_batch_lanes)
        self.over_budget, self.memory_model = over_budget, memory_model
        check_memory_options(self.limits, over_budget, memory_model, part_weights, epoch_samples)
        self.batch_plans: dict[int, BatchPlan] = {}  # per world size, set by the training loader
        for role in self.role_parts:
            self.splits[role] = self.role_parts[role][0].split
        if "predict" not in self.role_parts and "test" in self.role_parts and predict_split is None:
            self.role_parts["predict"] = self.role_parts["test"]
        self._check_time_split()
        self.datasets: dict[Role, ScenarioDataset | ConcatDataset] = {}
        self.part_datasets: dict[Role, list[ScenarioDataset]] = {}

    def _check_time_split(self) -> None:
        """Refuse a time split of one recording split whose other part is missing (one role takes a
        part, the other all windows): the training windows would then share frames with the validation
        windows. Equal parts (e.g. evaluating on the training windows) are deliberate and allowed."""
        for train in self.parts("train"):
            for val in self.parts("val"):
                if train.split != val.split:
                    continue
                if _is_case_selection(train.options) or _is_case_selection(val.options):
                    _check_case_selections(train, val)
                    continue
                windows = {"train": train.options.get("windows", "all"), "val": val.options.get("windows", "all")}
                if windows["train"] == windows["val"] or "all" not in windows.values():
                    continue
                raise ValueError(
                    f"data.split_options: split {train.split!r} is used for training with windows={windows['train']!r} "
                    f"and for validation with windows={windows['val']!r}, so training windows overlap validation "
                    "windows; set data.split_options.train.windows: train and data.split_options.val.windows: val (a "
                    "command-line override of one key, e.g. --data.split_options.train.window_stride, replaces the "
                    "role's whole dict: pass --data.split_options.train '{windows: train, window_stride: 2}')"
                )

    def parts(self, role: Role) -> list[Part]:
        """The sources of a role: its ``parts``, or the one ``<role>_split`` (``[]`` if unset)."""
        if role in self.role_parts:
            return [Part(p.name, p.split, {**self.source_options, **p.options}) for p in self.role_parts[role]]
        split = self.splits[role]
        return [] if split is None else [Part(None, split, self._options(role))]

    def part_names(self, role: Role) -> list[str | None]:
        """The names of a role's parts (``[None]`` for a single ``<role>_split``)."""
        return [part.name for part in self.parts(role)]

    def part_source(self, part: Part) -> ScenarioSource:
        return make_source(
            self.dataset,
            self.root,
            part.split,
            num_historical_steps=self.num_historical_steps,
            num_future_steps=self.num_future_steps,
            **part.options,
        )

    def source(self, role: Role) -> ScenarioSource:
        """The raw source of a one-part role's split (see :meth:`parts` for roles of several parts)."""
        parts = self.parts(role)
        if not parts:
            raise ValueError(f"no {role} split is configured (set data.{role}_split)")
        if len(parts) > 1:
            raise ValueError(f"the {role} role has {len(parts)} parts; use parts({role!r}) and part_source()")
        return self.part_source(parts[0])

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

    def _sources(self, roles: tuple[Role, ...] = ROLES) -> list[tuple[Role, ScenarioSource]]:
        """The source of every configured part of ``roles``, each cache once (predict shares the test
        split's cache), with the first role that reads it."""
        seen: set[tuple[str, str]] = set()
        sources = []
        for role in roles:
            for part in self.parts(role):
                source = self.part_source(part)
                key = (source.cache_name, str(self._cache_dir(source)))
                if key not in seen:
                    seen.add(key)
                    sources.append((role, source))
        return sources

    def _stage(self) -> str | None:
        """The trainer's stage (``"fit"``, ``"validate"``, ``"test"``, ``"predict"``), or ``None`` without one."""
        trainer = self.trainer
        return None if trainer is None or trainer.state.fn is None else str(trainer.state.fn.value)

    def prepare_data(self) -> None:
        """Convert (or, with ``preprocess=False``, check) the caches of the splits the trainer's stage
        needs (``fit``: train and val; without a trainer every configured split).

        Every split is checked before any is converted: a split folder that does not exist (and has no
        ready cache) or that holds no scenario of the dataset's layout is an error naming the folder and
        the layout expected (a split that ends with no scenario after conversion too:
        :class:`EmptySplitError`). Without a trainer, a split with neither a raw folder nor a ready cache
        is left out (with a log line); ``setup`` reports it if a stage needs it. A missing ``root`` with no
        ready cache at all is an error.
        """
        stage = self._stage()
        sources = self._sources(_STAGE_ROLES[stage] if stage else ROLES)
        ready = [read_manifest(source, self._cache_dir(source))[0] is not None for _, source in sources]
        if not self.root.is_dir() and not any(ready):
            raise FileNotFoundError(
                f"data.root {self.root} does not exist and no cache is ready: set data.root to the {self.dataset} "
                f"folder holding the split folders {sorted({source.split for _, source in sources})}"
            )
        convert = []
        for (role, source), is_ready in zip(sources, ready):
            if not is_ready and not source.split_dir.is_dir():
                if stage is not None:
                    key = f"data.parts.{role}" if role in self.role_parts else f"data.{role}_split"
                    raise FileNotFoundError(_missing_split_message(source, role, key))
                log.info(
                    "%s split %r: no raw folder %s and no cache; left out", self.dataset, source.split, source.split_dir
                )
                continue
            if not is_ready and not source.keys():
                raise EmptySplitError(
                    f"{self.dataset} split {source.split!r}: folder {source.split_dir} holds no {self.dataset} "
                    f"scenario; expected {source.layout_hint()} (check data.root and data.dataset)"
                )
            convert.append(source)
        for source in convert:
            manifest, report = ensure_cache(
                source,
                self._cache_dir(source),
                build=self.preprocess,
                num_workers=self.preprocess_workers,
                on_error=self.on_error,
            )
            if report is not None:
                log.info("%s", report.summary())
            if not manifest["keys"]:
                raise EmptySplitError(
                    f"{self.dataset} split {source.split!r}: none of the scenarios of {source.split_dir} could be "
                    f"converted ({len(manifest['skipped'])} skipped, see the preprocessing report); check the files"
                )

    def setup(self, stage: str | None = None) -> None:
        """Open the caches the stage needs (all configured splits when ``stage`` is ``None``)."""
        roles = [role for role in (_STAGE_ROLES[stage] if stage else ROLES) if self.parts(role)]
        distributed = self.trainer is not None and self.trainer.world_size > 1
        for role in roles:
            if role in self.datasets:
                continue
            datasets = []
            for part in self.parts(role):
                source = self.part_source(part)
                datasets.append(
                    ScenarioDataset(
                        None,
                        source,
                        None,
                        transform=self.train_transform() if role == "train" else self.eval_transform(),
                        cache_dir=self._cache_dir(source),
                        num_workers=self.preprocess_workers,
                        on_error=self.on_error,
                        build=self.preprocess and not distributed,  # ranks only read what prepare_data built
                    )
                )
            self.part_datasets[role] = datasets
            self.datasets[role] = datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)

    def _loader(self, role: Role) -> DataLoader | list[DataLoader]:
        if role not in self.datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test", "predict": "predict"}[role])
        if role not in self.datasets:
            raise ValueError(f"no {role} split is configured (set data.{role}_split)")
        if role == "train" and self.limits.active:
            return self._memory_loader()
        mixture = self.train_mixture() if role == "train" else None
        if mixture is not None:
            return self._mixture_loader(mixture)
        if role == "train":  # resumable mid-epoch, under DDP the rank's share
            distributed = self.trainer is not None and self.trainer.world_size > 1
            return ResumableDataLoader(
                self.datasets[role],
                batch_size=self.batch_sizes[role],
                shuffle=self.shuffle,
                num_replicas=self.trainer.world_size if distributed else 1,
                rank=self.trainer.global_rank if distributed else 0,
                num_workers=self.num_workers,
                pin_memory=self.pin_memory,
                persistent_workers=self.persistent_workers and self.num_workers > 0,
            )
        loaders = [self._plain_loader(dataset, role) for dataset in self.part_datasets[role]]
        return loaders[0] if role not in self.role_parts else loaders  # one loader per named part

    def train_mixture(self) -> Mixture | None:
        """The training parts' :class:`~datamodules.samplers.Mixture` under ``part_weights`` /
        ``epoch_samples`` (``None`` without either); needs the training data set up."""
        if self.part_weights is None and self.epoch_samples is None:
            return None
        if self.mixture is None:
            names = [name or "train" for name in self.part_names("train")]
            sizes = [len(dataset) for dataset in self.part_datasets["train"]]
            self.mixture = Mixture.build(names, sizes, self.part_weights, self.epoch_samples)
        return self.mixture

    def _mixture_loader(self, mixture: Mixture) -> DataLoader:
        """The weighted training loader: resumable on one device, a rank's equal share under DDP; prints
        and logs the samples each part gives per epoch (``train_samples_<part>``)."""
        dataset, kwargs = self.datasets["train"], {"num_workers": self.num_workers, "pin_memory": self.pin_memory}
        kwargs["persistent_workers"] = self.persistent_workers and self.num_workers > 0
        world_size = 1 if self.trainer is None else self.trainer.world_size
        if world_size == 1:
            loader = MixtureDataLoader(dataset, mixture, self.batch_sizes["train"], self.shuffle, **kwargs)
        else:
            seed = int(os.environ.get("PL_GLOBAL_SEED", 0))  # the seed Lightning gives its own samplers
            sampler = DistributedMixtureSampler(
                dataset, mixture, world_size, self.trainer.global_rank, shuffle=self.shuffle, seed=seed
            )
            generator = torch.Generator().manual_seed(0)  # workers' base seeds, as _plain_loader
            loader = DataLoader(
                dataset, batch_size=self.batch_sizes["train"], sampler=sampler, generator=generator, **kwargs
            )
        rank_zero_info(mixture.describe(len(loader), world_size))
        if self.trainer is not None and self.trainer.logger is not None:
            counts = {f"train_samples_{name}": float(count) for name, count in mixture.summary().items()}
            self.trainer.logger.log_metrics(counts, step=self.trainer.global_step)
        return loader

    def _memory_loader(self) -> DataLoader:
        """The memory-bounded training loader (:func:`datamodules.memory_plan.memory_loader`)."""
        return memory_loader(self, self._cache_dir(self.part_source(self.parts("train")[0])))

    def _plain_loader(self, dataset: Any, role: Role) -> DataLoader:
        """An evaluation loader (``role``: val, test or predict), in order."""
        sampler = None
        if self.trainer is not None and self.trainer.world_size > 1:
            # evaluation under DDP: every scene on exactly one rank (Lightning's sampler pads with
            # repeated scenes, which the metric sums would count twice)
            sampler = UnrepeatedDistributedSampler(
                dataset, num_replicas=self.trainer.world_size, rank=self.trainer.global_rank, shuffle=False
            )
        return DataLoader(
            dataset,
            batch_size=self.batch_sizes[role],
            sampler=sampler,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            generator=torch.Generator().manual_seed(0),  # workers' base seeds: the global generator is not drawn
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader | list:
        """The validation loader. Without a validation split (``data.val_split: null`` and no val parts)
        ``fit`` trains without validating (``[]``); ``validate`` is refused, naming the key to set."""
        fitting = getattr(getattr(getattr(self, "trainer", None), "state", None), "fn", None) == "fit"
        if fitting and not self.parts("val"):
            return []
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict")


class EmptySplitError(FileNotFoundError):
    """A split that a stage needs holds no scenario (the message names the folder and the layout expected)."""


def _missing_split_message(source: ScenarioSource, role: Role, key: str) -> str:
    """Why a needed split folder is missing (``key``: the option that names it), and what to set instead
    (``val``: how to validate on part of another split)."""
    message = (
        f"{source.dataset} split {source.split!r}: folder {source.split_dir} does not exist; expected "
        f"{source.layout_hint()} (check data.root and {key})"
    )
    if role == "val":
        message += (
            "; to validate on held-out scenes of another split, set data.parts.val (and data.parts.train), e.g. "
            "cases of a case file with options {files: [<file stem>], case_range: [first, last]}, or "
            "data.val_split: null to train without validation"
        )
    return message


def _is_case_selection(options: dict[str, Any]) -> bool:
    return options.get("files") is not None or options.get("case_range") is not None


def _check_case_selections(train: Part, val: Part) -> None:
    """Refuse a training and a validation selection of one case split that can share a case: both
    read a common case file (``files`` unset means all of them) and their ``case_range`` overlap."""
    train_files, val_files = train.options.get("files"), val.options.get("files")
    if train_files is not None and val_files is not None and not set(train_files) & set(val_files):
        return
    low = [float("-inf"), float("inf")]
    (a, b), (c, d) = (p.options.get("case_range") or low for p in (train, val))
    if b < c or d < a:
        return
    raise ValueError(
        f"data.parts: training part {train.name!r} and validation part {val.name!r} both select cases of split "
        f"{train.split!r} (case_range {train.options.get('case_range')} and {val.options.get('case_range')}, files "
        f"{train_files} and {val_files}), so a validation case would be in training; make the ranges disjoint"
    )


def _parse_parts(parts: dict[str, list[dict[str, Any]]] | None) -> dict[Role, list[Part]]:
    """``data.parts`` as :class:`Part` lists, with errors naming the bad entry."""
    parsed: dict[Role, list[Part]] = {}
    for role, entries in (parts or {}).items():
        if role not in ROLES:
            raise ValueError(f"data.parts keys must be among {ROLES}, got {role!r}")
        if not entries:
            raise ValueError(f"data.parts.{role} is empty")
        items = []
        for i, entry in enumerate(entries):
            unknown = set(entry) - {"name", "split", "options"}
            if unknown or "name" not in entry or "split" not in entry:
                raise ValueError(f"data.parts.{role}[{i}] must be {{name, split, options}}, got keys {sorted(entry)}")
            if not PART_NAME.match(str(entry["name"])):
                raise ValueError(f"data.parts.{role}[{i}].name {entry['name']!r}: use letters and digits only")
            items.append(Part(str(entry["name"]), str(entry["split"]), dict(entry.get("options") or {})))
        names = [item.name for item in items]
        if len(set(names)) != len(names):
            raise ValueError(f"data.parts.{role}: part names repeat ({names})")
        parsed[role] = items  # type: ignore[index]
    return parsed
