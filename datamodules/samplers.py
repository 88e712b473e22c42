"""Samplers of the evaluation loaders under DDP (the training loader's own is in :mod:`datamodules.loader`).

:class:`UnrepeatedDistributedSampler`: PyTorch's ``DistributedSampler`` (which Lightning puts on
every loader under DDP) pads the dataset with repeated samples until every rank has the same
number, so an evaluation over ``N`` scenes on ``R`` ranks scores ``ceil(N / R) * R`` scenes and a
summed metric counts the repeated ones twice. This sampler gives rank ``r`` the indices
``r, r + R, r + 2R, ...`` and no padding (ranks may differ by one sample); torchmetrics' reduction
over ranks then covers every scene exactly once. Use it for validation / test / predict loaders,
never for training (unequal batch counts would stall the gradient all-reduce).

:class:`Mixture`: the training parts of ``data.parts`` drawn in set proportions (``data.part_weights``).
An epoch is ``epoch_samples`` samples (``data.epoch_samples``; default: the total size of the parts);
part ``i`` of ``n_i`` samples with share ``w_i / sum(w)`` gives ``c_i`` of them, the shares of
``epoch_samples`` rounded by largest remainder (ties to the earlier part), so the ``c_i`` sum to
``epoch_samples`` exactly and are the same every epoch. A part with ``c_i <= n_i`` gives ``c_i`` distinct
samples drawn afresh each epoch (without replacement); a part smaller than its share repeats: each of its
samples ``c_i // n_i`` times plus ``c_i % n_i`` of them drawn without replacement once more, so every sample
appears ``floor`` or ``ceil(c_i / n_i)`` times. The epoch's samples are then shuffled together. Everything
is drawn from one generator at the start of the epoch, so an epoch is a function of that generator's
state:

* one device, :class:`MixtureDataLoader`: the :class:`~datamodules.loader.ResumableDataLoader` whose
  state (generator at the pass start, batches delivered) resumes the epoch mid-way exactly, with the
  per-sample augmentation seeds of the unweighted loader;
* DDP, :class:`DistributedMixtureSampler`: the epoch drawn from ``seed + epoch`` (as PyTorch's
  ``DistributedSampler``, which it subclasses so Lightning keeps it), the same on every rank, padded
  by wrapping to a multiple of the world size and dealt out ``rank, rank + R, ...``: every rank gets
  ``ceil(epoch_samples / R)`` samples, hence the same number of batches.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import DistributedSampler

from datamodules.loader import ResumableDataLoader, _ResumableBatchSampler, sample_seed

BALANCED = "balanced"


class UnrepeatedDistributedSampler(DistributedSampler):
    """A ``DistributedSampler`` without padding: every index on exactly one rank."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003 - DistributedSampler's signature
        super().__init__(*args, **kwargs)
        self.num_samples = len(range(self.rank, len(self.dataset), self.num_replicas))
        self.total_size = len(self.dataset)

    def __iter__(self) -> Iterator[int]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed + self.epoch)
            indices = torch.randperm(len(self.dataset), generator=generator).tolist()
        else:
            indices = list(range(len(self.dataset)))
        return iter(indices[self.rank : self.total_size : self.num_replicas])

    def __len__(self) -> int:
        return self.num_samples


def mixture_counts(weights: Sequence[float], epoch_samples: int) -> list[int]:
    """Samples per part in an epoch of ``epoch_samples``: the shares ``w_i / sum(w)`` of it rounded by
    largest remainder (ties to the earlier part); they sum to ``epoch_samples``."""
    total = float(sum(weights))
    exact = [epoch_samples * w / total for w in weights]
    counts = [math.floor(x) for x in exact]
    by_remainder = sorted(range(len(weights)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in by_remainder[: epoch_samples - sum(counts)]:
        counts[i] += 1
    return counts


def check_part_weights(
    names: Sequence[str], weights: dict[str, float] | str | None, epoch_samples: int | None
) -> list[float] | None:
    """The weights of the training parts ``names`` under ``data.part_weights`` (``None``: by their sizes),
    after checking them and ``data.epoch_samples``; errors name the setting and the fix."""
    if epoch_samples is not None and (isinstance(epoch_samples, bool) or epoch_samples < 1):
        raise ValueError(f"data.epoch_samples must be a positive number of samples, got {epoch_samples!r}")
    if weights is None:
        return None
    if weights == BALANCED:
        return [1.0] * len(names)
    if not isinstance(weights, dict):
        raise ValueError(f"data.part_weights must be a {{part: weight}} mapping or {BALANCED!r}, got {weights!r}")
    missing, unknown = set(names) - set(weights), set(weights) - set(names)
    if missing or unknown:
        raise ValueError(
            f"data.part_weights {weights} must give a weight to each training part of data.parts.train, "
            f"{list(names)}: missing {sorted(missing)}, unknown {sorted(unknown)}"
        )
    values = [float(weights[name]) for name in names]
    bad = [name for name, w in zip(names, values) if not math.isfinite(w) or w < 0]
    if bad or not any(values):
        raise ValueError(
            f"data.part_weights {weights}: weights must be finite and >= 0 with at least one > 0 "
            f"(bad: {bad or list(names)})"
        )
    return values


@dataclass(frozen=True)
class Mixture:
    """How one training epoch draws from the parts (see the module docstring).

    ``names``, ``sizes``, ``weights`` and ``counts`` have one entry per part, in the order of the parts'
    concatenation (part ``i``'s samples are the indices ``sum(sizes[:i]) ... sum(sizes[:i + 1]) - 1``).
    """

    names: tuple[str, ...]
    sizes: tuple[int, ...]
    weights: tuple[float, ...]
    counts: tuple[int, ...]

    @classmethod
    def build(
        cls,
        names: Sequence[str],
        sizes: Sequence[int],
        weights: dict[str, float] | str | None,
        epoch_samples: int | None,
    ) -> Mixture:
        """The mixture of parts ``names`` of ``sizes`` under ``data.part_weights`` (a ``{part: weight}``
        mapping, ``"balanced"``: equal shares, ``None``: shares proportional to the sizes) and
        ``data.epoch_samples`` (``None``: the total size); errors name the setting and the fix."""
        given = check_part_weights(names, weights, epoch_samples)
        values = [float(size) for size in sizes] if given is None else given
        empty = [name for name, size, w in zip(names, sizes, values) if size == 0 and w > 0]
        if empty:
            raise ValueError(f"training parts {empty} have no samples but a weight > 0 in data.part_weights")
        if not any(values):
            raise ValueError(f"the training parts {list(names)} have no samples")
        counts = mixture_counts(values, sum(sizes) if epoch_samples is None else epoch_samples)
        return cls(tuple(names), tuple(int(s) for s in sizes), tuple(values), tuple(counts))

    @property
    def epoch_samples(self) -> int:
        return sum(self.counts)

    def draw(self, generator: torch.Generator | None) -> Tensor:
        """``[epoch_samples]`` int64 indices into the concatenated parts: one epoch (see the module
        docstring), shuffled from ``generator``; ``None``: in order, part after part, each part's samples
        ``0, 1, ...`` cycled to its count."""
        pieces, offset = [], 0
        for size, count in zip(self.sizes, self.counts):
            if count:
                if generator is None:
                    piece = torch.arange(count) % size
                else:
                    repeats, rest = divmod(count, size)
                    piece = torch.cat(
                        [torch.arange(size).repeat(repeats), torch.randperm(size, generator=generator)[:rest]]
                    )
                pieces.append(piece + offset)
            offset += size
        order = torch.cat(pieces)
        return order if generator is None else order[torch.randperm(order.numel(), generator=generator)]

    def summary(self) -> dict[str, int]:
        """Samples drawn from each part per epoch, ``{part: count}``."""
        return dict(zip(self.names, self.counts))

    def describe(self, batches: int, ranks: int = 1) -> str:
        """One line: the epoch's length, its ``batches`` (on each of ``ranks``), each part's count, size,
        weight and repetition."""
        parts = []
        for name, size, weight, count in zip(self.names, self.sizes, self.weights, self.counts):
            low, high = count // max(size, 1), -(-count // max(size, 1))
            times = f"{low}" if low == high else f"{low}-{high}"
            how = "without replacement" if count <= size else f"each sample {times} times"
            parts.append(f"{name} {count} of {size} (weight {weight:g}, {how})")
        where = f"{batches} batches" if ranks == 1 else f"{batches} batches on each of {ranks} ranks"
        return f"training mixture, {self.epoch_samples} samples in {where} per epoch: " + "; ".join(parts)


class _MixtureBatchSampler(_ResumableBatchSampler):
    """The resumable batch sampler over one :class:`Mixture` epoch instead of a permutation."""

    def __init__(self, mixture: Mixture, batch_size: int, shuffle: bool, seed: int) -> None:
        super().__init__(mixture.epoch_samples, batch_size, shuffle, seed)
        self.mixture = mixture

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        self.pass_state = self.generator.get_state()
        order = self.mixture.draw(self.generator if self.shuffle else None)
        pass_seed = int(torch.randint(0, 2**62, (), generator=self.generator))
        skip, self.skip = self.skip, 0
        for number, batch in enumerate(order.split(self.batch_size)[skip:], start=skip):
            start = number * self.batch_size
            yield [(index, sample_seed(pass_seed, start + j)) for j, index in enumerate(batch.tolist())]


class MixtureDataLoader(ResumableDataLoader):
    """The one-device training loader over weighted parts: a :class:`ResumableDataLoader` (same seed
    draw, state, per-sample augmentation seeds) whose passes are :class:`Mixture` epochs.

    ``dataset``: the parts concatenated in the mixture's order (a ``ConcatDataset``).
    """

    def __init__(self, dataset: Any, mixture: Mixture, batch_size: int, shuffle: bool, **kwargs: Any) -> None:
        if len(dataset) != sum(mixture.sizes):
            raise ValueError(f"the dataset has {len(dataset)} samples, the mixture's parts {sum(mixture.sizes)}")
        self.mixture = mixture
        super().__init__(dataset, batch_size, shuffle, **kwargs)

    def _batch_sampler(self, dataset: Any, batch_size: int, shuffle: bool, seed: int) -> _MixtureBatchSampler:
        return _MixtureBatchSampler(self.mixture, batch_size, shuffle, seed)


class DistributedMixtureSampler(DistributedSampler):
    """One rank's share of a :class:`Mixture` epoch under DDP: ``ceil(epoch_samples / num_replicas)``
    indices on every rank (the epoch drawn from ``seed + epoch``, padded by wrapping)."""

    def __init__(
        self, dataset: Any, mixture: Mixture, num_replicas: int, rank: int, shuffle: bool = True, seed: int = 0
    ) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed)
        self.mixture = mixture
        self.num_samples = -(-mixture.epoch_samples // num_replicas)
        self.total_size = self.num_samples * num_replicas

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed + self.epoch) if self.shuffle else None
        indices = self.mixture.draw(generator)
        indices = indices.repeat(-(-self.total_size // indices.numel()))[: self.total_size]
        return iter(indices[self.rank : self.total_size : self.num_replicas].tolist())

    def __len__(self) -> int:
        return self.num_samples
