"""Batched radius and k-nearest-neighbour search for PyG mini-batches, in pure PyTorch.

Every function returns ``edge_index`` ``[2, E]`` int64 in PyG's ``source_to_target`` convention,
ready for a :class:`~torch_geometric.nn.MessagePassing` layer:

- ``edge_index[0]`` indexes the **source** set ``x`` (the neighbours that send messages),
- ``edge_index[1]`` indexes the **target** set ``y`` (the centres that receive them).

Note that this is the transpose of ``torch_geometric.nn.radius`` / ``knn``, which return
``[y_index, x_index]``. Edges are sorted by target index, then by source index, whichever backend
found them, so the output is deterministic.

Two points are neighbours when they belong to the same graph of the batch and their squared
Euclidean distance, computed as ``((x_j - y_i) ** 2).sum()``, is **strictly** below ``r ** 2``
(points with a NaN coordinate are never neighbours). With ``max_num_neighbors=k`` each target keeps
its ``k`` nearest neighbours; ties in distance are broken by the smaller source index.

Candidates: a radius search (``r > 0``, 1 to 3 coordinates) bins the sources into a uniform grid of
cells of side ``r`` (per graph) and a target's candidates are the sources of its own and the
adjacent cells (``3^F`` cells), so time and memory grow with the number of edges (about ``9 / pi``
candidates per edge for evenly spread points in 2-D), not with the product of the set sizes. A
k-nearest search (or a radius search the grid cannot hold) enumerates all same-graph pairs. Either
way candidates come in blocks of at most ``pair_block_size`` pairs (one target's candidates are
never split). When ``pyg-lib`` provides a
working ``torch_geometric.nn.radius``, :func:`radius` and :func:`radius_graph` use it to find
candidates (it does not materialise the pairs) and then apply the exact rule above, so both
backends return the same edges.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

DEFAULT_PAIR_BLOCK_SIZE = 1 << 21


@functools.cache
def pyg_radius_available() -> bool:
    """Whether ``torch_geometric.nn.radius`` works here (tried once on a tiny input, then cached)."""
    try:
        from torch_geometric.nn import radius as pyg_radius

        points = torch.zeros(2, 2)
        pyg_radius(points, points, 1.0, max_num_neighbors=2)
    except (ImportError, RuntimeError, AttributeError):
        return False
    return True


def radius(
    x: Tensor,
    y: Tensor,
    r: float,
    batch_x: Tensor | None = None,
    batch_y: Tensor | None = None,
    max_num_neighbors: int | None = None,
    *,
    pair_block_size: int = DEFAULT_PAIR_BLOCK_SIZE,
) -> Tensor:
    """All source points ``x`` within distance ``r`` (strict) of each target point ``y``.

    Args:
        x: source positions ``[N, F]``.
        y: target positions ``[M, F]``.
        r: the radius; pairs with ``||x_j - y_i||^2 < r^2`` are kept.
        batch_x: graph id of each source ``[N]`` (default: one graph); need not be sorted.
        batch_y: graph id of each target ``[M]`` (default: one graph).
        max_num_neighbors: keep at most this many nearest sources per target (``None``: all).
        pair_block_size: the most candidate pairs held in memory at once.

    Returns:
        ``edge_index`` ``[2, E]``: row 0 indexes ``x`` (source), row 1 indexes ``y`` (target),
        sorted by target then source.
    """
    if not r >= 0:
        raise ValueError(f"radius r must be a non-negative number, got {r}")
    return _neighbors(x, y, batch_x, batch_y, r, max_num_neighbors, False, pair_block_size)


def radius_graph(
    x: Tensor,
    r: float,
    batch: Tensor | None = None,
    loop: bool = False,
    max_num_neighbors: int | None = None,
    *,
    pair_block_size: int = DEFAULT_PAIR_BLOCK_SIZE,
) -> Tensor:
    """Edges ``j -> i`` between points of the same graph closer than ``r`` (see :func:`radius`).

    With ``loop=False`` the pairs ``i -> i`` are removed *before* the nearest-``max_num_neighbors``
    cut, so each node still keeps up to ``max_num_neighbors`` other nodes.

    Returns:
        ``edge_index`` ``[2, E]`` (row 0 source ``j``, row 1 target ``i``), sorted by target then source.
    """
    if not r >= 0:
        raise ValueError(f"radius r must be a non-negative number, got {r}")
    return _neighbors(x, x, batch, batch, r, max_num_neighbors, not loop, pair_block_size)


def knn(
    x: Tensor,
    y: Tensor,
    k: int,
    batch_x: Tensor | None = None,
    batch_y: Tensor | None = None,
    *,
    pair_block_size: int = DEFAULT_PAIR_BLOCK_SIZE,
) -> Tensor:
    """The ``k`` nearest sources ``x`` of each target ``y`` in the same graph (fewer if the graph
    has fewer sources). Ties are broken by the smaller source index.

    Returns:
        ``edge_index`` ``[2, E]`` (row 0 indexes ``x``, row 1 indexes ``y``), sorted by target then source.
    """
    return _neighbors(x, y, batch_x, batch_y, None, k, False, pair_block_size)


def knn_graph(
    x: Tensor,
    k: int,
    batch: Tensor | None = None,
    loop: bool = False,
    *,
    pair_block_size: int = DEFAULT_PAIR_BLOCK_SIZE,
) -> Tensor:
    """Edges from the ``k`` nearest other points (or including itself with ``loop=True``) to each
    point of the same graph; row 0 source, row 1 target, sorted by target then source."""
    return _neighbors(x, x, batch, batch, None, k, not loop, pair_block_size)


def _neighbors(
    x: Tensor,
    y: Tensor,
    batch_x: Tensor | None,
    batch_y: Tensor | None,
    r: float | None,
    max_num_neighbors: int | None,
    exclude_self: bool,
    pair_block_size: int,
) -> Tensor:
    """Shared search: same-graph pairs with ``d^2 < r^2`` (all pairs if ``r`` is None), optionally
    without ``i -> i``, then the nearest ``max_num_neighbors`` per target."""
    batch_x, batch_y = _check_inputs(x, y, batch_x, batch_y, max_num_neighbors, pair_block_size)
    empty = torch.empty(2, 0, dtype=torch.long, device=x.device)
    if x.size(0) == 0 or y.size(0) == 0 or max_num_neighbors == 0:
        return empty
    num_graphs = int(torch.maximum(batch_x.max(), batch_y.max())) + 1
    sorted_inputs = _is_sorted(batch_x) and _is_sorted(batch_y)
    order_x = _sorting_order(batch_x)  # [N] sorted position -> original index
    order_y = _sorting_order(batch_y)  # [M]
    count_x = torch.bincount(batch_x, minlength=num_graphs)  # [B]
    ptr_x = torch.cumsum(count_x, 0) - count_x  # [B] first sorted source of each graph
    x_sorted, y_sorted = x[order_x], y[order_y]  # [N, F], [M, F]
    batch_y_sorted = batch_y[order_y]  # [M]

    candidate_blocks = None
    if r is not None and pyg_radius_available():
        candidate_blocks = [_pyg_candidates(x_sorted, y_sorted, batch_x[order_x], batch_y_sorted, r, count_x)]
    elif r is not None:
        candidate_blocks = _grid_candidates(x_sorted, y_sorted, batch_x[order_x], batch_y_sorted, r, pair_block_size)
        sorted_inputs = sorted_inputs and candidate_blocks is None  # grid candidates are not in source order
    if candidate_blocks is None:
        candidate_blocks = _block_candidates(count_x[batch_y_sorted], ptr_x[batch_y_sorted], pair_block_size)

    edges = []
    for src, tgt in candidate_blocks:  # sorted positions, each target's candidates in one block
        with torch.no_grad():
            dist2 = (x_sorted[src] - y_sorted[tgt]).square().sum(dim=-1)  # [P]
        src, tgt = order_x[src], order_y[tgt]  # [P] original indices
        keep = ~torch.isnan(dist2) if r is None else dist2 < r * r  # [P]
        if exclude_self:
            keep &= src != tgt
        src, tgt, dist2 = src[keep], tgt[keep], dist2[keep]
        if max_num_neighbors is not None:
            src, tgt = _nearest(src, tgt, dist2, max_num_neighbors)
        edges.append(torch.stack([src, tgt]))
    if not edges:
        return empty
    edge_index = torch.cat(edges, dim=1)  # [2, E]
    if sorted_inputs:  # candidates were generated in (target, source) order already
        return edge_index
    key = edge_index[1] * x.size(0) + edge_index[0]  # [E] (target, source) order
    return edge_index[:, torch.argsort(key)]


def _is_sorted(batch: Tensor) -> bool:
    return bool((batch[1:] >= batch[:-1]).all())


def _sorting_order(batch: Tensor) -> Tensor:
    if _is_sorted(batch):
        return torch.arange(batch.size(0), device=batch.device)
    return torch.argsort(batch, stable=True)


def _check_inputs(
    x: Tensor,
    y: Tensor,
    batch_x: Tensor | None,
    batch_y: Tensor | None,
    max_num_neighbors: int | None,
    pair_block_size: int,
) -> tuple[Tensor, Tensor]:
    if x.dim() != 2 or y.dim() != 2 or x.size(1) != y.size(1):
        raise ValueError(f"x and y must be [N, F] and [M, F] with the same F, got {list(x.shape)} and {list(y.shape)}")
    if max_num_neighbors is not None and max_num_neighbors < 0:
        raise ValueError(f"max_num_neighbors / k must be non-negative, got {max_num_neighbors}")
    if pair_block_size < 1:
        raise ValueError(f"pair_block_size must be positive, got {pair_block_size}")
    batches = []
    for name, points, batch in (("batch_x", x, batch_x), ("batch_y", y, batch_y)):
        if batch is None:
            batch = torch.zeros(points.size(0), dtype=torch.long, device=points.device)
        if batch.shape != (points.size(0),):
            raise ValueError(f"{name} must have shape [{points.size(0)}], got {list(batch.shape)}")
        if batch.numel() and int(batch.min()) < 0:
            raise ValueError(f"{name} holds a negative graph id")
        batches.append(batch.long())
    return batches[0], batches[1]


def _block_candidates(
    candidates_per_target: Tensor, first_source: Tensor, pair_block_size: int
) -> list[tuple[Tensor, Tensor]]:
    """All (source, target) pairs of the same graph, in sorted positions, in blocks of whole targets.

    ``candidates_per_target`` ``[M]`` is the number of sources in each target's graph and
    ``first_source`` ``[M]`` the sorted position of that graph's first source.
    """
    cumulative = torch.cumsum(candidates_per_target, 0)  # [M]
    total = int(cumulative[-1])
    blocks = []
    start = 0
    num_targets = candidates_per_target.size(0)
    pairs_before = 0
    while start < num_targets and pairs_before < total:
        limit = pairs_before + pair_block_size
        stop = int(torch.searchsorted(cumulative, limit, right=True))
        stop = min(max(stop, start + 1), num_targets)
        counts = candidates_per_target[start:stop]  # [T]
        targets = torch.arange(start, stop, device=counts.device)  # [T]
        tgt = torch.repeat_interleave(targets, counts)  # [P]
        offsets = torch.cumsum(counts, 0) - counts  # [T] first pair of each target in the block
        rank = torch.arange(tgt.size(0), device=counts.device) - torch.repeat_interleave(offsets, counts)  # [P]
        src = first_source[tgt] + rank  # [P]
        blocks.append((src, tgt))
        pairs_before = int(cumulative[stop - 1])
        start = stop
    return blocks


def _grid_candidates(
    x: Tensor, y: Tensor, batch_x: Tensor, batch_y: Tensor, r: float, pair_block_size: int
) -> list[tuple[Tensor, Tensor]] | None:
    """Candidate pairs (sorted positions) from a grid of cells of side ``r``: the sources in the cell
    of each target and in the adjacent cells, same graph only. ``None`` where the grid does not apply
    (``r == 0``, more than 3 coordinates, or cell keys that would overflow int64)."""
    dims = x.size(1)
    if not r > 0 or not 1 <= dims <= 3:
        return None
    finite_x, finite_y = torch.isfinite(x).all(dim=-1), torch.isfinite(y).all(dim=-1)  # [N], [M]
    if not bool(finite_x.any()) or not bool(finite_y.any()):
        return [(x.new_zeros(0, dtype=torch.long), x.new_zeros(0, dtype=torch.long))]
    with torch.no_grad():
        cell_x = torch.floor(torch.where(finite_x[:, None], x, 0.0) / r).long()  # [N, F]
        cell_y = torch.floor(torch.where(finite_y[:, None], y, 0.0) / r).long()  # [M, F]
    low = torch.minimum(cell_x[finite_x].min(dim=0).values, cell_y[finite_y].min(dim=0).values) - 1  # [F]
    high = torch.maximum(cell_x[finite_x].max(dim=0).values, cell_y[finite_y].max(dim=0).values) + 1  # [F]
    span = (high - low + 1).tolist()
    num_graphs = int(torch.maximum(batch_x.max(), batch_y.max())) + 1
    stride = [1]
    for size in span[:-1]:
        stride.append(stride[-1] * size)
    if stride[-1] * span[-1] * num_graphs >= 2**62:
        return None
    stride_t = torch.tensor(stride, device=x.device)  # [F]
    cells = stride[-1] * span[-1]

    def key(cell: Tensor, batch: Tensor) -> Tensor:
        return batch * cells + ((cell - low) * stride_t).sum(dim=-1)

    source_key = torch.where(finite_x, key(cell_x, batch_x), -1)  # [N], non-finite sources never match
    source_order = torch.argsort(source_key, stable=True)  # [N]
    sorted_key = source_key[source_order]  # [N]
    offsets = torch.cartesian_prod(*[torch.arange(-1, 2, device=x.device)] * dims).view(-1, dims)  # [3^F, F]
    target_key = key(cell_y[:, None] + offsets, batch_y[:, None])  # [M, 3^F]
    start = torch.searchsorted(sorted_key, target_key)  # [M, 3^F]
    count = (torch.searchsorted(sorted_key, target_key, right=True) - start) * finite_y[:, None]  # [M, 3^F]
    per_target = count.sum(dim=1)  # [M]
    cumulative = torch.cumsum(per_target, 0)  # [M]
    blocks = []
    first = 0
    while first < y.size(0):
        budget = (int(cumulative[first - 1]) if first else 0) + pair_block_size
        stop = min(max(int(torch.searchsorted(cumulative, budget, right=True)), first + 1), y.size(0))
        block_count = count[first:stop].reshape(-1)  # [T * 3^F]
        block_start = start[first:stop].reshape(-1)  # [T * 3^F]
        cell_of_pair = torch.repeat_interleave(torch.arange(block_count.numel(), device=x.device), block_count)
        rank = (
            torch.arange(cell_of_pair.numel(), device=x.device)
            - (torch.cumsum(block_count, 0) - block_count)[cell_of_pair]
        )  # [P] position inside the cell's run of sources
        src = source_order[block_start[cell_of_pair] + rank]  # [P]
        tgt = first + torch.div(cell_of_pair, offsets.size(0), rounding_mode="floor")  # [P]
        blocks.append((src, tgt))
        first = stop
    return blocks


def _pyg_candidates(
    x_sorted: Tensor, y_sorted: Tensor, batch_x: Tensor, batch_y: Tensor, r: float, count_x: Tensor
) -> tuple[Tensor, Tensor]:
    """Candidate pairs from pyg-lib on sorted inputs, with a slightly larger radius and no cap, so
    that the exact rule applied afterwards decides every boundary case."""
    from torch_geometric.nn import radius as pyg_radius

    margin = r * (1 + 1e-5) + 1e-12
    tgt, src = pyg_radius(
        x_sorted,
        y_sorted,
        margin,
        batch_x,
        batch_y,
        max_num_neighbors=max(int(count_x.max()), 1),
        batch_size=count_x.size(0),
    )
    return src, tgt


def _nearest(src: Tensor, tgt: Tensor, dist2: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Keep the ``k`` nearest sources of each target; equal distances prefer the smaller source.
    The kept edges stay in their input order."""
    order = torch.argsort(src, stable=True)
    order = order[torch.argsort(dist2[order], stable=True)]
    order = order[torch.argsort(tgt[order], stable=True)]  # [P] by (target, distance, source)
    tgt_sorted = tgt[order]
    first = torch.ones_like(tgt_sorted, dtype=torch.bool)
    first[1:] = tgt_sorted[1:] != tgt_sorted[:-1]
    group_start = torch.cummax(torch.where(first, torch.arange(first.size(0), device=first.device), 0), 0).values
    rank = torch.arange(first.size(0), device=first.device) - group_start  # [P] rank within target
    kept = torch.zeros_like(first)
    kept[order[rank < k]] = True  # [P] in input order
    return src[kept], tgt[kept]
