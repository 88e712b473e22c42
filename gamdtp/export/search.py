"""Radius searches the exporters can trace: the same edges as :mod:`gamdtp.modules.edges`' grouped searches.

The package's search (:func:`gamdtp.layers.neighbors.radius`) bins points into a grid with Python
loops over blocks, which no exporter can carry. Here every target gets a fixed number ``width`` of
candidate sources (from the first source of its group, sources sorted by group) and one
``nonzero`` keeps the pairs of the same group with ``||x_j - y_i||^2 < r^2``, computed exactly as the
package's search computes it, so the edge *set* is the same (the order differs, which changes sums
only by rounding). Memory is ``targets x width`` distances: ``width`` is the largest group (the
agents of one step, the lanes of one scene), fine for one scene, not for a large batch.
"""

from __future__ import annotations

import torch
from torch import Tensor


def dense_grouped_radius(
    source: Tensor,
    source_group: Tensor,
    target: Tensor,
    target_group: Tensor,
    r: float,
    max_num_neighbors: int | None = None,
    *,
    num_groups: int,
    width: int | None = None,
    exclude_self: bool = False,
) -> Tensor:
    """Edges ``source j -> target i`` of the same group with ``||source_j - target_i||^2 < r^2``, ``[2, E]``.

    ``source [S, 2]``, ``target [T, 2]``, groups ``[S]`` / ``[T]`` int64 in ``[0, num_groups)``. ``width``: at
    least the size of the largest source group (default ``S``). ``exclude_self`` drops ``i -> i``
    (``source is target``).
    """
    if max_num_neighbors is not None:
        raise ValueError("the exported network supports max_num_neighbors=None only (a top-k per target)")
    num_sources = source.size(0)
    width = num_sources if width is None else width
    index = torch.arange(num_sources, device=source.device)  # [S]
    order = torch.argsort(source_group * num_sources + index)  # [S] by group, then index (ONNX has no stable sort)
    sorted_group = source_group[order]  # [S]
    # first source of each group in that order: counts by scatter-add, no searchsorted (ONNX has none)
    counts = torch.zeros(num_groups, dtype=torch.long, device=source.device).index_add_(
        0, source_group, torch.ones_like(source_group)
    )  # [G]
    starts = torch.cumsum(counts, 0) - counts  # [G]
    # one padding source (group -1, nan position: never a neighbour) for candidate slots past the end
    padded_group = torch.cat([sorted_group, sorted_group.new_full((1,), -1)])  # [S + 1]
    padded_source = torch.cat([source[order], source.new_full((1, source.size(1)), float("nan"))])  # [S + 1, 2]
    padded_order = torch.cat([order, order.new_zeros(1)])  # [S + 1]
    first = starts[target_group]  # [T] first source of the target's group
    slot = (first.unsqueeze(-1) + torch.arange(width, device=source.device)).clamp(max=num_sources)  # [T, W]
    dist2 = (padded_source[slot] - target.unsqueeze(1)).square().sum(dim=-1)  # [T, W]
    src = padded_order[slot]  # [T, W] original source index
    keep = (padded_group[slot] == target_group.unsqueeze(-1)) & (dist2 < r * r)  # [T, W]
    if exclude_self:
        keep = keep & (src != torch.arange(target.size(0), device=source.device).unsqueeze(-1))
    pairs = keep.nonzero()  # [E, 2] (target, candidate); not as_tuple, which AOTInductor cannot compile
    return torch.stack([src[pairs[:, 0], pairs[:, 1]], pairs[:, 0]])  # [2, E]


def dense_grouped_radius_graph(
    position: Tensor,
    group: Tensor,
    r: float,
    max_num_neighbors: int | None = None,
    *,
    num_groups: int,
    width: int | None = None,
) -> Tensor:
    """Edges ``j -> i`` (``j != i``) between points of the same group closer than ``r``, ``[2, E]``; see
    :func:`dense_grouped_radius`."""
    return dense_grouped_radius(
        position,
        group,
        position,
        group,
        r,
        max_num_neighbors,
        num_groups=num_groups,
        width=width,
        exclude_self=True,
    )
