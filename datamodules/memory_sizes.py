"""What a training step keeps for its backward, as a linear function of a scene's sizes.

The memory-bounded batches of :mod:`datamodules.memory_batches` need, for every training scene, the bytes
that a training step on it keeps allocated for the backward pass (the activations: every tensor autograd
saves, counted once per storage, the parameters left out). This module holds the three pieces:

* **Sizes** (:func:`scene_sizes`): one row of :data:`SIZES` per scene, read from its graph
  (:class:`~datamodules.graph.ScenarioData`) under the model's :class:`SizeSpec` (history length, radii,
  temporal windows): the agent steps and the visible (agent, step) pairs, the edges of each kind the network
  builds (history and historical-prediction edges along time, agent -> agent edges within ``agent_radius`` at
  the same step, lane -> pair edges within ``lane_radius``), the lanes, lane pieces and lane relations. A batch's
  sizes are the sum of its scenes'. Sizes are read from the cached graph before augmentation: occlusion only
  removes agents steps and lanes, so they bound the augmented scene's from above.
* **Measurement** (:func:`kept_bytes`): the exact bytes a LightningModule's ``training_step`` keeps for the
  backward, from autograd's saved-tensor hooks. The hook records each saved tensor's storage and lets the
  tensor go at once (a ``StorageWeakRef`` tells whether a storage seen before is still alive, so a storage is
  counted once while it lives and again if its memory is freed and reused), so measuring a step needs only the
  memory of its largest intermediate, not of everything it keeps.
* **Model** (:class:`MemoryModel`): ``bytes(batch) = margin * (intercept + sum_i coefficient_i * size_i)``, the
  coefficients fit by non-negative least squares on relative errors (:func:`fit_memory_model`) over measured
  single scenes and batches. Non-negative coefficients make a batch's prediction grow with every scene added,
  so a part of a batch never costs more than the batch (what lets :mod:`datamodules.memory_batches` split
  batches freely); ``margin`` (>= 1) is the largest ratio measured / predicted over the fitted measurements, so
  the model is an upper envelope of what it was fit on. Stored as JSON (:meth:`MemoryModel.save`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from datamodules.atomic import atomic_path
from datamodules.graph import LANE, LANE_PIECE, LANE_RELATIONS

SIZES: tuple[str, ...] = (
    "scenes",
    "agent_steps",
    "pairs",
    "history_edges",
    "historical_edges",
    "agent_edges",
    "lane_edges",
    "lanes",
    "lane_pieces",
    "lane_relations",
)
"""The sizes of a scene, in the order of :func:`scene_sizes`' row: ``scenes`` (1 per scene), ``agent_steps``
(agents x historical steps), ``pairs`` (visible (agent, historical step) pairs, the queries are ``K`` per
pair), ``history_edges`` (state ``(n, t')`` -> pair ``(n, t)``, ``0 <= t - t' <= history_window``),
``historical_edges`` (``0 < t - t' <= prediction_window``), ``agent_edges`` (ordered pairs of visible agents
within ``agent_radius`` at one step), ``lane_edges`` (lane -> pair within ``lane_radius``), ``lanes``,
``lane_pieces`` and ``lane_relations`` (left / right / predecessor / successor edges)."""

MODEL_FORMAT = "gamdtp-memory-model"


class MemoryModelError(ValueError):
    """A memory model that cannot be used: not a memory model file, or fit for other sizes than the model's."""


SIZES_FORMAT = "gamdtp-memory-sizes"


@dataclass(frozen=True)
class SizeSpec:
    """The model settings a scene's sizes depend on (``inf`` radius: every agent / lane counts)."""

    num_historical_steps: int
    lane_radius: float = math.inf
    agent_radius: float = math.inf
    history_window: int | None = None  # None: the whole history (clamped to it)
    prediction_window: int | None = None

    def __post_init__(self) -> None:
        h = int(self.num_historical_steps)
        for name in ("history_window", "prediction_window"):
            value = getattr(self, name)
            object.__setattr__(self, name, h if value is None else min(int(value), h))
        object.__setattr__(self, "lane_radius", float(self.lane_radius))
        object.__setattr__(self, "agent_radius", float(self.agent_radius))

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], num_historical_steps: int) -> SizeSpec:
        """The spec of settings ``lane_radius``, ``agent_radius``, ``history_window``, ``prediction_window`` and
        ``num_historical_steps`` (a missing one counts every agent / lane / step)."""
        return cls(
            num_historical_steps=int(hparams.get("num_historical_steps", num_historical_steps)),
            lane_radius=hparams.get("lane_radius", math.inf),
            agent_radius=hparams.get("agent_radius", math.inf),
            history_window=hparams.get("history_window"),
            prediction_window=hparams.get("prediction_window"),
        )

    @classmethod
    def of_module(cls, module: Any, num_historical_steps: int) -> SizeSpec:  # noqa: ANN401 - a LightningModule
        """The spec of a LightningModule: its hyper-parameters, over them its network's config where it has one
        (``module.net.config``, a dataclass, as ``GAMDTPModule``'s, which holds the defaults it was built with)."""
        values = dict(getattr(module, "hparams", {}) or {})
        config = getattr(getattr(module, "net", None), "config", None)
        if is_dataclass(config) and not isinstance(config, type):
            values.update(asdict(config))
        return cls.from_hparams(values, num_historical_steps)

    def key(self) -> str:
        """A short hash of the spec (file names of cached sizes)."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


def _window_counts(visible: Tensor, low: int, high: int) -> Tensor:
    """For every visible ``(n, t)`` of ``visible [N, H]``, the visible ``(n, t')`` with ``low <= t - t' <= high``;
    summed: a scalar."""
    padded = torch.nn.functional.pad(visible.long().cumsum(1), (1, 0))  # [N, H + 1], padded[:, j] = sum(:j)
    steps = torch.arange(visible.size(1))
    end = (steps - low + 1).clamp(min=0)  # t' <= t - low
    start = (steps - high).clamp(min=0)  # t' >= t - high
    counts = (padded[:, end] - padded[:, start]).clamp(min=0)  # [N, H]
    return (counts * visible).sum()


def _pairs_within(a: Tensor, b: Tensor, radius: float, chunk: int = 4096) -> int:
    """Pairs ``(i, j)`` with ``||a_i - b_j|| <= radius``, for ``a [A, 2]``, ``b [B, 2]`` (in chunks of ``a``)."""
    if math.isinf(radius):
        return a.size(0) * b.size(0)
    return sum(int((torch.cdist(part, b) <= radius).sum()) for part in a.split(chunk))


def scene_sizes(scene: Any, spec: SizeSpec) -> np.ndarray:
    """The :data:`SIZES` of one scene (a :class:`~datamodules.graph.ScenarioData`), ``[len(SIZES)]`` float64."""
    agent, h = scene["agent"], spec.num_historical_steps
    visible = agent.visible_mask[:, :h]  # [N, H]
    position = agent.position[:, :h].float()  # [N, H, 2]
    agent_edges = 0
    for t in range(visible.size(1)):
        here = position[visible[:, t], t]  # [n_t, 2]
        agent_edges += _pairs_within(here, here, spec.agent_radius) - here.size(0)
    lanes = scene[LANE].position.float()  # [M, 2]
    relations = sum(int(scene[LANE, name, LANE].edge_index.size(1)) for name in LANE_RELATIONS)
    history, prediction = spec.history_window or h, spec.prediction_window or h
    return np.array(
        [
            1,
            visible.numel(),
            int(visible.sum()),
            int(_window_counts(visible, 0, history)),
            int(_window_counts(visible, 1, prediction)),
            agent_edges,
            _pairs_within(position[visible], lanes, spec.lane_radius),
            lanes.size(0),
            int(scene[LANE_PIECE].num_nodes),
            relations,
        ],
        dtype=np.float64,
    )


def kept_bytes(step: Callable[[], Any], exclude: Iterable[Tensor] = ()) -> int:
    """The bytes that ``step()`` (a forward and its loss) keeps for the backward: the storages of every tensor
    autograd saves, each counted once while it lives, those of ``exclude`` (the parameters) left out. The saved
    tensors are not held, so the measurement needs no more memory than the step's largest intermediate."""
    from torch.multiprocessing.reductions import StorageWeakRef

    excluded = {tensor.untyped_storage().data_ptr() for tensor in exclude}
    live: dict[int, StorageWeakRef] = {}
    total = 0

    def pack(tensor: Tensor) -> None:
        nonlocal total
        storage = tensor.untyped_storage()
        pointer = storage.data_ptr()
        if pointer in excluded:
            return
        seen = live.get(pointer)
        if seen is None or seen.expired():
            live[pointer] = StorageWeakRef(storage)
            total += storage.nbytes()

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda _: None):
        step()
    return total


def module_step_bytes(module: Any, batch: Any, context: Callable[[], Any] | None = None) -> int:
    """:func:`kept_bytes` of ``module.training_step(batch, 0)`` (a LightningModule; its ``log`` / ``log_dict`` are
    silenced for the call, the RNG state and the buffers are put back after it), the batch on the module's device, under
    ``context()`` (the trainer's precision, e.g. ``trainer.precision_plugin.train_step_context``)."""
    import contextlib

    batch = batch.to(module.device)
    was_training = module.training
    buffers = [buffer.clone() for buffer in module.buffers()]  # e.g. batch norms' running statistics
    module.train()
    module.log, module.log_dict = (lambda *args, **kwargs: None), (lambda *args, **kwargs: None)
    devices = [module.device] if module.device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=devices), (context or contextlib.nullcontext)():
            torch.manual_seed(0)
            return kept_bytes(lambda: module.training_step(batch, 0), exclude=list(module.parameters()))
    finally:
        del module.log, module.log_dict
        module.train(was_training)
        with torch.no_grad():
            for buffer, saved in zip(module.buffers(), buffers):
                buffer.copy_(saved)


@dataclass
class MemoryModel:
    """``bytes = margin * (intercept + coefficients . sizes)`` for a batch whose :data:`SIZES` sum to ``sizes``.

    ``spec``: the :class:`SizeSpec` the sizes are read under; ``identity``: what the model was fit for (the
    module's class and hyper-parameters, device, precision), compared by the cache; ``errors``: relative errors
    (predicted / measured - 1) on the fitted and the held-out measurements.
    """

    spec: SizeSpec
    coefficients: dict[str, float]
    intercept: float
    margin: float = 1.0
    identity: dict[str, Any] = field(default_factory=dict)
    errors: dict[str, list[float]] = field(default_factory=dict)
    fit_seconds: float = 0.0

    def weights(self) -> np.ndarray:
        """``[len(SIZES)]`` bytes per unit of each size, the margin included."""
        return self.margin * np.array([self.coefficients.get(name, 0.0) for name in SIZES])

    @property
    def batch_bytes(self) -> float:
        """What every batch costs besides its scenes, the margin included."""
        return self.margin * self.intercept

    def predict(self, sizes: np.ndarray) -> np.ndarray:
        """Bytes of batches whose summed sizes are the rows of ``sizes [B, len(SIZES)]`` (or one ``[len(SIZES)]``)."""
        return self.batch_bytes + np.asarray(sizes, dtype=np.float64) @ self.weights()

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "spec": asdict(self.spec),
            "coefficients": self.coefficients,
            "intercept": self.intercept,
            "margin": self.margin,
            "identity": self.identity,
            "errors": self.errors,
            "fit_seconds": self.fit_seconds,
        }

    @classmethod
    def from_dict(cls, content: Mapping[str, Any], where: str = "memory model") -> MemoryModel:
        if content.get("format") != MODEL_FORMAT:
            raise MemoryModelError(f"{where} is not a gamdtp memory model (expected format {MODEL_FORMAT!r})")
        unknown = set(content["coefficients"]) - set(SIZES)
        if unknown:
            raise MemoryModelError(
                f"{where} has coefficients of unknown sizes {sorted(unknown)} (known: {list(SIZES)})"
            )
        return cls(
            spec=SizeSpec(**content["spec"]),
            coefficients={name: float(value) for name, value in content["coefficients"].items()},
            intercept=float(content["intercept"]),
            margin=float(content.get("margin", 1.0)),
            identity=dict(content.get("identity", {})),
            errors={name: list(values) for name, values in content.get("errors", {}).items()},
            fit_seconds=float(content.get("fit_seconds", 0.0)),
        )

    def save(self, path: str | Path) -> None:
        text = json.dumps(self.to_dict(), indent=1, sort_keys=True, default=str)
        with atomic_path(path, "the memory model") as temporary:
            temporary.write_text(text)

    @classmethod
    def load(cls, path: str | Path) -> MemoryModel:
        """The model stored in ``path``; errors name the file."""
        try:
            content = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(
                f"data.memory_model {path}: no such file (write one with benchmarks/fit_memory_model.py, or leave "
                "data.memory_model unset to fit the model at the start of the run)"
            ) from None
        except (OSError, ValueError) as error:
            raise MemoryModelError(f"data.memory_model {path}: unreadable ({error})") from error
        return cls.from_dict(content, f"data.memory_model {path}")


def fit_memory_model(
    sizes: np.ndarray, measured: np.ndarray, spec: SizeSpec, identity: Mapping[str, Any] | None = None
) -> MemoryModel:
    """The :class:`MemoryModel` of measurements ``measured [R]`` bytes of batches of summed ``sizes [R, len(SIZES)]``
    (rows of single scenes and of batches; ``scenes`` is each row's scene count): non-negative least squares on
    the relative errors, the margin the largest measured / predicted ratio (so no fitted row is under-predicted)."""
    from scipy.optimize import nnls

    sizes, measured = np.asarray(sizes, dtype=np.float64), np.asarray(measured, dtype=np.float64)
    design = np.concatenate([np.ones((len(sizes), 1)), sizes], axis=1)  # [R, 1 + len(SIZES)]
    scale = np.maximum(design.max(axis=0), 1.0)  # columns of similar magnitude for the solver
    solution, _ = nnls(design / scale / measured[:, None], np.ones(len(sizes)), maxiter=50 * design.shape[1])
    solution = solution / scale
    predicted = design @ solution
    margin = float(max(1.0, np.max(measured / np.maximum(predicted, 1.0))))
    return MemoryModel(
        spec=spec,
        coefficients={name: float(value) for name, value in zip(SIZES, solution[1:])},
        intercept=float(solution[0]),
        margin=margin,
        identity=dict(identity or {}),
        errors={"fit": [float(p / m - 1.0) for p, m in zip(predicted, measured)]},
    )


def sizes_file(folder: str | Path, spec: SizeSpec) -> Path:
    """Where the sizes of a split cache's scenes under ``spec`` are kept (beside its scenario files)."""
    return Path(folder) / f"memory_sizes-{spec.key()}.npz"


def keys_digest(keys: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()[:20]


def read_sizes(path: Path, fingerprint: str, keys: Sequence[str]) -> np.ndarray | None:
    """The cached ``[len(keys), len(SIZES)]`` sizes in ``path``, ``None`` when absent or of another cache build."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            header = json.loads(str(stored["header"]))
            sizes = stored["sizes"]
    except (OSError, ValueError, KeyError):
        return None
    expected = {"format": SIZES_FORMAT, "fingerprint": fingerprint, "keys": keys_digest(keys), "sizes": list(SIZES)}
    return sizes if header == expected and sizes.shape == (len(keys), len(SIZES)) else None


def write_sizes(path: Path, fingerprint: str, keys: Sequence[str], sizes: np.ndarray) -> None:
    header = {"format": SIZES_FORMAT, "fingerprint": fingerprint, "keys": keys_digest(keys), "sizes": list(SIZES)}
    with atomic_path(path, "the scenes' memory sizes", suffix=".npz") as temporary:
        np.savez(temporary, header=np.array(json.dumps(header, sort_keys=True)), sizes=sizes)


class _SceneSizes(torch.utils.data.Dataset):
    """:func:`scene_sizes` of the untransformed graphs ``dataset.get(i)``."""

    def __init__(self, dataset: Any, spec: SizeSpec) -> None:
        self.dataset, self.spec = dataset, spec

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> np.ndarray:
        return scene_sizes(self.dataset.get(index), self.spec)


def _rows(rows: np.ndarray) -> np.ndarray:
    return rows


def compute_sizes(dataset: Any, spec: SizeSpec, num_workers: int = 0) -> np.ndarray:
    """``[len(dataset), len(SIZES)]``: :func:`scene_sizes` of every graph ``dataset.get(i)`` (untransformed), read
    in ``num_workers`` loader processes."""
    loader = torch.utils.data.DataLoader(
        _SceneSizes(dataset, spec), batch_size=None, num_workers=num_workers, collate_fn=_rows
    )
    rows = list(loader)
    return np.stack(rows) if rows else np.zeros((0, len(SIZES)))


def measurement_plan(
    sizes: np.ndarray, generator: np.random.Generator, quantiles: int = 9, batches: int = 4, held_out: int = 4
) -> tuple[list[list[int]], list[list[int]]]:
    """Which scenes a fit measures, as batches of scene indices: ``(fit, held_out)``.

    ``fit``: the scenes at ``quantiles`` evenly spaced quantiles of a combined size (each size over its mean,
    summed; the largest scene included), the largest scene by each size alone, and ``batches`` random batches of
    2-3 scenes (which set the per-batch bytes apart from the per-scene ones); ``held_out``: up to ``held_out``
    other random scenes and one random batch of 2, for the error the fit does not see."""
    count = len(sizes)
    score = (sizes / np.maximum(sizes.mean(axis=0), 1e-9)).sum(axis=1)
    order = np.argsort(score, kind="stable")
    chosen = {int(order[round(q * (count - 1))]) for q in np.linspace(0.0, 1.0, quantiles)}
    chosen |= {int(np.argmax(sizes[:, j])) for j in range(1, sizes.shape[1])}
    fit = [[i] for i in sorted(chosen)]
    for _ in range(batches if count > 1 else 0):
        fit.append(sorted(generator.choice(count, size=min(count, int(generator.integers(2, 4))), replace=False)))
    rest = np.array([i for i in range(count) if i not in chosen])
    test = [[int(i)] for i in generator.permutation(rest)[:held_out]]
    if count > 1:
        test.append(sorted(int(i) for i in generator.choice(count, size=2, replace=False)))
    return [[int(i) for i in batch] for batch in fit], test


def fit_from_measurements(
    sizes: np.ndarray,
    measure: Callable[[list[int]], int],
    spec: SizeSpec,
    identity: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> MemoryModel:
    """The :class:`MemoryModel` of the scenes ``sizes [S, len(SIZES)]``, ``measure(batch)`` giving the kept bytes of
    a training step on the batch of those scene indices (the scenes of :func:`measurement_plan`). The relative
    errors on the held-out measurements (of the model fit without them) go to ``errors["held_out"]``; the margin
    then grows to cover them too, so the model is an upper envelope of every measured step."""
    fit, test = measurement_plan(sizes, np.random.default_rng(seed))
    rows = np.stack([sizes[batch].sum(axis=0) for batch in fit])
    model = fit_memory_model(rows, np.array([measure(batch) for batch in fit], dtype=np.float64), spec, identity)
    if test:
        measured = np.array([measure(batch) for batch in test], dtype=np.float64)
        predicted = model.predict(np.stack([sizes[batch].sum(axis=0) for batch in test]))
        model.errors["held_out"] = [float(p / m - 1.0) for p, m in zip(predicted, measured)]
        model.margin *= float(max(1.0, np.max(measured / np.maximum(predicted, 1.0))))  # covers them too
    return model
