"""2-D pose arithmetic shared by the encoders, the edge builders and the decoders.

Every geometric quantity the network sees is *relative*: a vector is always expressed in the frame
(position, heading) of the node that receives it, so translating and rotating the whole scene leaves
every network input unchanged (query-centric encoding).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def wrap_angle(angle: Tensor) -> Tensor:
    """Map angles to ``[-pi, pi)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def rotate(vector: Tensor, angle: Tensor) -> Tensor:
    """Rotate ``vector [..., 2]`` counter-clockwise by ``angle`` (broadcast to ``vector[..., 0]``)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = vector[..., 0], vector[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


def to_local(points: Tensor, position: Tensor, heading: Tensor) -> Tensor:
    """Express ``points [..., F, 2]`` in the frame ``(position [..., 2], heading [...])``."""
    return rotate(points - position.unsqueeze(-2), -heading.unsqueeze(-1))  # [..., F, 2]


def to_global(points: Tensor, position: Tensor, heading: Tensor) -> Tensor:
    """Inverse of :func:`to_local`: points given in the frame ``(position, heading)`` back out."""
    return rotate(points, heading.unsqueeze(-1)) + position.unsqueeze(-2)  # [..., F, 2]


def relative_pose(src_position: Tensor, src_heading: Tensor, dst_position: Tensor, dst_heading: Tensor) -> Tensor:
    r"""Edge geometry ``[d, phi, psi]`` of source poses seen from destination poses.

    With :math:`v = R(-\theta_{dst})(p_{src} - p_{dst})`: :math:`d = \lVert v \rVert`,
    :math:`\phi = \operatorname{atan2}(v_y, v_x)` (direction of the edge in the destination's
    frame; 0 for coincident poses) and :math:`\psi = \operatorname{wrap}(\theta_{src} - \theta_{dst})`. Inputs are ``[E, 2]``
    and ``[E]``; the output is ``[E, 3]``. Only used on data or detached proposals (no gradient
    flows through ``atan2`` or the norm, which are not differentiable at ``v = 0``).
    """
    v = rotate(src_position - dst_position, -dst_heading)  # [E, 2]
    distance = torch.linalg.vector_norm(v, dim=-1)  # [E]
    return torch.stack([distance, direction(v), wrap_angle(src_heading - dst_heading)], dim=-1)  # [E, 3]


def direction(vector: Tensor) -> Tensor:
    """``atan2(y, x)`` of ``vector [..., 2]``, and exactly 0 for a zero vector (``atan2`` would give
    ``+-pi`` for the signed zeros a rotation can produce, so a zero vector would not look the same in
    every frame)."""
    angle = torch.atan2(vector[..., 1], vector[..., 0])  # [...]
    zero = (vector[..., 0] == 0) & (vector[..., 1] == 0)  # [...]
    return torch.where(zero, torch.zeros_like(angle), angle)
