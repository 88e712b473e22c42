"""Memory models of the shipped GAMDTP configurations, and the training batches that fit a GPU.

The run-time side (scene sizes, the exact kept-bytes measurement, the fit, the memory-bounded batches) is in
:mod:`datamodules.memory_sizes` and :mod:`datamodules.memory_batches`; a run fits its own model at its start.
This module fits the paper configurations offline (``benchmarks/fit_memory_model.py``): it builds the module
from the config files as ``gamdtp fit`` does, measures the training steps of single scenes and of batches,
fits on some scenes with the run's own procedure (:func:`~datamodules.memory_sizes.fit_from_measurements`) and
reports the error on the others, then turns a GPU's memory into the ``data.max_batch_memory`` that leaves room
for the rest of a step (:func:`max_batch_memory`) and into scenes per batch (:func:`scenes_per_batch`).

What a step needs besides the kept activations: the parameters, their gradients and AdamW's two moments
(16 bytes per float32 parameter), the CUDA context and the caching allocator's reserve
(:data:`RESERVED_BYTES`), and the backward's transient working set on top of what the forward kept
(:data:`PEAK_FACTOR`: the whole step's peak over the kept bytes, measured on CPU 1.01-1.07 on Argoverse 1 scenes
with the paper's model, rounded up for the allocator's fragmentation).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from torch_geometric.data import Batch

from datamodules.memory_sizes import (
    SIZES,
    MemoryModel,
    SizeSpec,
    fit_from_measurements,
    module_step_bytes,
    scene_sizes,
)

GIB = 2**30
RESERVED_BYTES = int(1.5 * GIB)
"""CUDA context, cuDNN / cuBLAS workspaces and the caching allocator's reserve, kept out of the budget."""
PEAK_FACTOR = 1.15
"""A training step's peak over the bytes its forward keeps for the backward (see the module docstring)."""
BYTES_PER_PARAMETER = 16
"""float32 parameter, gradient and AdamW's two moments."""
GPUS_GIB = (24, 40, 80)

PAPER_CONFIGS: dict[str, tuple[str, ...]] = {
    "argoverse1": ("configs/argoverse1.yaml",),
    "argoverse1_hpnet": ("configs/argoverse1.yaml", "configs/ablation/hpnet.yaml"),
    "av2": ("configs/av2.yaml",),
    "av2_hpnet": ("configs/av2.yaml", "configs/ablation/hpnet.yaml"),
    "interaction": ("configs/interaction.yaml",),
    "interaction_hpnet": ("configs/interaction.yaml", "configs/ablation/hpnet.yaml"),
}
"""The configurations of the paper's runs (``configs/ablation/hpnet.yaml`` layered on each dataset's)."""


def module_from_configs(configs: Sequence[str], overrides: Sequence[str] = ()) -> Any:  # noqa: ANN401
    """The LightningModule and datamodule that ``gamdtp fit --config ...`` builds (nothing is read or run)."""
    from gamdtp.lightning_cli import build

    argv = [item for config in configs for item in ("--config", config)]
    cli = build([*argv, "--data.root", "unused", "--trainer.logger", "false", *overrides])
    return cli.model, cli.datamodule


def size_spec(module: Any) -> SizeSpec:  # noqa: ANN401
    """The :class:`SizeSpec` of a GAMDTPModule (its network's radii and clamped windows)."""
    return SizeSpec.of_module(module, module.hparams["num_historical_steps"])


def parameters(module: Any) -> int:  # noqa: ANN401
    return sum(p.numel() for p in module.parameters())


def max_batch_memory(gpu_bytes: float, num_parameters: int) -> int:
    """The ``data.max_batch_memory`` that lets a training step fit ``gpu_bytes`` of GPU memory."""
    return int((gpu_bytes - RESERVED_BYTES - BYTES_PER_PARAMETER * num_parameters) / PEAK_FACTOR)


def scenes_per_batch(model: MemoryModel, sizes: np.ndarray, budget: float) -> int:
    """How many scenes of ``sizes [len(SIZES)]`` a batch within ``budget`` (predicted bytes) holds."""
    per_scene = float(np.asarray(sizes) @ model.weights())
    return max(0, int((budget - model.batch_bytes) // per_scene))


class Measurements:
    """Kept bytes of training steps of ``module`` on batches of ``graphs`` (by scene index), each measured once."""

    def __init__(self, module: Any, graphs: Sequence[Any], progress: Callable[[str], None] | None = None) -> None:
        self.module, self.graphs, self.progress = module, list(graphs), progress
        self.done: dict[tuple[int, ...], int] = {}

    def __call__(self, batch: Sequence[int]) -> int:
        key = tuple(sorted(int(i) for i in batch))
        if key not in self.done:
            self.done[key] = module_step_bytes(self.module, Batch.from_data_list([self.graphs[i] for i in key]))
            if self.progress is not None:
                self.progress(f"  scenes {list(key)}: {self.done[key] / GIB:.3f} GiB kept")
        return self.done[key]


def fit_and_hold_out(
    sizes: np.ndarray, measure: Callable[[Sequence[int]], int], spec: SizeSpec, fit_scenes: Sequence[int], seed: int = 0
) -> tuple[MemoryModel, dict[str, Any]]:
    """The model fit on the scenes ``fit_scenes`` as a run fits it (:func:`fit_from_measurements`), and its
    relative errors (predicted / measured - 1) on every other scene alone and on random batches of 2-3 of them."""
    fit_scenes = [int(i) for i in fit_scenes]
    local = sizes[fit_scenes]
    model = fit_from_measurements(local, lambda batch: measure([fit_scenes[i] for i in batch]), spec, seed=seed)
    others = [i for i in range(len(sizes)) if i not in set(fit_scenes)]
    rng = np.random.default_rng(seed + 1)
    batches = [[i] for i in others]
    for _ in range(min(4, len(others) // 2)):
        batches.append(sorted(int(i) for i in rng.choice(others, size=min(len(others), 2 + _ % 2), replace=False)))
    errors = [float(model.predict(sizes[b].sum(axis=0)) / measure(b) - 1.0) for b in batches]
    return model, {"batches": batches, "errors": errors}


def describe_sizes(sizes: np.ndarray) -> dict[str, float]:
    return dict(zip(SIZES, (float(x) for x in sizes)))


def write_model(model: MemoryModel, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)


# --- predicting a training step's peak ----------------------------------------------------------------------

SOURCE = Path(__file__).resolve().parents[1]
STORED_MODELS = SOURCE / "benchmarks" / "results" / "memory_models"
"""The offline models of :data:`PAPER_CONFIGS` (``benchmarks/fit_memory_model.py``; a source checkout's)."""
MEMORY_NEUTRAL = frozenset({"dropout"})
"""Network settings a model fit on one value holds for on another (dropout's masks are bytes per attention
coefficient, a small share of what a step keeps: a model fit with dropout over-predicts a run without it)."""
GRADIENT_BYTES = 4
"""float32 bytes of each parameter's gradient, allocated during the backward."""


def _memory_settings(module: Any) -> dict[str, Any]:  # noqa: ANN401
    """What a step's memory depends on: the network's config (defaults filled in) and the dataset."""
    config = {key: value for key, value in asdict(module.net.config).items() if key not in MEMORY_NEUTRAL}
    return {**config, "dataset": module.hparams.get("dataset")}


def stored_model(module: Any, folder: Path = STORED_MODELS) -> tuple[MemoryModel, str] | None:  # noqa: ANN401
    """The offline model of the paper configuration whose network has ``module``'s settings (those of
    :data:`MEMORY_NEUTRAL` aside) and size spec, with its file's name; ``None`` where none matches."""
    wanted, spec = _memory_settings(module), size_spec(module)
    for name, configs in PAPER_CONFIGS.items():
        path = folder / f"{name}.json"
        if not path.is_file():
            continue
        model = MemoryModel.load(path)
        if (
            model.spec == spec
            and _memory_settings(module_from_configs([str(SOURCE / c) for c in configs])[0]) == wanted
        ):
            return model, str(path)
    return None


def fit_now(module: Any, graphs: Sequence[Any]) -> MemoryModel:  # noqa: ANN401
    """A model of ``module`` fit on ``graphs`` (scenes with targets) as a run fits its own at its start
    (:func:`~datamodules.memory_sizes.fit_from_measurements`), the steps measured on the module's device."""
    spec = size_spec(module)
    sizes = np.stack([scene_sizes(graph, spec) for graph in graphs])
    measure = Measurements(module, graphs)
    return fit_from_measurements(sizes, measure, spec)


def batch_sizes(model: MemoryModel, batch: Batch) -> np.ndarray:
    """The :data:`SIZES` of ``batch`` (the sum of its scenes') under ``model``'s spec, ``[len(SIZES)]``."""
    scenes = batch.cpu().to_data_list()
    return np.sum([scene_sizes(scene, model.spec) for scene in scenes], axis=0)


def predicted_peak(model: MemoryModel, module: Any, batch: Batch) -> float:  # noqa: ANN401
    """The peak bytes of a training step of ``module`` on ``batch`` above what is allocated before it (the
    parameters and the optimiser's state): :data:`PEAK_FACTOR` times the kept bytes ``model`` predicts, plus
    the gradients."""
    return PEAK_FACTOR * float(model.predict(batch_sizes(model, batch))) + GRADIENT_BYTES * parameters(module)
