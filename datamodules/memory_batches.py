"""Training batches bounded by a memory budget (``data.max_batch_memory``) and caps on agents and lanes.

Every training scene has a cost: the bytes its training step keeps for the backward, predicted by a
:class:`~datamodules.memory_sizes.MemoryModel` from its sizes, and its agents and lanes. A batch's cost is the
sum of its scenes' plus the model's per-batch bytes; a batch never costs more than ``data.max_batch_memory``,
holds no more than ``data.max_batch_agents`` agents and ``data.max_batch_lanes`` lanes. A scene over a limit on
its own is either an error before training starts (``data.over_budget: error``, naming the scene, its cost and
the limit) or left out of training, counted and logged (``skip``).

**One epoch** (:meth:`BatchPlan.epoch`) is a partition of the scenes into exactly :attr:`BatchPlan.count`
batches, every scene in exactly one:

1. the scenes in the epoch's random order are packed *next-fit* (a batch takes the next scene while it fits,
   else a new batch starts), so a batch is a run of the shuffled order;
2. should that give more than ``count`` batches, up to :data:`RETRIES` other orders are tried, then the scenes
   are packed next-fit in decreasing cost (ties in the epoch's order) and the batches shuffled;
3. batches are split in two (the one with the most scenes first) until there are ``count``; a part of a batch
   costs no more than the batch (the model's coefficients are non-negative), so splitting keeps every limit.

``count`` is fixed when the plan is made, from the costs alone: the larger of the decreasing packing's batch
count (so step 2 always ends at or under it) and 1.02 times the most batches of :data:`TRIALS` random orders
(so step 1 almost always does), at most the number of scenes, and rounded up to a multiple of the world size.
The number of batches per epoch, hence Lightning's epoch length and step schedule, is the same every epoch.

**DDP**: every rank plans the same epoch (same costs, same generator state) and takes batches
``rank, rank + R, ...``: every rank gets ``count / R`` batches, every scene is used once on one rank, and no
scene is repeated to even the ranks out. (Only when there are fewer scenes than ``R`` times the batches the
limits need are the scenes that fit nowhere left out of that epoch, with a warning.)

**Resume**: :class:`MemoryBatchLoader` is the :class:`~datamodules.loader.ResumableDataLoader` (its state is
the generator at the start of the pass and the batches delivered; its per-sample augmentation seeds), so a
resumed run draws exactly the batches of the uninterrupted one, provided the plan is the same (same scenes,
model and limits: the state carries a digest of the plan, and a different plan at resume is a warning).
"""

from __future__ import annotations

import hashlib
import heapq
import logging
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DistributedSampler

from datamodules.loader import ResumableDataLoader, _ResumableBatchSampler, sample_seed

log = logging.getLogger(__name__)

TRIALS = 4
"""Random orders packed when a plan is made, to size :attr:`BatchPlan.count`."""
SLACK = 1.02
"""``count`` is at least this times the most batches of the :data:`TRIALS` orders."""
RETRIES = 8
"""Further random orders an epoch tries before it packs by decreasing cost."""
OVER_BUDGET = ("error", "skip")
_UNITS = {"": 1, "k": 10**3, "m": 10**6, "g": 10**9, "t": 10**12, "ki": 2**10, "mi": 2**20, "gi": 2**30, "ti": 2**40}
_MEMORY = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([kmgt]i?)?b?\s*$", re.IGNORECASE)


def parse_memory(value: int | float | str | None, key: str = "data.max_batch_memory") -> int | None:
    """Bytes from a number of bytes or a string with a unit (``"20GiB"``, ``"16 GB"``, ``"512MiB"``)."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise ValueError(f"{key} must be bytes or a size such as '20GiB', got {value!r}")
    if isinstance(value, str):
        match = _MEMORY.match(value)
        if match is None:
            raise ValueError(f"{key} must be bytes or a size such as '20GiB' or '16GB', got {value!r}")
        value = float(match.group(1)) * _UNITS[(match.group(2) or "").lower()]
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{key} must be a positive size, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Limits:
    """What one batch may hold: predicted bytes, agents, lanes (``None``: no limit)."""

    memory: int | None = None
    agents: int | None = None
    lanes: int | None = None

    def __post_init__(self) -> None:
        for name in ("agents", "lanes"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or value < 1):
                raise ValueError(f"data.max_batch_{name} must be a positive count, got {value!r}")

    @property
    def active(self) -> bool:
        return any(value is not None for value in (self.memory, self.agents, self.lanes))


def check_memory_options(
    limits: Limits, over_budget: str, memory_model: str | None, part_weights: Any, epoch_samples: int | None
) -> None:
    """Refuse memory options that cannot take effect (one line naming the key and the fix)."""
    if over_budget not in OVER_BUDGET:
        raise ValueError(f"data.over_budget must be one of {OVER_BUDGET}, got {over_budget!r}")
    if memory_model is not None and limits.memory is None:
        raise ValueError(
            f"data.memory_model {memory_model} is read only with data.max_batch_memory: set both or neither"
        )
    if limits.active and (part_weights is not None or epoch_samples is not None):
        raise ValueError(
            "data.max_batch_memory / max_batch_agents / max_batch_lanes batch every training scene once per epoch and "
            "do not combine with data.part_weights or data.epoch_samples: unset one of the two"
        )


class OverBudgetError(ValueError):
    """A training scene exceeds a batch limit on its own (``data.over_budget: error``)."""


@dataclass(frozen=True)
class SceneCosts:
    """Per scene of the training set: predicted bytes (``memory [S]``, without the per-batch bytes), agents and
    lanes (``[S]``), and the per-batch bytes; ``names`` name the scenes in messages."""

    memory: np.ndarray
    agents: np.ndarray
    lanes: np.ndarray
    batch_bytes: float = 0.0
    names: Sequence[str] | None = None

    def name(self, index: int) -> str:
        return f"scene {index}" if self.names is None else f"scene {index} ({self.names[index]})"


class BatchPlan:
    """The scenes of training and how every epoch batches them (see the module docstring).

    Args:
        costs: the :class:`SceneCosts` of every scene of the dataset.
        limits: the batch :class:`Limits`.
        over_budget: ``"error"``: a scene over a limit alone raises :class:`OverBudgetError`; ``"skip"``: it is
            left out (:attr:`skipped`).
        world_size: ranks that share each epoch (``count`` is a multiple of it).
        shuffle: random orders per epoch (``False``: the dataset's order, packed next-fit).
    """

    def __init__(
        self, costs: SceneCosts, limits: Limits, over_budget: str = "error", world_size: int = 1, shuffle: bool = True
    ) -> None:
        if over_budget not in OVER_BUDGET:
            raise ValueError(f"data.over_budget must be one of {OVER_BUDGET}, got {over_budget!r}")
        self.costs, self.limits, self.world_size, self.shuffle = costs, limits, world_size, shuffle
        columns, capacity = [], []
        for values, limit, extra in (
            (costs.memory, limits.memory, costs.batch_bytes),
            (costs.agents, limits.agents, 0.0),
            (costs.lanes, limits.lanes, 0.0),
        ):
            if limit is not None:
                columns.append(np.asarray(values, dtype=np.float64))
                capacity.append(float(limit) - extra)
        loads = np.stack(columns, axis=1) if columns else np.zeros((len(costs.memory), 0))  # [S, D]
        over = (loads > np.array(capacity)).any(axis=1) if columns else np.zeros(len(loads), dtype=bool)
        self.skipped = np.flatnonzero(over)
        if len(self.skipped) and over_budget == "error":
            raise OverBudgetError(self._over_message())
        self.scenes = np.flatnonzero(~over)  # [S'] dataset indices
        if not len(self.scenes):
            raise OverBudgetError(f"every training scene is over the batch limits; {self._over_message()}")
        if len(self.scenes) < world_size:
            raise OverBudgetError(
                f"{len(self.scenes)} training scenes within the batch limits cannot give each of the {world_size} "
                "ranks a batch: train on fewer devices or on more scenes"
            )
        self.loads = [tuple(row) for row in loads[self.scenes].tolist()]  # per kept scene
        self.capacity = tuple(capacity)
        self.count = self._count()

    def _over_message(self) -> str:
        costs, limits = self.costs, self.limits
        worst = int(self.skipped[np.argmax(costs.memory[self.skipped])])
        parts = []
        if limits.memory is not None:
            parts.append(
                f"{costs.memory[worst] + costs.batch_bytes:.4g} bytes predicted against data.max_batch_memory "
                f"{limits.memory:.4g}"
            )
        if limits.agents is not None:
            parts.append(f"{int(costs.agents[worst])} agents (data.max_batch_agents {limits.agents})")
        if limits.lanes is not None:
            parts.append(f"{int(costs.lanes[worst])} lanes (data.max_batch_lanes {limits.lanes})")
        return (
            f"{len(self.skipped)} of {len(costs.memory)} training scenes exceed the batch limits on their own, e.g. "
            f"{costs.name(worst)}: {', '.join(parts)}; raise the limits, or set data.over_budget: skip to leave such "
            "scenes out (counted and logged)"
        )

    def _fits(self, load: list[float], scene: tuple[float, ...]) -> bool:
        return all(a + b <= c for a, b, c in zip(load, scene, self.capacity))

    def next_fit(self, order: Sequence[int]) -> list[list[int]]:
        """Batches of positions into :attr:`scenes`, packed next-fit in ``order``."""
        batches: list[list[int]] = []
        load: list[float] = []
        for position in order:
            scene = self.loads[position]
            if not batches or not self._fits(load, scene):
                batches.append([])
                load = [0.0] * len(self.capacity)
            batches[-1].append(position)
            load = [a + b for a, b in zip(load, scene)]
        return batches

    def decreasing(self, order: Sequence[int]) -> list[list[int]]:
        """Next-fit in decreasing load (the first limit, then the others; ties in ``order``)."""
        return self.next_fit(sorted(order, key=lambda position: tuple(-x for x in self.loads[position])))

    def _count(self) -> int:
        """Batches per epoch (see the module docstring)."""
        scenes = len(self.scenes)
        if self.shuffle:
            generator = torch.Generator().manual_seed(0)  # the count depends on the costs alone
            trials = [torch.randperm(scenes, generator=generator).tolist() for _ in range(TRIALS)]
        else:
            trials = [list(range(scenes))]
        most = max(len(self.next_fit(order)) for order in trials)
        count = min(max(len(self.decreasing(range(scenes))), math.ceil(SLACK * most)), scenes)
        r = self.world_size
        count = -(-count // r) * r
        return count if count <= scenes else max(r, scenes // r * r)

    def epoch(self, generator: torch.Generator | None) -> tuple[list[list[int]], list[int]]:
        """One epoch: exactly :attr:`count` batches of dataset indices, drawn from ``generator`` (``None``: in
        order), and the dataset indices left out of it (empty but where the scenes are too few for the ranks)."""
        scenes = len(self.scenes)

        def order() -> list[int]:
            return list(range(scenes)) if generator is None else torch.randperm(scenes, generator=generator).tolist()

        first = order()
        batches = self.next_fit(first)
        for _ in range(RETRIES if generator is not None else 0):
            if len(batches) <= self.count:
                break
            batches = self.next_fit(order())
        if len(batches) > self.count:
            batches = self.decreasing(first)
            if generator is not None:
                batches = [batches[i] for i in torch.randperm(len(batches), generator=generator).tolist()]
        left_out = [p for batch in batches[self.count :] for p in batch]
        batches = _split_to(batches[: self.count], self.count)
        return [self.scenes[batch].tolist() for batch in batches], self.scenes[left_out].tolist()

    def digest(self) -> str:
        """A hash of what decides the epochs (scenes, loads, limits, world size, shuffling)."""
        content = repr((self.scenes.tolist(), self.loads, self.capacity, self.world_size, self.shuffle, self.count))
        return hashlib.sha256(content.encode()).hexdigest()[:20]

    def describe(self) -> str:
        """One line: scenes, batches per epoch (per rank), the limits and the scenes left out."""
        limits = self.limits
        parts = [
            f"{name} {value}"
            for name, value in (
                ("max_batch_memory", None if limits.memory is None else f"{limits.memory / 2**30:.3g} GiB"),
                ("max_batch_agents", limits.agents),
                ("max_batch_lanes", limits.lanes),
            )
            if value is not None
        ]
        where = (
            f"{self.count} batches"
            if self.world_size == 1
            else f"{self.count // self.world_size} batches on each of {self.world_size} ranks"
        )
        skipped = (
            f"; {len(self.skipped)} scenes over the limits left out (data.over_budget: skip)"
            if len(self.skipped)
            else ""
        )
        return f"memory-bounded batches ({', '.join(parts)}): {len(self.scenes)} scenes in {where} per epoch{skipped}"


def _split_to(batches: list[list[int]], count: int) -> list[list[int]]:
    """``batches`` with the one holding the most scenes (the earliest of equals) split in two halves, the halves in
    its place, until there are ``count`` (at most the number of scenes)."""
    count = min(count, sum(len(batch) for batch in batches))
    heap = [(-len(batch), (i,), batch) for i, batch in enumerate(batches)]  # (-size, place in the order, scenes)
    heapq.heapify(heap)
    while len(heap) < count:
        _, place, batch = heapq.heappop(heap)
        half = -(-len(batch) // 2)
        heapq.heappush(heap, (-half, (*place, 0), batch[:half]))
        heapq.heappush(heap, (half - len(batch), (*place, 1), batch[half:]))
    return [batch for _, _, batch in sorted(heap, key=lambda entry: entry[1])]


class MemoryBatchSampler(_ResumableBatchSampler):
    """One rank's batches of ``(index, seed)`` of every epoch of a :class:`BatchPlan`, resumable mid-epoch.

    A sample's augmentation seed is :func:`~datamodules.loader.sample_seed` of the pass seed and its position in
    the epoch's batches laid end to end (all ranks), so it is the same whichever rank draws it.
    """

    def __init__(self, plan: BatchPlan, shuffle: bool, seed: int, world_size: int = 1, rank: int = 0) -> None:
        if plan.world_size != world_size or not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} of {world_size} for a plan of {plan.world_size} ranks")
        super().__init__(len(plan.scenes), 1, shuffle, seed)
        self.plan, self.world_size, self.plan_rank = plan, world_size, rank
        self.left_out: list[int] = []  # the scenes the current epoch left out (see BatchPlan.epoch)

    def __len__(self) -> int:
        return self.plan.count // self.world_size

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        self.pass_state = self.generator.get_state()
        batches, self.left_out = self.plan.epoch(self.generator if self.shuffle else None)
        if self.left_out:
            log.warning(
                "this epoch leaves out %d of %d training scenes: too few scenes to give each of the %d ranks %d "
                "batches within the limits",
                len(self.left_out),
                len(self.plan.scenes),
                self.world_size,
                len(self),
            )
        pass_seed = int(torch.randint(0, 2**62, (), generator=self.generator))
        starts = np.cumsum([0] + [len(batch) for batch in batches]).tolist()
        skip, self.skip = self.skip, 0
        for number in range(self.plan_rank + skip * self.world_size, len(batches), self.world_size):
            yield [(index, sample_seed(pass_seed, starts[number] + j)) for j, index in enumerate(batches[number])]


class _RankScenes(DistributedSampler):
    """What Lightning sees as a :class:`MemoryBatchLoader`'s ``sampler`` under DDP: a ``DistributedSampler``, so it
    injects none of its own (the batch sampler already gives each rank its share); iterates the plan's scenes."""

    def __init__(self, plan: BatchPlan, world_size: int, rank: int) -> None:
        super().__init__(range(len(plan.scenes)), num_replicas=world_size, rank=rank, shuffle=False)
        self.plan = plan

    def __iter__(self) -> Iterator[int]:
        return iter(self.plan.scenes.tolist())

    def __len__(self) -> int:
        return len(self.plan.scenes)


class MemoryBatchLoader(ResumableDataLoader):
    """The training loader of a :class:`BatchPlan`: one rank's batches (``world_size`` / ``rank``), resumable.

    ``seed``: the shuffling generator's seed, the same on every rank (default: drawn from the global generator,
    as :class:`~datamodules.loader.ResumableDataLoader` does).
    """

    def __init__(
        self,
        dataset: Any,
        plan: BatchPlan,
        shuffle: bool,
        world_size: int = 1,
        rank: int = 0,
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        if len(dataset) != len(plan.costs.memory):
            raise ValueError(f"the dataset has {len(dataset)} scenes, the plan's costs {len(plan.costs.memory)}")
        self.plan, self._plan_rank, self._seed = plan, (world_size, rank), seed
        self._rank_scenes = _RankScenes(plan, world_size, rank) if world_size > 1 else None
        super().__init__(dataset, 1, shuffle, **kwargs)  # one process's loader: the plan shares out the ranks

    def _batch_sampler(self, dataset: Any, batch_size: int, shuffle: bool, seed: int) -> MemoryBatchSampler:
        seed = seed if self._seed is None else self._seed
        return MemoryBatchSampler(self.plan, shuffle, seed, *self._plan_rank)

    @property
    def sampler(self) -> Any:  # noqa: ANN401 - DataLoader's attribute
        rank_scenes = self.__dict__.get("_rank_scenes")
        return rank_scenes if rank_scenes is not None else self.__dict__["_index_sampler_of_loader"]

    @sampler.setter
    def sampler(self, value: Any) -> None:  # noqa: ANN401 - set by DataLoader.__init__
        self.__dict__["_index_sampler_of_loader"] = value

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "plan": self.plan.digest()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("plan", self.plan.digest()) != self.plan.digest():
            log.warning(
                "the memory-bounded batches differ from the checkpoint's (other scenes, memory model, limits or "
                "world size): the resumed run does not draw the interrupted run's batches"
            )
        super().load_state_dict(state)
