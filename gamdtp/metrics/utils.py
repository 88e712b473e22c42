"""Shared steps of every metric: input checks, top-K pruning, last valid step, per-mode errors.

Conventions used by all metrics of :mod:`gamdtp.metrics`:

* ``pred`` [N, K, F, 2], ``target`` [N, F, 2], ``prob`` [N, K] (optional), ``valid_mask`` [N, F] bool
  (optional; all steps valid when omitted). Computation runs in float64.
* Values of ``pred`` and ``target`` at invalid steps are never read (they may be NaN).
* An agent with no valid step is not evaluated at all (it adds nothing to any sum or count).
* The "final" step of an agent is its **last valid step** (for complete agents: step F-1).
* Top-K pruning (Argoverse 1 rule): modes are ordered by decreasing probability with a stable sort
  (ties keep their input order), the first ``max_guesses`` are kept and their probabilities are
  renormalised to sum to one. Without probabilities the first ``max_guesses`` modes are kept.
"""

from __future__ import annotations

import torch
from torch import Tensor


def check_inputs(
    pred: Tensor, target: Tensor, prob: Tensor | None, valid_mask: Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
    """Check shapes, cast to float64 and return ``(pred, target, prob, valid_mask)``.

    Raises ``ValueError`` naming the offending argument and its shape.
    """
    if pred.dim() != 4 or pred.size(-1) != 2:
        raise ValueError(f"pred must be [N, K, F, 2], got {tuple(pred.shape)}")
    n, k, f, _ = pred.shape
    if target.shape != (n, f, 2):
        raise ValueError(f"target must be [{n}, {f}, 2] to match pred {tuple(pred.shape)}, got {tuple(target.shape)}")
    if prob is not None and prob.shape != (n, k):
        raise ValueError(f"prob must be [{n}, {k}] to match pred {tuple(pred.shape)}, got {tuple(prob.shape)}")
    if valid_mask is None:
        valid_mask = torch.ones(n, f, dtype=torch.bool, device=pred.device)  # [N, F]
    elif valid_mask.shape != (n, f):
        raise ValueError(f"valid_mask must be [{n}, {f}], got {tuple(valid_mask.shape)}")
    return (
        pred.double(),
        target.double(),
        None if prob is None else prob.double(),
        valid_mask.bool(),
    )


def topk_modes(max_guesses: int, pred: Tensor, prob: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Keep the ``max_guesses`` most probable modes of every agent and renormalise their probabilities.

    Args:
        max_guesses: number of modes kept (``K' = min(max_guesses, K)``).
        pred: [N, K, F, 2] trajectories.
        prob: [N, K] probabilities, or ``None`` (the first ``K'`` modes are kept).

    Returns:
        ``(pred [N, K', F, 2], prob [N, K'] | None)``; kept modes in decreasing probability order.
    """
    kept = min(max_guesses, pred.size(1))
    if prob is None:
        return pred[:, :kept], None
    order = torch.sort(prob, dim=-1, descending=True, stable=True).indices[:, :kept]  # [N, K']
    prob = prob.gather(1, order)  # [N, K']
    return gather_modes(pred, order), prob / prob.sum(-1, keepdim=True)  # [N, K', F, 2], [N, K']


def last_valid_index(valid_mask: Tensor) -> Tensor:
    """Index of the last valid step of every agent, [N] int64 (0 for an agent with no valid step)."""
    steps = torch.arange(1, valid_mask.size(-1) + 1, device=valid_mask.device)  # [F]
    return (valid_mask.long() * steps).argmax(-1)  # [N]


def displacement_errors(pred: Tensor, target: Tensor, valid_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Per-mode ADE (mean over valid steps) and FDE (at the last valid step).

    Args:
        pred: [N, K, F, 2]; target: [N, F, 2]; valid_mask: [N, F], every agent with >= 1 valid step.

    Returns:
        ``(ade [N, K], fde [N, K])``.
    """
    error = torch.linalg.vector_norm(pred - target[:, None], dim=-1)  # [N, K, F]
    error = torch.where(valid_mask[:, None], error, torch.zeros((), dtype=error.dtype, device=error.device))
    ade = error.sum(-1) / valid_mask.sum(-1, keepdim=True)  # [N, K]
    last = last_valid_index(valid_mask)  # [N]
    fde = error.gather(2, last[:, None, None].expand(-1, error.size(1), 1)).squeeze(-1)  # [N, K]
    return ade, fde


def final_values(values: Tensor, valid_mask: Tensor) -> Tensor:
    """``values`` [N, F, ...] taken at each agent's last valid step: [N, ...]."""
    last = last_valid_index(valid_mask)  # [N]
    index = last.view(-1, *([1] * (values.dim() - 1))).expand(-1, 1, *values.shape[2:])
    return values.gather(1, index).squeeze(1)


def scene_index(batch: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """Dense scene index 0..S-1 of the kept agents, and the S ``batch`` values of scenes with a kept agent."""
    scenes, inverse = torch.unique(batch[keep], return_inverse=True)
    return inverse, scenes


def scene_sum(values: Tensor, scene: Tensor, num_scenes: int) -> Tensor:
    """Sum of per-agent ``values`` [N, ...] over the agents of each scene: [S, ...]."""
    out = torch.zeros((num_scenes, *values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.index_add_(0, scene, values)


def gather_modes(values: Tensor, order: Tensor) -> Tensor:
    """``values`` [N, K, ...] with its modes reordered / pruned by ``order`` [N, K']: [N, K', ...]."""
    index = order.view(*order.shape, *([1] * (values.dim() - 2))).expand(-1, -1, *values.shape[2:])
    return values.gather(1, index)


def joint_topk_order(
    max_guesses: int, num_modes: int, prob: Tensor | None, scene: Tensor, num_scenes: int
) -> tuple[Tensor, Tensor | None]:
    """Top-K over the joint modes of a scene: mode ``k`` of every agent of a scene is one joint future.

    The scene's mode probability is the mean of its agents' probabilities; the ``max_guesses`` most
    probable joint modes (stable sort) are kept for every agent of the scene and renormalised.

    Args:
        max_guesses: modes kept, ``K' = min(max_guesses, num_modes)``.
        num_modes: K; prob: [N, K] or ``None`` (the first ``K'`` modes are kept).
        scene: [N] dense scene index; num_scenes: S.

    Returns:
        ``(order [N, K'] mode indices per agent, scene_prob [S, K'] | None)``.
    """
    kept = min(max_guesses, num_modes)
    if prob is None:
        return torch.arange(kept, device=scene.device).expand(scene.numel(), kept), None
    counts = scene_sum(torch.ones_like(prob[:, 0]), scene, num_scenes)  # [S]
    scene_prob = scene_sum(prob, scene, num_scenes) / counts[:, None]  # [S, K]
    order = torch.sort(scene_prob, dim=-1, descending=True, stable=True).indices[:, :kept]  # [S, K']
    scene_prob = scene_prob.gather(1, order)  # [S, K']
    return order[scene], scene_prob / scene_prob.sum(-1, keepdim=True)
