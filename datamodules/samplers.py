"""Samplers of the evaluation loaders under DDP (the training loader's own is in :mod:`datamodules.loader`).

:class:`UnrepeatedDistributedSampler`: PyTorch's ``DistributedSampler`` (which Lightning puts on
every loader under DDP) pads the dataset with repeated samples until every rank has the same
number, so an evaluation over ``N`` scenes on ``R`` ranks scores ``ceil(N / R) * R`` scenes and a
summed metric counts the repeated ones twice. This sampler gives rank ``r`` the indices
``r, r + R, r + 2R, ...`` and no padding (ranks may differ by one sample); torchmetrics' reduction
over ranks then covers every scene exactly once. Use it for validation / test / predict loaders,
never for training (unequal batch counts would stall the gradient all-reduce).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import DistributedSampler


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
