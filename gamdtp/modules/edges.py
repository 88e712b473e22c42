"""Sparse edge sets and Mamba orders of the GAMDTP graphs.

Every edge set is built by radius search (:mod:`gamdtp.layers.neighbors`) or by index arithmetic on
the ``[N, H]`` table of (agent, step) pairs; no dense ``N x M`` mask is ever formed, so memory grows
with the number of edges.

Node sets (all flat):

* *pairs* ``p = (n, t)``: agent ``n`` visible at historical step ``t``, in row-major ``(n, t)``
  order (:class:`QueryLayout`). The agent-state nodes of the encoder are exactly the pairs.
* *queries* ``q = p * K + k``: one prediction query per pair and mode ``k``.

All ``edge_index`` tensors are ``[2, E]`` int64, row 0 the source and row 1 the destination.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gamdtp.layers.gam import sequences_from_ids
from gamdtp.layers.neighbors import radius, radius_graph

ORDERS: tuple[str, ...] = ("forward", "reverse", "bidirectional", "neighbourhood")
"""Orders of the Agent and Mode GAMs' Mamba sequences (``GAMDTPConfig.agent_order`` / ``mode_order``):

* ``"forward"``: one sequence per (scene, step, mode), agents nearest the focal agent (or the scene
  centre) first, so rank 0, the focal agent, reads no other agent; one per pair for the modes,
  ``0..K-1``, so mode 0 reads no other mode;
* ``"reverse"``: the same sequences, farthest agent (last mode) first, so the focal agent (mode 0)
  reads all others;
* ``"bidirectional"``: the forward sequences scanned forwards and backwards by two Mamba2 layers,
  averaged (each entry reads the whole sequence);
* ``"neighbourhood"``: one sequence per query, its graph-attention sources in descending distance,
  ending at the query (:func:`gamdtp.layers.neighbourhood_sequences`): each query reads exactly the
  agents (modes) its attention reads, nearest last.

Time stays causal in every case.
"""


@dataclass
class QueryLayout:
    """Which (agent, step) pairs carry prediction queries, and where each pair sits.

    Attributes:
        pair_index: ``[N, H]`` int64, the pair index of ``(n, t)`` or ``-1`` where the agent is not
            visible at step ``t``.
        agent, step, scene: ``[P]`` int64 agent row, historical step and scenario of each pair.
        num_steps: ``H``; num_modes: ``K``; num_scenes: ``B``.
    """

    pair_index: Tensor
    agent: Tensor
    step: Tensor
    scene: Tensor
    num_steps: int
    num_modes: int
    num_scenes: int

    @classmethod
    def from_visibility(cls, visible: Tensor, agent_scene: Tensor, num_modes: int, num_scenes: int) -> QueryLayout:
        """Pairs from ``visible [N, H]`` (bool) and the scenario ``agent_scene [N]`` of each agent."""
        agent, step = visible.nonzero(as_tuple=True)  # [P], [P]
        pair_index = torch.full(visible.shape, -1, dtype=torch.long, device=visible.device)  # [N, H]
        pair_index[agent, step] = torch.arange(agent.numel(), device=visible.device)
        return cls(pair_index, agent, step, agent_scene[agent], visible.size(1), num_modes, num_scenes)

    @property
    def num_pairs(self) -> int:
        return self.agent.numel()  # an int (a symbolic one while exporting)

    @property
    def num_queries(self) -> int:
        return self.num_pairs * self.num_modes

    @property
    def group(self) -> Tensor:
        """``[P]`` the (scenario, step) group of each pair: ``scene * H + t``."""
        return self.scene * self.num_steps + self.step

    def expand(self, values: Tensor) -> Tensor:
        """Repeat per-pair ``values [P, ...]`` over the modes: ``[P * K, ...]`` in query order."""
        return values.repeat_interleave(self.num_modes, dim=0)


def expand_over_modes(edge_index: Tensor, num_modes: int, source_is_query: bool = True) -> Tensor:
    """Turn pair-level edges into query-level edges between the same mode ``k``.

    ``edge_index [2, E]`` has pair indices in row 1 (and in row 0 when ``source_is_query``; otherwise
    row 0 indexes another node set, e.g. lanes or agent states, and is kept). Returns
    ``[2, E * K]`` with destination ``dst * K + k`` (and source ``src * K + k``).
    """
    k = torch.arange(num_modes, device=edge_index.device)  # [K]
    src = edge_index[0].unsqueeze(-1)  # [E, 1]
    src = src * num_modes + k if source_is_query else src.expand(-1, num_modes)  # [E, K]
    dst = edge_index[1].unsqueeze(-1) * num_modes + k  # [E, K]
    return torch.stack([src.reshape(-1), dst.reshape(-1)])  # [2, E * K]


def temporal_pair_edges(layout: QueryLayout, min_offset: int, max_offset: int) -> Tensor:
    """Edges ``(n, t - d) -> (n, t)`` for ``min_offset <= d <= max_offset`` between existing pairs.

    With ``min_offset = 1`` this is the causal historical-prediction graph (a query reads the
    predictions made for the same agent at earlier steps within the window); with ``min_offset = 0``
    it is the agent-history graph (a query reads the agent's own states up to and including ``t``).
    Returns pair-level ``[2, E]``.
    """
    offsets = torch.arange(min_offset, max_offset + 1, device=layout.agent.device)  # [W]
    src_step = layout.step.unsqueeze(-1) - offsets  # [P, W]
    inside = src_step >= 0  # [P, W]
    src = torch.full_like(src_step, -1)  # [P, W]
    agent = layout.agent.unsqueeze(-1).expand_as(src_step)  # [P, W]
    src[inside] = layout.pair_index[agent[inside], src_step[inside]]
    dst = torch.arange(layout.num_pairs, device=src.device).unsqueeze(-1).expand_as(src)  # [P, W]
    keep = src >= 0  # [P, W]
    return torch.stack([src[keep], dst[keep]])  # [2, E]


def mode_edges(num_pairs: int, num_modes: int, device: torch.device | None = None) -> Tensor:
    """Complete graph without self-loops among the ``K`` queries of each pair: ``[2, P*K*(K-1)]``,
    by pair, then source mode, then destination mode."""
    off = [(a, b) for a in range(num_modes) for b in range(num_modes) if a != b]  # K (K - 1) mode pairs
    k_src, k_dst = torch.tensor(off, dtype=torch.long, device=device).view(-1, 2).unbind(1)  # [K (K - 1)] each
    base = torch.arange(num_pairs, device=device).view(-1, 1) * num_modes  # [P, 1]
    return torch.stack([(base + k_src).reshape(-1), (base + k_dst).reshape(-1)])  # [2, E]


@dataclass
class RadiusCandidates:
    """Candidate tables for radius searches whose shapes do not depend on the positions (the form an
    exported graph holds, see :mod:`gamdtp.export`): a search then tests every candidate of a row
    (:func:`candidate_radius`) instead of binning the points into a grid.

    Attributes:
        lanes: ``[B, M_max]`` int64, the visible lanes (indices into the lane nodes) of each scene,
            ascending, ``-1`` padded.
        groups: ``[G, N_max]`` int64, the pairs of each (scene, step) group that has one, ascending,
            ``-1`` padded.
        pair_group: ``[P]`` int64, the row of ``groups`` that holds each pair.
    """

    lanes: Tensor
    groups: Tensor
    pair_group: Tensor

    @classmethod
    def build(cls, layout: QueryLayout, lane_scene: Tensor) -> RadiusCandidates:
        """The tables of the pairs of ``layout`` and of lanes in the scenes ``lane_scene [M']``."""
        lanes = sequences_from_ids(lane_scene)  # [B', M_max] by scene id, lanes ascending
        lane_rows = torch.full((layout.num_scenes, max(lanes.size(1), 1)), -1, dtype=torch.long, device=lanes.device)
        if lanes.numel():
            lane_rows[torch.unique(lane_scene), : lanes.size(1)] = lanes  # [B, M_max], scenes without lanes: -1
        group_id = torch.unique(layout.group, return_inverse=True)[1]  # [P] contiguous group ids
        return cls(lane_rows, sequences_from_ids(group_id), group_id)


def candidate_radius(source: Tensor, target: Tensor, candidates: Tensor, r: float) -> Tensor:
    """Edges ``source i -> target j`` for the candidates ``i`` of each target with
    ``((source_i - target_j) ** 2).sum() < r ** 2`` (the rule of :mod:`gamdtp.layers.neighbors`).

    ``source [S, 2]``, ``target [T, 2]``, ``candidates [T, C]`` int64 source indices per target
    (``-1`` padded). Returns ``[2, E]`` sorted by target, then by candidate column (the order of
    :func:`grouped_radius` where the candidates are ascending)."""
    valid = candidates >= 0  # [T, C]
    padded = torch.cat([source, source.new_zeros(1, source.size(1))])  # [S + 1, 2]: padding reads row S (S may be 0)
    offset = padded[torch.where(valid, candidates, source.size(0))] - target.unsqueeze(1)  # [T, C, 2]
    near = valid & ((offset**2).sum(-1) < r**2)  # [T, C]
    dst, column = near.nonzero(as_tuple=True)  # [E], [E]
    return torch.stack([candidates[dst, column], dst])  # [2, E]


def grouped_radius_graph(position: Tensor, group: Tensor, r: float, max_num_neighbors: int | None = None) -> Tensor:
    """Edges between points of the same ``group`` closer than ``r`` (no self-loops), ``[2, E]``.

    The points are sorted by group before the search (so the search never needs a sorted input)
    and the edges are mapped back to the caller's indices.
    """
    order = torch.argsort(group, stable=True)  # [Q]
    edges = radius_graph(position[order], r, batch=group[order], loop=False, max_num_neighbors=max_num_neighbors)
    return order[edges]  # [2, E]


def grouped_radius(
    source: Tensor,
    source_group: Tensor,
    target: Tensor,
    target_group: Tensor,
    r: float,
    max_num_neighbors: int | None = None,
) -> Tensor:
    """Edges ``source i -> target j`` of the same group with ``||source_i - target_j|| <= r``, ``[2, E]``."""
    src_order = torch.argsort(source_group, stable=True)  # [S]
    dst_order = torch.argsort(target_group, stable=True)  # [T]
    edges = radius(
        source[src_order], target[dst_order], r, source_group[src_order], target_group[dst_order], max_num_neighbors
    )  # [2, E]
    return torch.stack([src_order[edges[0]], dst_order[edges[1]]])  # [2, E]


def temporal_sequences(layout: QueryLayout) -> Tensor:
    """Mamba order along time: one sequence per (agent, mode), steps ascending (causal). ``[N*K', L]``."""
    k = torch.arange(layout.num_modes, device=layout.agent.device)  # [K]
    seq_id = (layout.agent.unsqueeze(-1) * layout.num_modes + k).reshape(-1)  # [Q]
    return sequences_from_ids(seq_id, layout.expand(layout.step))  # [S, L]


def mode_sequences(layout: QueryLayout) -> Tensor:
    """Mamba order along the modes: one sequence ``k = 0..K-1`` per pair. ``[P, K]``."""
    return torch.arange(layout.num_queries, device=layout.agent.device).view(layout.num_pairs, layout.num_modes)


def expand_rows_over_modes(rows: Tensor, num_modes: int) -> Tensor:
    """Pair-level sequence rows ``[P, L]`` (``-1`` padded) -> query-level rows ``[P * K, L]``: row
    ``p * K + k`` holds the same pairs' queries of mode ``k``."""
    k = torch.arange(num_modes, device=rows.device).view(1, -1, 1)  # [1, K, 1]
    queries = rows.unsqueeze(1) * num_modes + k  # [P, K, L]
    return torch.where(rows.unsqueeze(1) >= 0, queries, -1).flatten(0, 1)  # [P * K, L]


def mamba_orders(
    layout: QueryLayout, position: Tensor, focal: Tensor, agent_order: str, mode_order: str
) -> tuple[Tensor | None, Tensor | None]:
    """The Agent and Mode GAMs' Mamba sequences of one forward (see :data:`ORDERS`): ``[S, L]`` each,
    or ``None`` for ``"neighbourhood"`` (built by each stage from its own attention edges).
    ``position [P, 2]`` and ``focal [P]`` of the pairs."""
    for name, order in (("agent_order", agent_order), ("mode_order", mode_order)):
        if order not in ORDERS:
            raise ValueError(f"{name} must be one of {ORDERS}, got {order!r}")
    agents = modes = None
    if agent_order != "neighbourhood":
        rank = distance_rank(layout, position, focal)  # [P]
        agents = agent_sequences(layout, -rank if agent_order == "reverse" else rank)
    if mode_order != "neighbourhood":
        modes = mode_sequences(layout)
        modes = modes.flip(1) if mode_order == "reverse" else modes
    return agents, modes


def agent_sequences(layout: QueryLayout, rank: Tensor) -> Tensor:
    """Mamba order along the agents: one sequence per (scenario, step, mode), agents by ``rank [P]``."""
    k = torch.arange(layout.num_modes, device=layout.agent.device)  # [K]
    seq_id = (layout.group.unsqueeze(-1) * layout.num_modes + k).reshape(-1)  # [Q]
    return sequences_from_ids(seq_id, layout.expand(rank))  # [S, L]


def reference_points(layout: QueryLayout, position: Tensor, focal: Tensor) -> Tensor:
    """Per (scenario, step) group: the focal agent's position, or the mean of the visible agents.

    ``position [P, 2]`` of the pairs, ``focal [P]`` bool. Uses only step-``t`` states, so the order
    it induces at step ``t`` is causal. Returns ``[B * H, 2]`` (groups without a pair get 0).
    """
    num_groups = layout.num_scenes * layout.num_steps
    group = layout.group  # [P]
    ones = torch.ones_like(position[:, 0])  # [P]
    count = torch.zeros(num_groups, dtype=position.dtype, device=position.device).index_add_(0, group, ones)  # [G]
    total = torch.zeros(num_groups, 2, dtype=position.dtype, device=position.device).index_add_(
        0, group, position
    )  # [G, 2]
    focal_w = focal.to(position.dtype)  # [P]
    focal_count = torch.zeros_like(count).index_add_(0, group, focal_w)  # [G]
    focal_total = torch.zeros_like(total).index_add_(0, group, position * focal_w.unsqueeze(-1))  # [G, 2]
    mean = total / count.clamp(min=1).unsqueeze(-1)  # [G, 2]
    focal_mean = focal_total / focal_count.clamp(min=1).unsqueeze(-1)  # [G, 2]
    return torch.where((focal_count > 0).unsqueeze(-1), focal_mean, mean)  # [G, 2]


def distance_rank(layout: QueryLayout, position: Tensor, focal: Tensor) -> Tensor:
    """Rank ``[P]`` of each pair within its (scenario, step) group by distance to the reference point.

    Rank 0 is the closest agent (the focal agent itself where there is one). Ties keep the agents'
    row order.
    """
    reference = reference_points(layout, position, focal)  # [G, 2]
    distance = torch.linalg.vector_norm(position - reference[layout.group], dim=-1)  # [P]
    by_distance = torch.argsort(distance, stable=True)  # [P]
    order = by_distance[torch.argsort(layout.group[by_distance], stable=True)]  # [P] sorted by (group, distance)
    group_sorted = layout.group[order]  # [P]
    first = torch.searchsorted(group_sorted, group_sorted)  # [P] start of each run
    rank = torch.empty_like(order)  # [P]
    rank[order] = torch.arange(order.numel(), device=order.device) - first
    return rank


def _compose(first: Tensor, second: Tensor, num_nodes: int) -> Tensor:
    """Unique edges ``a -> c`` with ``a -> b`` in ``first`` and ``b -> c`` in ``second`` (a sparse join)."""
    order = torch.argsort(first[1])  # [E1]
    first_src, first_dst = first[0][order], first[1][order]  # [E1], sorted by destination
    start = torch.searchsorted(first_dst, second[0])  # [E2]
    count = torch.searchsorted(first_dst, second[0], right=True) - start  # [E2]
    row = torch.repeat_interleave(torch.arange(second.size(1), device=second.device), count)  # [J]
    within = torch.arange(row.numel(), device=row.device) - torch.repeat_interleave(
        torch.cumsum(count, 0) - count, count
    )
    key = torch.unique(first_src[start[row] + within] * num_nodes + second[1][row])  # [E]
    return torch.stack([key // num_nodes, key % num_nodes])  # [2, E]


def lane_relation_edges(relations: list[Tensor], num_lanes: int, hops: list[int]) -> tuple[Tensor, Tensor, Tensor]:
    """Multi-hop lane-lane edges: relation ``r`` repeated up to ``hops[r]`` times.

    ``relations`` are 1-hop ``[2, E_r]`` edge sets (e.g. left, right, predecessor, successor, where
    the source is the left neighbour / ... of the target). The ``h``-hop edges of a relation are
    the sparse ``h``-th power of its adjacency; an edge reachable with several hop counts keeps the
    smallest, self-loops are dropped. Returns ``edge_index [2, E]``, ``relation [E]`` and ``hop [E]``.
    """
    edge_parts, relation_parts, hop_parts = [], [], []
    for r, (base, max_hops) in enumerate(zip(relations, hops)):
        seen = torch.zeros(0, dtype=torch.long, device=base.device)
        current = base
        for hop in range(1, max_hops + 1):
            if current.size(1) == 0:
                break
            if hop > 1:
                current = _compose(base, current, num_lanes)  # [2, E]
            key = current[0] * num_lanes + current[1]  # [E]
            new = (current[0] != current[1]) & ~torch.isin(key, seen)  # [E]
            seen = torch.cat([seen, key[new]])
            edge_parts.append(current[:, new])
            relation_parts.append(torch.full((int(new.sum()),), r, dtype=torch.long, device=base.device))
            hop_parts.append(torch.full((int(new.sum()),), hop, dtype=torch.long, device=base.device))
    if not edge_parts:
        device = relations[0].device if relations else None
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return torch.zeros(2, 0, dtype=torch.long, device=device), empty, empty
    return torch.cat(edge_parts, dim=1), torch.cat(relation_parts), torch.cat(hop_parts)
