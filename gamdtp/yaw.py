"""Yaw of predicted trajectories: the one rule behind the INTERACTION submissions' ``psi_rad`` and the
collision boxes of the CCR metric (the leaderboard computes CCR from the submitted yaw, so both use
the same rule, the module's ``submission_yaw``: :data:`YAW_RULES`).

The INTERACTION README warns that yaw from raw finite differences (``atan2`` of consecutive
displacements) is noisy and creates false collisions: a 0.1 s step of a slow car is a few
centimetres, so centimetre noise turns the heading by tens of degrees. :func:`trajectory_yaw` offers

* ``mode="diff"``: ``ψ_t = atan2(p_t - p_{t-1})`` (``p_{-1}`` = the current position when given);
* ``mode="smoothed"``: the direction of a chord spanning ``±half_window`` steps,
  ``ψ_t = atan2(p_{t+h} - p_{t-h})`` (indices clamped to the trajectory), which is exactly the
  tangent at ``t`` on a circular arc and averages noise over ``2h`` steps; plus two fallbacks for
  slow agents (distances are path lengths from the current position, or from the first point):

  * path shorter than ``straight_distance`` (5 m): one constant yaw, the overall direction;
  * path shorter than ``stationary_distance`` (2 m): the current heading when given (a parked or
    waiting car keeps its heading), else the overall direction.

In both modes a step whose displacement (chord) is shorter than ``min_displacement`` has no
direction of its own and takes the yaw of the nearest earlier step with one (or the first later
one); an agent that never moves gets ``start_heading`` or 0.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

YAW_RULES: tuple[str, ...] = ("smoothed", "diff")
"""The ``mode`` values of :func:`trajectory_yaw` (``GAMDTPModule(submission_yaw=...)``)."""


def _fill_undefined(yaw: Tensor, defined: Tensor, fallback: Tensor) -> Tensor:
    """Replace undefined entries of ``yaw`` [..., F] by the nearest earlier defined one, else the next one."""
    steps = torch.arange(yaw.size(-1), device=yaw.device).expand_as(yaw)  # [..., F]
    earlier = torch.where(defined, steps, -1).cummax(-1).values  # [..., F]
    later = torch.where(defined, steps, yaw.size(-1)).flip(-1).cummin(-1).values.flip(-1)  # [..., F]
    source = torch.where(earlier >= 0, earlier, later)  # [..., F]
    found = source < yaw.size(-1)  # [..., F]
    filled = yaw.gather(-1, source.clamp(max=yaw.size(-1) - 1))  # [..., F]
    return torch.where(found, filled, fallback[..., None].expand_as(yaw))


def trajectory_yaw(
    trajectory: Tensor,
    mode: Literal["smoothed", "diff"] = "smoothed",
    start_position: Tensor | None = None,
    start_heading: Tensor | None = None,
    half_window: int = 3,
    straight_distance: float = 5.0,
    stationary_distance: float = 2.0,
    min_displacement: float = 0.05,
) -> Tensor:
    """Yaw [..., F] of trajectories [..., F, 2] (see the module docstring for the two modes).

    Args:
        trajectory: [..., F, 2] future positions (e.g. [N, K, F, 2]).
        mode: ``"smoothed"`` or ``"diff"``.
        start_position: [..., 2] current position (broadcastable to ``trajectory[..., 0, :]``).
        start_heading: [...] current heading (broadcastable to ``trajectory[..., 0, 0]``).
        half_window: ``h`` of the smoothed chord ``p_{t+h} - p_{t-h}``.
        straight_distance, stationary_distance: path-length fallbacks of the smoothed mode (metres).
        min_displacement: displacements shorter than this (metres) define no direction.

    Returns:
        [..., F] yaw in radians, in ``(-π, π]``.
    """
    if trajectory.dim() < 2 or trajectory.size(-1) != 2:
        raise ValueError(f"trajectory must be [..., F, 2], got {tuple(trajectory.shape)}")
    if mode not in YAW_RULES:
        raise ValueError(f"mode must be one of {YAW_RULES}, got {mode!r}")
    batch_shape, num_steps = trajectory.shape[:-2], trajectory.size(-2)
    points = trajectory  # [..., P, 2]; point i + offset is future step i
    offset = 0
    if start_position is not None:
        start = start_position.to(trajectory).expand(*batch_shape, 2)[..., None, :]  # [..., 1, 2]
        points, offset = torch.cat([start, trajectory], dim=-2), 1
    fallback = (
        torch.zeros(batch_shape, dtype=trajectory.dtype, device=trajectory.device)
        if start_heading is None
        else start_heading.to(trajectory).expand(batch_shape)
    )  # [...]
    last = points.size(-2) - 1
    steps = torch.arange(num_steps, device=trajectory.device) + offset  # [F] point index of each step
    if mode == "diff":
        ahead = steps.clamp(min=1, max=last)  # [F]
        behind = (ahead - 1).clamp(min=0)  # [F]
    else:
        ahead = (steps + half_window).clamp(max=last)  # [F]
        behind = (steps - half_window).clamp(min=0)  # [F]
    chord = points[..., ahead, :] - points[..., behind, :]  # [..., F, 2]
    yaw = torch.atan2(chord[..., 1], chord[..., 0])  # [..., F]
    yaw = _fill_undefined(yaw, torch.linalg.vector_norm(chord, dim=-1) >= min_displacement, fallback)
    if mode == "diff":
        return yaw
    path = torch.linalg.vector_norm(points.diff(dim=-2), dim=-1).sum(-1)  # [...]
    overall = points[..., last, :] - points[..., 0, :]  # [..., 2]
    overall_yaw = torch.atan2(overall[..., 1], overall[..., 0])  # [...]
    overall_yaw = torch.where(torch.linalg.vector_norm(overall, dim=-1) >= min_displacement, overall_yaw, fallback)
    short = overall_yaw if start_heading is None else torch.where(path < stationary_distance, fallback, overall_yaw)
    return torch.where((path < straight_distance)[..., None], short[..., None].expand_as(yaw), yaw)


def yaw_from_current_step(trajectories: Tensor, position: Tensor, heading: Tensor, rule: str = "smoothed") -> Tensor:
    """Yaw ``[A, K, F]`` of the trajectories ``[A, K, F, 2]`` predicted from each agent's current
    ``position [A, 2]`` and ``heading [A]`` (the first displacement starts there, and slow agents keep
    that heading), by ``rule`` (:data:`YAW_RULES`): what both a submission and the CCR metric read."""
    return trajectory_yaw(
        trajectories,
        mode=rule,  # type: ignore[arg-type]
        start_position=position.to(trajectories)[:, None],
        start_heading=heading.to(trajectories)[:, None],
    )
