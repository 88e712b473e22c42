"""Encoders of eq. 3-4 and the relative edge features of the paper's HPNet backbone section.

* :class:`AgentEncoder`: :math:`E_a^{t,n} = \\mathrm{MLP}(v^{t,n}, \\varphi^{t,n}, c_a^{t,n})`, with
  the speed :math:`\\lVert v \\rVert`, the direction of the velocity *relative to the agent's
  heading* :math:`\\varphi` (so it is rotation invariant) and the attributes (length, width, whether
  the size is known; the type as a learned embedding).
* :class:`LaneEncoder`: :math:`E_m = \\mathrm{MLP}(l_m, c_m)` with the lane length and its categorical
  attributes (type, intersection, turn direction, traffic control; ``-1`` = unknown has its own
  embedding row). :class:`LanePieceEncoder` does the same for the lane pieces (length, side).
* :class:`RelativeEdgeEncoder`: :math:`E_e = \\mathrm{MLP}(d_e, \\phi_e, \\psi_e[, \\delta_e])` from
  :func:`~gamdtp.modules.geometry.relative_pose` plus the time difference where the edge spans time.

No absolute coordinate enters any of them.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gamdtp.modules.geometry import direction, rotate


def reset_module(module: nn.Module) -> None:
    """HiVT/QCNet/HPNet initialisation: xavier-uniform Linear, zero bias, N(0, 0.02) embeddings."""
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            nn.init.xavier_uniform_(sub.weight)
            if sub.bias is not None:
                nn.init.zeros_(sub.bias)
        elif isinstance(sub, nn.Embedding):
            nn.init.normal_(sub.weight, std=0.02)
        elif isinstance(sub, nn.LayerNorm):
            nn.init.ones_(sub.weight)
            nn.init.zeros_(sub.bias)


class TwoLayerMLP(nn.Sequential):
    """``Linear -> LayerNorm -> ReLU -> Linear`` (HPNet's two-layer MLP). ``[*, in] -> [*, out]``."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(
            nn.Linear(in_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, out_dim),
        )
        reset_module(self)


class CategoricalEmbedding(nn.Module):
    """Sum of one learned embedding per categorical column; ``-1`` (unknown) maps to its own row."""

    def __init__(self, cardinalities: list[int], hidden_dim: int) -> None:
        super().__init__()
        self.tables = nn.ModuleList(nn.Embedding(c + 1, hidden_dim) for c in cardinalities)
        reset_module(self)

    def forward(self, columns: list[Tensor]) -> Tensor:
        """``columns``: one int64 ``[N]`` tensor per table; returns ``[N, D]``."""
        out = self.tables[0](columns[0].clamp(min=-1) + 1)  # [N, D]
        for table, column in zip(self.tables[1:], columns[1:]):
            out = out + table(column.clamp(min=-1) + 1)  # [N, D]
        return out


def angle_features(angles: Tensor) -> Tensor:
    """``[..., A]`` angles -> ``[..., 2A]`` as ``(cos, sin)`` pairs: the same information without the
    jump at ``+-pi`` (a neighbour straight behind would otherwise flip between ``pi`` and ``-pi``)."""
    return torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1).flatten(-2)


def agent_motion_features(
    velocity: Tensor, heading: Tensor, velocity_known: Tensor, length: Tensor, width: Tensor, size_known: Tensor
) -> Tensor:
    """Rotation-invariant per-state inputs ``[speed, cos phi, sin phi, velocity_known, length, width,
    size_known]``.

    All inputs are per state ``[P, ...]`` (agent attributes gathered per state): ``velocity [P, 2]``,
    ``heading [P]`` (the frame heading, see :func:`frame_heading`), masks ``[P]`` bool. ``phi`` is the
    angle of the velocity in the agent's own frame; a zero velocity gives exactly ``phi = 0`` in any
    frame (:func:`~gamdtp.modules.geometry.direction`). Unknown values enter as 0 with their mask.
    Returns ``[P, 7]``.
    """
    local = rotate(velocity * velocity_known.unsqueeze(-1), -heading)  # [P, 2]
    speed = torch.linalg.vector_norm(local, dim=-1)  # [P]
    phi = angle_features(direction(local).unsqueeze(-1))  # [P, 2]
    v_known, s_known = velocity_known.to(velocity.dtype), size_known.to(velocity.dtype)  # [P], [P]
    scalars = torch.stack([v_known, length * s_known, width * s_known, s_known], dim=-1)  # [P, 4]
    return torch.cat([speed.unsqueeze(-1), phi, scalars], dim=-1)  # [P, 7]


def frame_heading(
    heading: Tensor, heading_known: Tensor, velocity: Tensor, velocity_known: Tensor, min_speed: float = 0.1
) -> Tensor:
    """Heading ``[P]`` of each state's frame: the heading where known, else the direction of the
    velocity where that is known and at least ``min_speed`` m/s, else 0 (world x axis: the only case,
    a standing agent with no heading, where a rotated scene is not seen in a rotated frame)."""
    moving = velocity_known & (torch.linalg.vector_norm(velocity, dim=-1) >= min_speed)  # [P]
    from_velocity = torch.where(moving, torch.atan2(velocity[:, 1], velocity[:, 0]), torch.zeros_like(heading))  # [P]
    return torch.where(heading_known, heading, from_velocity)


class AgentEncoder(nn.Module):
    """Eq. 3: agent-state embeddings from :func:`agent_motion_features` and the agent type."""

    def __init__(self, hidden_dim: int, num_agent_types: int) -> None:
        super().__init__()
        self.mlp = TwoLayerMLP(7, hidden_dim, hidden_dim)
        self.type_embedding = CategoricalEmbedding([num_agent_types], hidden_dim)

    def forward(self, motion: Tensor, agent_type: Tensor) -> Tensor:
        """``motion [P, 7]``, ``agent_type [P]`` -> ``[P, D]``."""
        return self.mlp(motion) + self.type_embedding([agent_type])  # [P, D]


class LaneEncoder(nn.Module):
    """Eq. 4: lane embeddings from the centerline length and the lane's categorical attributes."""

    def __init__(self, hidden_dim: int, cardinalities: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.mlp = TwoLayerMLP(1, hidden_dim, hidden_dim)
        self.attributes = CategoricalEmbedding(list(cardinalities), hidden_dim)

    def forward(self, length: Tensor, attributes: list[Tensor]) -> Tensor:
        """``length [M]``, ``attributes``: type, is_intersection, turn_direction, traffic_control ``[M]``."""
        return self.mlp(length.unsqueeze(-1)) + self.attributes(attributes)  # [M, D]


class LanePieceEncoder(nn.Module):
    """Embeddings of lane pieces (boundary or centerline segments) from their length and side."""

    def __init__(self, hidden_dim: int, num_sides: int) -> None:
        super().__init__()
        self.mlp = TwoLayerMLP(1, hidden_dim, hidden_dim)
        self.side = CategoricalEmbedding([num_sides], hidden_dim)

    def forward(self, length: Tensor, side: Tensor) -> Tensor:
        """``length [S]``, ``side [S]`` -> ``[S, D]``."""
        return self.mlp(length.unsqueeze(-1)) + self.side([side])  # [S, D]


class RelativeEdgeEncoder(nn.Module):
    """``E_e = MLP(d, phi, psi[, delta, extra])``: relative edge features to ``[E, D]``.

    The angles enter as ``(cos, sin)`` pairs (:func:`angle_features`), so the MLP sees
    ``[d, cos phi, sin phi, cos psi, sin psi, extra...]``.

    Args:
        hidden_dim: output width ``D``.
        extra_dim: number of further scalar columns after ``[d, phi, psi]`` (1 for the time
            difference of temporal edges, more for lane-lane relation types).
    """

    def __init__(self, hidden_dim: int, extra_dim: int = 0) -> None:
        super().__init__()
        self.extra_dim = extra_dim
        self.mlp = TwoLayerMLP(5 + extra_dim, hidden_dim, hidden_dim)

    def forward(self, geometry: Tensor, extra: Tensor | None = None) -> Tensor:
        """``geometry [E, 3]`` from :func:`relative_pose`, ``extra [E, extra_dim]`` -> ``[E, D]``."""
        num_extra = 0 if extra is None else extra.size(-1)
        if geometry.size(-1) != 3 or num_extra != self.extra_dim:
            raise ValueError(
                f"edge features have {geometry.size(-1)} geometry and {num_extra} extra columns, "
                f"the encoder expects 3 and {self.extra_dim}"
            )
        parts = [geometry[:, :1], angle_features(geometry[:, 1:])] + ([] if extra is None else [extra])
        return self.mlp(torch.cat(parts, dim=-1))  # [E, D]
