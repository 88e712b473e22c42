"""Small heads of the two-stage decoder: the refinement anchor, its embedding and the mode logits."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gamdtp.modules.embeddings import TwoLayerMLP


def anchor_frame(trajectory: Tensor, min_displacement: float = 1e-2) -> tuple[Tensor, Tensor]:
    """Anchor pose of each trajectory ``[Q, F, 2]``: its point ``F // 2`` and the heading of the
    displacement into that point (from point ``F // 2 - 1``, or from the frame's origin when
    ``F == 1``), as in HPNet. A displacement shorter than ``min_displacement`` metres (a standing
    proposal) keeps the heading of the trajectory's own frame (0), so the anchor frame never comes
    from the direction of rounding noise. Returns ``position [Q, 2]``, ``heading [Q]``.
    """
    mid = trajectory.size(1) // 2
    position = trajectory[:, mid]  # [Q, 2]
    before = trajectory[:, mid - 1] if mid > 0 else torch.zeros_like(position)  # [Q, 2]
    step = position - before  # [Q, 2]
    heading = torch.atan2(step[:, 1], step[:, 0])  # [Q]
    moving = torch.linalg.vector_norm(step, dim=-1) >= min_displacement  # [Q]
    return position, torch.where(moving, heading, torch.zeros_like(heading))


class ProbabilityHead(nn.Module):
    """Mode logits ``[Q]`` from the refinement embeddings ``[Q, D]`` (detached, as HPNet: the
    classification loss trains this head only, not the backbone)."""

    def __init__(self, hidden_dim: int) -> None:
        super().__init__()
        self.mlp = TwoLayerMLP(hidden_dim, hidden_dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x.detach()).squeeze(-1)  # [Q]


class ProposalEmbedding(nn.Module):
    """Initial refinement queries: ``MLP(F*2 -> D)`` of the proposal expressed in its anchor frame."""

    def __init__(self, num_future_steps: int, hidden_dim: int) -> None:
        super().__init__()
        self.mlp = TwoLayerMLP(num_future_steps * 2, hidden_dim, hidden_dim)

    def forward(self, proposal_in_anchor: Tensor) -> Tensor:
        return self.mlp(proposal_in_anchor.flatten(1))  # [Q, D]
