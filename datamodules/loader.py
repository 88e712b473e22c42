"""The training loader: resumable mid-epoch, with augmentation seeded per sample.

:class:`ResumableDataLoader` is what :class:`~datamodules.datamodule.GAMDTPDataModule` trains with
on one device. Two things make a resumed run draw exactly the batches and augmentations of the
uninterrupted one:

* **Order and position.** A :class:`_ResumableBatchSampler` shuffles from its own generator; the
  loader's ``state_dict`` (which Lightning stores in the checkpoint) holds that generator at the start
  of the current pass and the number of batches delivered in it.
* **Augmentation draws.** Every pass draws a pass seed from the same generator, and sample ``i`` of
  the pass is transformed under the seed :func:`sample_seed` ``(pass seed, i)``: Python's ``random``,
  NumPy's and torch's global generators are seeded with it for that one ``dataset[index]`` call and put
  back afterwards (:class:`SeededSamples`). A sample's flips and occlusions therefore depend on
  ``(seed, epoch, position)`` alone: not on which worker process loads it, on ``num_workers``, or on
  what ran before, and the global generators of the training process (dropout) are not touched.

The loader also passes its own generator to the ``DataLoader``, so starting a pass (which draws the
workers' base seed) does not advance the global torch generator either.

Under DDP (``num_replicas > 1``) every rank draws the same pass from the same generator (the ranks are
seeded alike, as by ``seed_everything``) and takes its share: the order padded by wrapping to a multiple
of ``num_replicas`` and dealt out ``rank, rank + R, ...``, so every rank trains the same number of batches.
A sample's seed comes from its position in the whole pass, and the state (the same on every rank) resumes
each rank's share mid-epoch. The loader then hands its samples to the ``DataLoader`` through a
``DistributedSampler`` (:class:`_DistributedSamples`), which Lightning keeps instead of putting its own.
"""

from __future__ import annotations

import random
import signal
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler, Sampler
from torch_geometric.loader import DataLoader

_MASK64 = 2**64 - 1


def _splitmix64(value: int) -> int:
    """SplitMix64's output function: a bijection of 64-bit integers that mixes every input bit into every output bit."""
    value = (value + 0x9E3779B97F4A7C15) & _MASK64
    value = ((value ^ (value >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    value = ((value ^ (value >> 27)) * 0x94D049BB133111EB) & _MASK64
    return value ^ (value >> 31)


def sample_seed(pass_seed: int, position: int) -> int:
    """A 64-bit seed for sample ``position`` of a pass, well mixed from both numbers (two SplitMix64 rounds)."""
    return _splitmix64((_splitmix64(pass_seed & _MASK64) + position) & _MASK64)


class SeededSamples(Dataset):
    """``dataset[index]`` under a given seed: ``samples[(index, seed)]``.

    The global Python, NumPy and torch (CPU) generators are seeded with ``seed`` for the call and
    restored after it, so the transform's draws are a function of the seed alone.
    """

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        index, seed = key
        generator = torch.default_generator  # only the CPU generator (torch.manual_seed also seeds every device)
        states = generator.get_state(), random.getstate(), np.random.get_state()
        generator.manual_seed(seed)
        random.seed(seed)
        np.random.seed(seed % 2**32)
        try:
            return self.dataset[index]
        finally:
            generator.set_state(states[0])
            random.setstate(states[1])
            np.random.set_state(states[2])


class _ResumableBatchSampler(Sampler[list[tuple[int, int]]]):
    """Batches of ``(index, seed)`` of a (shuffled) order drawn from its own generator; a pass can start
    after ``skip`` batches. With ``num_replicas > 1``, rank ``rank``'s share of every pass (see the module
    docstring): ``ceil(size / num_replicas)`` samples, in ``len(self)`` batches on every rank."""

    def __init__(
        self, size: int, batch_size: int, shuffle: bool, seed: int, num_replicas: int = 1, rank: int = 0
    ) -> None:
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is not one of the {num_replicas} ranks")
        self.size, self.batch_size, self.shuffle = size, batch_size, shuffle
        self.num_replicas, self.rank = num_replicas, rank
        self.generator = torch.Generator().manual_seed(seed)
        self.pass_state = self.generator.get_state()
        self.skip = 0

    @property
    def share(self) -> int:
        """Samples of this rank per pass."""
        return -(-self.size // self.num_replicas)

    def __len__(self) -> int:
        return -(-self.share // self.batch_size)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        self.pass_state = self.generator.get_state()
        order = torch.randperm(self.size, generator=self.generator) if self.shuffle else torch.arange(self.size)
        pass_seed = int(torch.randint(0, 2**62, (), generator=self.generator))
        skip, self.skip = self.skip, 0
        total = self.share * self.num_replicas  # the pass padded by wrapping
        positions = torch.arange(self.rank, total, self.num_replicas)  # this rank's positions in the pass
        indices = order.repeat(-(-total // max(order.numel(), 1)))[positions]
        for start in range(skip * self.batch_size, self.share, self.batch_size):
            end = start + self.batch_size
            batch = zip(indices[start:end].tolist(), positions[start:end].tolist())
            yield [(index, sample_seed(pass_seed, position)) for index, position in batch]


class _DistributedSamples(DistributedSampler):
    """The samples of a rank's :class:`_ResumableBatchSampler` batches one by one: under DDP the loader regroups
    them with its ``batch_size`` into the same batches, and Lightning, seeing a ``DistributedSampler``, keeps it."""

    def __init__(self, batches: _ResumableBatchSampler, dataset: Any) -> None:
        super().__init__(dataset, num_replicas=batches.num_replicas, rank=batches.rank, shuffle=False)
        self.batches = batches

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for batch in self.batches:
            yield from batch

    def __len__(self) -> int:
        return self.batches.share


def _ignore_sigterm(worker_id: int) -> None:
    """Loader workers leave SIGTERM to the training process, which stops at the next batch boundary
    (a scheduler signals the whole process group; a worker dying of it would fail the running batch)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class ResumableDataLoader(DataLoader):
    """The training loader, resumable mid-epoch (Lightning's ``state_dict`` / ``load_state_dict``); under DDP
    (``num_replicas`` ranks) the share of rank ``rank``.

    The state is the shuffling generator at the start of the current pass and the number of batches
    delivered in it (Lightning fetches a batch of a sized loader only when the loop runs it, so these
    are the batches trained on when a checkpoint is written). Samples are transformed under per-sample
    seeds (see the module docstring).
    """

    def __init__(
        self, dataset: Any, batch_size: int, shuffle: bool, num_replicas: int = 1, rank: int = 0, **kwargs: Any
    ) -> None:
        seed = int(torch.randint(0, 2**62, ()))  # from the global seed (seed_everything), alike on every rank
        self.num_replicas, self.rank = num_replicas, rank
        self.resumable_sampler = self._batch_sampler(dataset, batch_size, shuffle, seed)
        if self.resumable_sampler.num_replicas != num_replicas:
            raise ValueError(f"{type(self).__name__} does not split its passes between {num_replicas} ranks")
        kwargs.setdefault("generator", torch.Generator().manual_seed(seed))
        kwargs.setdefault("worker_init_fn", _ignore_sigterm)
        if num_replicas == 1:
            super().__init__(SeededSamples(dataset), batch_sampler=self.resumable_sampler, **kwargs)
        else:
            samples = _DistributedSamples(self.resumable_sampler, dataset)
            super().__init__(SeededSamples(dataset), batch_size=batch_size, sampler=samples, **kwargs)
        self._delivered, self._exhausted = 0, False

    def _batch_sampler(self, dataset: Any, batch_size: int, shuffle: bool, seed: int) -> _ResumableBatchSampler:
        """The passes' batches: one permutation of ``dataset`` per pass, this rank's share of it (a subclass draws
        its own passes)."""
        return _ResumableBatchSampler(len(dataset), batch_size, shuffle, seed, self.num_replicas, self.rank)

    def __iter__(self) -> Iterator[Any]:
        self._delivered, self._exhausted = self.resumable_sampler.skip, False
        for batch in super().__iter__():
            self._delivered += 1
            yield batch
        self._exhausted = True

    def state_dict(self) -> dict[str, Any]:
        sampler = self.resumable_sampler
        if self._exhausted or self._delivered >= len(sampler):  # the pass is over: the next one starts afresh
            return {"generator": sampler.generator.get_state(), "consumed": 0}
        return {"generator": sampler.pass_state, "consumed": self._delivered}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.resumable_sampler.generator.set_state(state["generator"])
        self.resumable_sampler.skip = int(state["consumed"])
