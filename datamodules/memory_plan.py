"""The training run's :class:`~datamodules.memory_batches.BatchPlan`: sizes, memory model and costs of its scenes.

:func:`training_plan` is what :class:`~datamodules.datamodule.GAMDTPDataModule` calls for its memory-bounded
training loader. On one process, or on rank 0 of a DDP run (the others receive the costs by the strategy's
broadcast, so that every rank plans the same batches):

1. the :mod:`sizes <datamodules.memory_sizes>` of every training scene under the model's
   :class:`~datamodules.memory_sizes.SizeSpec`, read once from the scenario cache and kept beside it
   (``memory_sizes-<spec>.npz`` in each split's cache folder);
2. with ``data.max_batch_memory``, the memory model: ``data.memory_model`` (a JSON file), or else one fit now
   from about 20 measured training steps of the trainer's own module (on its device, under its precision) on
   chosen training scenes (:func:`~datamodules.memory_sizes.measurement_plan`), kept in
   ``<cache root>/memory_models/`` under a hash of what it was fit for (the module's class and
   hyper-parameters, device, precision, torch version), so a later run of the same setup reads it;
3. the costs: predicted bytes, agents and lanes of every scene.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from bisect import bisect_right
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch_geometric.data import Batch

from datamodules.atomic import UnwritableFolderError
from datamodules.memory_batches import BatchPlan, MemoryBatchLoader, SceneCosts
from datamodules.memory_sizes import (
    SIZES,
    MemoryModel,
    MemoryModelError,
    SizeSpec,
    compute_sizes,
    fit_from_measurements,
    module_step_bytes,
    read_sizes,
    sizes_file,
    write_sizes,
)

log = logging.getLogger(__name__)

MODELS_FOLDER = "memory_models"
"""The folder of the cache root that keeps the memory models fit at the start of runs."""


def memory_loader(datamodule: Any, cache_root: Path) -> MemoryBatchLoader:
    """``datamodule``'s memory-bounded training loader: its rank's batches under DDP, resumable; prints the plan
    and logs the scenes left out over the limits (``train_scenes_over_budget``)."""
    trainer = datamodule.trainer
    world_size, rank = (1, 0) if trainer is None else (trainer.world_size, trainer.global_rank)
    if world_size not in datamodule.batch_plans:
        datamodule.batch_plans[world_size] = training_plan(datamodule, cache_root)
    plan = datamodule.batch_plans[world_size]
    seed = None if world_size == 1 else int(os.environ.get("PL_GLOBAL_SEED", 0))  # the same on every rank
    loader = MemoryBatchLoader(
        datamodule.datasets["train"],
        plan,
        datamodule.shuffle,
        world_size,
        rank,
        seed,
        num_workers=datamodule.num_workers,
        pin_memory=datamodule.pin_memory,
        persistent_workers=datamodule.persistent_workers and datamodule.num_workers > 0,
    )
    rank_zero_info(plan.describe())
    if len(plan.skipped):
        names = [plan.costs.name(int(i)) for i in plan.skipped[:10]]
        log.warning("%d training scenes over the batch limits left out: %s", len(plan.skipped), ", ".join(names))
    if trainer is not None and trainer.logger is not None:
        trainer.logger.log_metrics({"train_scenes_over_budget": float(len(plan.skipped))}, step=trainer.global_step)
    return loader


def training_plan(datamodule: Any, cache_root: Path) -> BatchPlan:
    """The :class:`BatchPlan` of ``datamodule``'s training parts under its limits (``datamodule.limits``,
    ``over_budget``, ``shuffle``, ``memory_model``), for its trainer's world size; memory models fit here are kept
    under ``cache_root``."""
    trainer = datamodule.trainer
    world_size = 1 if trainer is None else trainer.world_size
    result: tuple[str, Any] | None = None
    if world_size == 1 or trainer.is_global_zero:
        try:
            result = ("costs", training_costs(datamodule, cache_root))
        except Exception as error:  # every rank raises it, none waits in the broadcast
            if world_size == 1:
                raise
            result = ("error", error)
    if world_size > 1:
        result = trainer.strategy.broadcast(result, src=0)
    kind, value = result
    if kind == "error":
        raise value
    return BatchPlan(value, datamodule.limits, datamodule.over_budget, world_size, datamodule.shuffle)


def _module(datamodule: Any) -> Any:  # noqa: ANN401 - a LightningModule, or None
    trainer = datamodule.trainer
    return None if trainer is None else trainer.lightning_module


def training_costs(datamodule: Any, cache_root: Path) -> SceneCosts:
    """Predicted bytes, agents and lanes of every training scene (the parts in order)."""
    datasets = datamodule.part_datasets["train"]
    module, h = _module(datamodule), datamodule.num_historical_steps
    model = None if datamodule.memory_model is None else MemoryModel.load(datamodule.memory_model)
    expected = SizeSpec(h) if module is None else SizeSpec.of_module(module, h)
    if model is not None and module is not None and model.spec != expected:
        raise MemoryModelError(
            f"data.memory_model {datamodule.memory_model} was fit for sizes {model.spec}, but this model's are "
            f"{expected}: fit one for this model (benchmarks/fit_memory_model.py), or leave data.memory_model unset "
            "to fit it at the start of the run"
        )
    spec = expected if model is None else model.spec
    sizes = np.concatenate([dataset_sizes(dataset, spec, datamodule.num_workers) for dataset in datasets])
    names = [key for dataset in datasets for key in dataset.keys]
    if datamodule.limits.memory is not None and model is None:
        if module is None:
            raise MemoryModelError(
                "data.max_batch_memory needs a memory model: set data.memory_model to a file written by "
                "benchmarks/fit_memory_model.py, or train through a Trainer (which fits one from the training scenes)"
            )
        model = startup_model(datamodule, module, spec, sizes, cache_root)
    memory = np.zeros(len(sizes)) if model is None else sizes @ model.weights()
    return SceneCosts(
        memory=memory,
        agents=sizes[:, SIZES.index("agent_steps")] / spec.num_historical_steps,
        lanes=sizes[:, SIZES.index("lanes")],
        batch_bytes=0.0 if model is None else model.batch_bytes,
        names=names,
    )


def dataset_sizes(dataset: Any, spec: SizeSpec, num_workers: int = 0) -> np.ndarray:
    """The sizes of a :class:`~datamodules.dataset.ScenarioDataset`'s scenes, kept beside its cache (read back
    while the cache build is the same; an unwritable cache folder only costs the next run the reading)."""
    path = sizes_file(dataset.processed_dir, spec)
    fingerprint = dataset.manifest["fingerprint"]
    sizes = read_sizes(path, fingerprint, dataset.keys)
    if sizes is None:
        start = time.perf_counter()
        sizes = compute_sizes(dataset, spec, num_workers)
        log.info("sizes of %d scenes of %s read in %.1f s", len(sizes), dataset, time.perf_counter() - start)
        try:
            write_sizes(path, fingerprint, dataset.keys, sizes)
        except UnwritableFolderError as error:
            log.warning("the scenes' sizes are not kept for the next run: %s", error)
    return sizes


def model_identity(module: Any, spec: SizeSpec, precision: str) -> dict[str, Any]:  # noqa: ANN401
    """What a memory model fit on ``module`` holds for: its class, hyper-parameters, device, precision, torch."""
    device = module.device
    identity = {
        "module": f"{type(module).__module__}.{type(module).__qualname__}",
        "hparams": dict(module.hparams),
        "device": device.type if device.type != "cuda" else f"cuda:{torch.cuda.get_device_name(device)}",
        "precision": precision,
        "torch": torch.__version__,
        "spec": asdict(spec),
    }
    return json.loads(json.dumps(identity, sort_keys=True, default=str))


def startup_model(datamodule: Any, module: Any, spec: SizeSpec, sizes: np.ndarray, cache_root: Path) -> MemoryModel:
    """The memory model of the trainer's module: the one kept for this setup under ``cache_root``, or one fit now
    from measured training steps on training scenes (then kept)."""
    trainer = datamodule.trainer
    identity = model_identity(module, spec, str(trainer.precision))
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]
    path = cache_root / MODELS_FOLDER / f"memory_model-{digest}.json"
    if path.is_file():
        try:
            model = MemoryModel.load(path)
        except MemoryModelError as error:
            log.warning("%s; fitting the memory model again", error)
        else:
            if model.identity == identity:
                rank_zero_info(f"memory model of this setup read from {path}")
                return model
    datasets = datamodule.part_datasets["train"]
    offsets = np.cumsum([0] + [len(dataset) for dataset in datasets]).tolist()
    transform = datamodule.eval_transform()

    def graph(index: int) -> Any:  # noqa: ANN401 - a ScenarioData with its targets
        part = bisect_right(offsets, index) - 1
        return transform(datasets[part].get(index - offsets[part]))

    def measure(batch: list[int]) -> int:
        scenes = Batch.from_data_list([graph(i) for i in batch])
        return module_step_bytes(module, scenes, context=trainer.precision_plugin.train_step_context)

    start = time.perf_counter()
    model = fit_from_measurements(sizes, measure, spec, identity)
    model.fit_seconds = time.perf_counter() - start
    rank_zero_info(describe_fit(model, f"fit at the start of the run ({path})"))
    try:
        model.save(path)
    except UnwritableFolderError as error:
        log.warning("the memory model is not kept for the next run: %s", error)
    return model


def describe_fit(model: MemoryModel, where: str) -> str:
    """One line: the fit's measured steps, time and relative errors."""
    fit, held = model.errors.get("fit", []), model.errors.get("held_out", [])

    def span(errors: list[float]) -> str:
        return f"{100 * min(errors):+.1f} % to {100 * max(errors):+.1f} %" if errors else "none"

    return (
        f"memory model {where}: {len(fit) + len(held)} measured training steps in {model.fit_seconds:.1f} s; "
        f"predicted / measured - 1 on the {len(fit)} fitted: {span(fit)} (margin {model.margin:.3f}), on "
        f"{len(held)} held out: {span(held)}"
    )
