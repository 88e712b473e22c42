"""The INTERACTION collision model: vehicles as rows of circles along their heading.

Official definition (``INTERPRET_challenge_multi-agent/calculate_collision.py``): with
``d = (length - width) / 2`` along the heading ``(cos ψ, sin ψ)``, a vehicle is the circle centres

* ``length < 4``:        ``c - d, c + d``                          (2 circles)
* ``4 <= length < 8``:   ``c, c - d, c + d``                        (3 circles)
* ``length >= 8``:       ``c, c - d, c + d, c - d/2, c + d/2``      (5 circles)

and two vehicles collide at a step when any centre-to-centre distance is strictly below
``(width_1 + width_2) / sqrt(3.8)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

MAX_CIRCLES = 5


def circle_offsets(length: Tensor, width: Tensor) -> tuple[Tensor, Tensor]:
    """Signed offsets of the circle centres along the heading and which of them exist.

    Args:
        length, width: [N] vehicle sizes in metres.

    Returns:
        ``(offsets [N, 5], exists [N, 5] bool)``; slot order ``c, c - d, c + d, c - d/2, c + d/2``.
    """
    d = (length - width) / 2  # [N]
    offsets = torch.stack([torch.zeros_like(d), -d, d, -d / 2, d / 2], dim=-1)  # [N, 5]
    short = length < 4.0  # [N]
    long_ = length >= 8.0  # [N]
    exists = torch.stack([~short, torch.ones_like(short), torch.ones_like(short), long_, long_], dim=-1)  # [N, 5]
    return offsets, exists


def circle_centres(position: Tensor, yaw: Tensor, offsets: Tensor) -> Tensor:
    """Circle centres of every vehicle, mode and step.

    Args:
        position: [N, K, F, 2]; yaw: [N, K, F]; offsets: [N, 5] from :func:`circle_offsets`.

    Returns:
        [N, K, F, 5, 2].
    """
    direction = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)  # [N, K, F, 2]
    return position[..., None, :] + offsets[:, None, None, :, None] * direction[..., None, :]


def collision_threshold(width_1: Tensor, width_2: Tensor) -> Tensor:
    """``(w1 + w2) / sqrt(3.8)``, the official centre-distance threshold."""
    return (width_1 + width_2) / math.sqrt(3.8)


def scene_pairs(scene: Tensor) -> Tensor:
    """All unordered agent pairs ``(i, j)``, ``i < j``, within the same scene, without an N x N mask.

    Args:
        scene: [N] scene index of every agent (any order).

    Returns:
        [2, P] int64 agent rows.
    """
    order = torch.sort(scene, stable=True).indices  # [N]
    sorted_scene = scene[order]  # [N]
    counts = torch.bincount(sorted_scene)  # [S]
    ends = torch.cumsum(counts, 0)[sorted_scene]  # [N] one past the last agent of each agent's scene
    position = torch.arange(scene.numel(), device=scene.device)  # [N]
    partners = ends - position - 1  # [N] later agents of the same scene
    first = torch.repeat_interleave(position, partners)  # [P]
    pair_start = torch.cumsum(partners, 0) - partners  # [N]
    rank = torch.arange(first.numel(), device=scene.device) - pair_start[first]  # [P]
    second = first + 1 + rank  # [P]
    return torch.stack([order[first], order[second]])  # [2, P]


def pair_collisions(
    position: Tensor, yaw: Tensor, length: Tensor, width: Tensor, pairs: Tensor, step_mask: Tensor | None = None
) -> Tensor:
    """Which pairs collide in which mode (at any step where both are checked).

    Args:
        position: [N, K, F, 2] predicted positions; yaw: [N, K, F] predicted yaw.
        length, width: [N] sizes; pairs: [2, P] agent rows.
        step_mask: [N, F] bool steps at which an agent is checked (all when omitted).

    Returns:
        [P, K] bool.
    """
    offsets, exists = circle_offsets(length, width)  # [N, 5] each
    centres = circle_centres(position, yaw, offsets)  # [N, K, F, 5, 2]
    a, b = pairs
    distance = torch.linalg.vector_norm(
        centres[a][..., :, None, :] - centres[b][..., None, :, :], dim=-1
    )  # [P, K, F, 5, 5]
    close = distance < collision_threshold(width[a], width[b])[:, None, None, None, None]  # [P, K, F, 5, 5]
    close = close & (exists[a][:, None, None, :, None] & exists[b][:, None, None, None, :])
    touching = close.flatten(-2).any(-1)  # [P, K, F]
    if step_mask is not None:
        touching = touching & (step_mask[a] & step_mask[b])[:, None, :]
    return touching.any(-1)  # [P, K]
