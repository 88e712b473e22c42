"""Single-agent metrics of Argoverse 1 / Argoverse 2: minADE, minFDE, miss rate, brier-minFDE.

Every metric scores each agent it is given (pass only the scored agents, e.g. the focal agent) and
averages over agents. For each agent:

1. top-K pruning by probability with renormalisation (:func:`~gamdtp.metrics.utils.topk_modes`);
2. per-mode errors over the valid steps: ``ade_k = mean_{t valid} ||ŷ_kt - y_t||`` and
   ``fde_k = ||ŷ_kT - y_T||`` at the agent's last valid step ``T``;
3. one mode ``k* = argmin_k fde_k`` (first minimum wins; ``min_criterion="ADE"`` picks
   ``argmin_k ade_k`` instead) and every metric reads that same mode:

   ``minADE = ade_k*``, ``minFDE = fde_k*``, ``MR = 1[fde_k* > miss_threshold]`` (strict),
   ``brier-minFDE = fde_k* + (1 - p_k*)^2``; the Argoverse 1 extras ``brier-minADE``,
   ``p-minADE = ade_k* + min(-log p_k*, -log 0.05)``, ``p-minFDE`` likewise and
   ``p-MR = 1 if missed else 1 - p_k*``.

This is the official Argoverse 1 evaluation (``get_displacement_errors_and_miss_rate``) and the
selection the av2 per-mode functions (``compute_ade``/``compute_fde``/...) are meant to be followed by.
Agents without any valid step are skipped (not counted); values at invalid steps are never read.
States are a float64 ``sum`` and an int64 ``count``, both reduced by summation across processes.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from gamdtp.metrics.base import AverageMetric
from gamdtp.metrics.utils import check_inputs, displacement_errors, topk_modes


class SelectedModeMetric(AverageMetric):
    """Base class: top-K, per-mode ADE/FDE, one selected mode per agent, mean over agents."""

    def __init__(self, max_guesses: int = 6, min_criterion: Literal["FDE", "ADE"] = "FDE", **kwargs) -> None:
        super().__init__(max_guesses=max_guesses, **kwargs)
        if min_criterion not in ("FDE", "ADE"):
            raise ValueError(f"min_criterion must be 'FDE' or 'ADE', got {min_criterion!r}")
        self.min_criterion = min_criterion

    def update(
        self, pred: Tensor, target: Tensor, prob: Tensor | None = None, valid_mask: Tensor | None = None
    ) -> None:
        """Add the agents of one batch.

        Args:
            pred: [N, K, F, 2] predicted trajectories.
            target: [N, F, 2] ground truth.
            prob: [N, K] mode probabilities (needed for top-K pruning and by :class:`BrierMinFDE`).
            valid_mask: [N, F] bool, the steps with ground truth (all when omitted).
        """
        pred, target, prob, valid_mask = check_inputs(pred, target, prob, valid_mask)
        self._check_prob(prob)
        keep = valid_mask.any(-1)  # [N]
        pred, target, valid_mask = pred[keep], target[keep], valid_mask[keep]
        prob = None if prob is None else prob[keep]
        pred, prob = topk_modes(self.max_guesses, pred, prob)  # [N, K', F, 2], [N, K']
        ade, fde = displacement_errors(pred, target, valid_mask)  # [N, K'] each
        best = (fde if self.min_criterion == "FDE" else ade).argmin(-1)  # [N]
        self._add(self._agent_values(ade, fde, prob, best))  # [N]

    def _check_prob(self, prob: Tensor | None) -> None:
        """Subclasses that need probabilities raise here when they are missing."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        raise NotImplementedError


def _pick(values: Tensor, best: Tensor) -> Tensor:
    return values.gather(1, best[:, None]).squeeze(1)  # [N]


class MinADE(SelectedModeMetric):
    """minADE: the ADE of the selected (by default min-FDE) mode."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        return _pick(ade, best)


class MinFDE(SelectedModeMetric):
    """minFDE: the FDE of the selected mode at the last valid step."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        return _pick(fde, best)


class _ThresholdMetric(SelectedModeMetric):
    """Base of the metrics with a miss test ``fde_k* > miss_threshold`` (metres, strict)."""

    def __init__(
        self,
        max_guesses: int = 6,
        miss_threshold: float = 2.0,
        min_criterion: Literal["FDE", "ADE"] = "FDE",
        **kwargs,
    ) -> None:
        super().__init__(max_guesses=max_guesses, min_criterion=min_criterion, **kwargs)
        self.miss_threshold = miss_threshold


class MissRate(_ThresholdMetric):
    """Miss rate: fraction of agents whose selected mode ends more than ``miss_threshold`` metres away."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        return (_pick(fde, best) > self.miss_threshold).double()


LOW_PROB_THRESHOLD = 0.05
"""Argoverse 1 ``LOW_PROB_THRESHOLD_FOR_METRICS``: ``-log p`` is clamped at ``-log 0.05`` in the p-metrics."""


class _ProbabilityMetric(SelectedModeMetric):
    """Base of the metrics that read the selected mode's (renormalised) probability."""

    def _check_prob(self, prob: Tensor | None) -> None:
        if prob is None:
            raise ValueError(f"{type(self).__name__} needs prob [N, K]")

    @staticmethod
    def _penalty(prob: Tensor, best: Tensor) -> Tensor:
        """Argoverse 1 p-metric penalty ``min(-log p_k*, -log 0.05)``."""
        return (-torch.log(_pick(prob, best))).clamp(max=-math.log(LOW_PROB_THRESHOLD))


class BrierMinADE(_ProbabilityMetric):
    """brier-minADE (Argoverse 1): ``ade_k* + (1 - p_k*)^2``."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        assert prob is not None
        return _pick(ade, best) + (1.0 - _pick(prob, best)) ** 2


class ProbMinADE(_ProbabilityMetric):
    """p-minADE (Argoverse 1): ``ade_k* + min(-log p_k*, -log 0.05)``."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        assert prob is not None
        return _pick(ade, best) + self._penalty(prob, best)


class ProbMinFDE(_ProbabilityMetric):
    """p-minFDE (Argoverse 1): ``fde_k* + min(-log p_k*, -log 0.05)``."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        assert prob is not None
        return _pick(fde, best) + self._penalty(prob, best)


class ProbMissRate(_ProbabilityMetric, _ThresholdMetric):
    """p-MR (Argoverse 1): 1 for a miss, else ``1 - p_k*``."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        assert prob is not None
        missed = _pick(fde, best) > self.miss_threshold
        return torch.where(missed, torch.ones_like(missed, dtype=prob.dtype), 1.0 - _pick(prob, best))


class BrierMinFDE(_ProbabilityMetric):
    """brier-minFDE: ``fde_k* + (1 - p_k*)^2`` with ``p`` renormalised over the kept top-K modes."""

    def _agent_values(self, ade: Tensor, fde: Tensor, prob: Tensor | None, best: Tensor) -> Tensor:
        assert prob is not None
        return _pick(fde, best) + (1.0 - _pick(prob, best)) ** 2
