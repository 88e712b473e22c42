"""The common base of every metric: a float64 ``sum`` and an int64 ``count``, summed across processes."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric


class AverageMetric(Metric):
    """Mean of per-item values (agents or scenes); ``compute`` is ``sum / count``, NaN when empty.

    Both states use ``dist_reduce_fx="sum"``, so the DDP result equals one process over all data and
    ``merge_state`` adds two metric objects.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False
    sum: Tensor
    count: Tensor

    def __init__(self, max_guesses: int = 6, **kwargs) -> None:
        super().__init__(**kwargs)
        if max_guesses < 1:
            raise ValueError(f"max_guesses must be >= 1, got {max_guesses}")
        self.max_guesses = max_guesses
        self.add_state("sum", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def _add(self, values: Tensor) -> None:
        """Add one value per item: [M]."""
        self.sum += values.sum()
        self.count += values.numel()

    def compute(self) -> Tensor:
        """Mean over all evaluated items (NaN when none was evaluated)."""
        if self.count == 0:
            return torch.tensor(float("nan"), dtype=torch.float64, device=self.sum.device)
        return self.sum / self.count
