r"""One prediction stage (used twice, with separate weights: proposal and refinement).

A stage turns initial query embeddings ``[Q, D]`` (one query per agent ``n``, historical step ``t``
and mode ``k``) and the queries' poses into refined embeddings and a trajectory per query expressed
*in the query's own frame*. Against the paper's Method section (HPNet Backbone, Graph Attention Mamba
Module) and HPNet's backbone:

1. **context** (:meth:`PredictionStage._encode_context`): the prediction embeddings
   :math:`P_{t,n,k} = HP(E_m, E_e, E_a^{t,n})` the paper's backbone starts from, "the process
   method in HPNet". As in HPNet, two bipartite layers read from the same initial query embeddings
   and their outputs are summed: the **history GAM** (agent history -> queries: each query reads its
   agent's state embeddings :math:`E_a` of eq. 3 at ``t - W_h .. t``; HPNet's temporal attention)
   and the **lane GAM** (lanes -> queries: the lane embeddings :math:`E_m` of eq. 4 within
   ``lane_radius`` of the query position; HPNet's lane attention). HPNet uses plain graph attention
   here; this implementation uses GAM layers (eq. 5-8) whose Mamba branch runs along time, causally
   (the paper names the GAM module only for the backbone).
2. **backbone** (:class:`~gamdtp.modules.backbone.GAMBackbone`): ``N_rep`` x [**Agent GAM** ->
   **Historical Prediction GAM** -> **Mode GAM**], each a GAM layer (eq. 5-8: Mamba2 branch eq. 5,
   graph attention eq. 6, gate eq. 7-8), then the Mamba block (section "HPNet Backbone").
3. **trajectory head**: a two-layer MLP (HPNet's ``MLP(D -> F * 2)``) to the ``F x 2`` coordinates
   of each query, the trajectory :math:`L_{0,n,k} = \{l_{1,n,k}, \dots, l_{F,n,k}\}` of eq. 2 (here
   at every historical step ``t``, as in HPNet): the proposal :math:`p` in the proposal stage, the
   offset :math:`\Delta p` in the refinement stage (:math:`p_{out} = p + \Delta p`, Algorithm 1).

Every edge carries the embedding :math:`E_e = MLP(d_e, \phi_e, \psi_e, \delta_e)` of its relative
pose (section "HPNet Backbone"; :class:`~gamdtp.modules.embeddings.RelativeEdgeEncoder`), with the
time difference :math:`\delta_e` on the temporal edges (history, historical prediction) only.

The proposal stage's queries sit at the agents' poses at ``t`` (the same for all modes, so radius
searches run once per pair and are shared over the modes); the refinement stage's queries sit at
each proposal's anchor (one pose per mode), so its lane and agent graphs are searched around the
anchors. Edge geometry is always relative to the destination query's pose, so both stages are
query-centric. Time differences on temporal edges are those of the observed steps
(``timestamps[t'] - timestamps[t]``) in both stages. The Mamba orders (time per (agent, mode),
agents by distance to the focal agent at ``t``, modes per pair; :data:`~gamdtp.modules.edges.ORDERS`)
come from the :class:`StageContext` and are the same for both stages, except the per-query
``"neighbourhood"`` orders, which each stage builds from its own agent and mode edges.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from gamdtp.layers.gam import GAMLayer, SequenceLayout, neighbourhood_sequences
from gamdtp.modules.backbone import BackboneGraphs, GAMBackbone, Relation
from gamdtp.modules.edges import (
    QueryLayout,
    RadiusCandidates,
    candidate_radius,
    expand_over_modes,
    expand_rows_over_modes,
    grouped_radius,
    grouped_radius_graph,
    mode_edges,
)
from gamdtp.modules.embeddings import RelativeEdgeEncoder, TwoLayerMLP
from gamdtp.modules.geometry import relative_pose
from gamdtp.modules.memory import StreamMemory


class TimedPoses(NamedTuple):
    """Poses and times of ``R`` nodes (agent-state pairs, or the query rows of :class:`QueryPoses`)."""

    position: Tensor  # [R, 2]
    heading: Tensor  # [R]
    time: Tensor  # [R] seconds


class AgentStates(NamedTuple):
    """The agent states the history GAM reads: their embeddings :math:`E_a` (eq. 3), poses and times."""

    embedding: Tensor  # [S, D]
    position: Tensor  # [S, 2]
    heading: Tensor  # [S]
    time: Tensor  # [S] seconds


class LaneNodes(NamedTuple):
    """The visible lanes the lane GAM reads: their embeddings :math:`E_m` (eq. 4, then the map encoder),
    poses and scenes (:meth:`GAMDTP.encode_map <gamdtp.network.GAMDTP.encode_map>`'s four tensors)."""

    embedding: Tensor  # [M', D]
    position: Tensor  # [M', 2]
    heading: Tensor  # [M']
    scene: Tensor  # [M'] int64


@dataclass
class StageContext:
    """Everything a stage reads besides its queries; built once per forward (full pass) or per frame
    (streaming) by :meth:`GAMDTP.stage_context <gamdtp.network.GAMDTP.stage_context>`.

    Shapes: ``P`` (agent, step) pairs, ``S`` agent states (``S = P``, the pairs themselves, in a full
    pass; streaming: those of the last ``W_h`` frames, oldest first, then the current pairs), ``M'``
    visible lanes, ``Q = P * K`` queries.
    """

    layout: QueryLayout
    pairs: TimedPoses  # [P] the agent's pose and time at the pair's step (the proposal queries' poses)
    states: AgentStates  # [S] the sources of the history edges
    lanes: LaneNodes  # [M'] the sources of the lane edges
    history_edges: Tensor  # [2, E] state (n, t') -> pair (n, t), 0 <= t - t' <= W_h
    historical_edges: Tensor  # [2, E] pair-level (n, t') -> (n, t), 0 < t - t' <= W_p (streaming: the
    # source indexes the pairs of the cached earlier frames, oldest first, then the current pairs)
    # the Mamba orders over the Q queries, each with its SequenceLayout (built once, shared by every layer):
    temporal_sequences: SequenceLayout  # [N' * K, L] queries along time, a row per (n, k) with a pair (streaming:
    # [Q, 1])
    agent_sequences: SequenceLayout | None  # [G * K, L] queries along agents, a row per (scene, t, k) with a pair;
    # None: per-query neighbourhoods
    mode_sequences: SequenceLayout | None  # [P, K] queries along modes, a row per pair; None: per-query neighbourhoods
    candidates: RadiusCandidates | None = None  # the radius searches test these tables (exported graphs); None: grid


@dataclass
class QueryPoses:
    """Poses of the queries, ``position [R, 2]`` and ``heading [R]``.

    With ``shared_over_modes`` (proposal: all K modes of a pair sit at the agent's pose) there is one
    row per pair (``R = P``) and every edge set is searched and encoded once per pair, then repeated
    over the modes; otherwise one row per query (``R = Q``).
    """

    position: Tensor
    heading: Tensor
    shared_over_modes: bool


class PredictionStage(nn.Module):
    """Context GAMs + :class:`GAMBackbone` + trajectory head; see the module docstring.

    Args:
        hidden_dim, num_heads, dropout, fusion: as :class:`~gamdtp.layers.gam.GAMLayer`.
        num_future_steps: ``F``.
        num_rep: ``N_rep`` repetitions of the backbone's three GAM modules.
        num_mamba_layers: depth of the final Mamba block.
        lane_radius, agent_radius: radii of the lane -> query and agent -> agent graphs (m).
        max_num_neighbors: optional cap per destination for both radius searches.
        mamba_kwargs: forwarded to every Mamba2 layer.
        agent_order, mode_order: the Agent / Mode GAMs' Mamba orders (:data:`~gamdtp.modules.edges.ORDERS`).
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        num_future_steps: int,
        num_rep: int,
        fusion: str,
        dropout: float,
        num_mamba_layers: int,
        lane_radius: float,
        agent_radius: float,
        max_num_neighbors: int | None = None,
        mamba_kwargs: dict[str, Any] | None = None,
        gam_residual: str = "paper",
        agent_order: str = "forward",
        mode_order: str = "forward",
    ) -> None:
        super().__init__()
        self.num_future_steps = num_future_steps
        self.agent_order, self.mode_order = agent_order, mode_order
        self.lane_radius = lane_radius
        self.agent_radius = agent_radius
        self.max_num_neighbors = max_num_neighbors
        gam = {
            "num_heads": num_heads,
            "edge_dim": hidden_dim,
            "dropout": dropout,
            "fusion": fusion,
            "mamba_kwargs": mamba_kwargs,
            "residual": gam_residual,
        }
        self.history_gam = GAMLayer(hidden_dim, bipartite=True, **gam)
        self.lane_gam = GAMLayer(hidden_dim, bipartite=True, **gam)
        self.history_edge_encoder = RelativeEdgeEncoder(hidden_dim, extra_dim=1)
        self.lane_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.agent_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.historical_edge_encoder = RelativeEdgeEncoder(hidden_dim, extra_dim=1)
        self.mode_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.backbone = GAMBackbone(
            hidden_dim=hidden_dim,
            num_heads=num_heads,
            num_rep=num_rep,
            fusion=fusion,
            dropout=dropout,
            num_mamba_layers=num_mamba_layers,
            mamba_kwargs=mamba_kwargs,
            residual=gam_residual,
            agent_order=agent_order,
            mode_order=mode_order,
        )
        self.trajectory_head = TwoLayerMLP(hidden_dim, hidden_dim, num_future_steps * 2)

    def forward(
        self, queries: Tensor, poses: QueryPoses, context: StageContext, memory: StreamMemory | None = None
    ) -> tuple[Tensor, Tensor]:
        """``queries [Q, D]`` -> (embeddings ``[Q, D]``, trajectories ``[Q, F, 2]`` in each query's frame).

        ``memory``: streaming inference of one frame (see :mod:`gamdtp.modules.memory`)."""
        x = self._encode_context(queries, poses, context, memory)  # [Q, D] P_{t,n,k}
        x = self.backbone(x, self._backbone_graphs(poses, context, memory), memory)  # [Q, D] N_rep x 3 GAMs
        return x, self.trajectory_head(x).view(-1, self.num_future_steps, 2)  # eq. 2: l_1 .. l_F

    def _encode_context(
        self, queries: Tensor, poses: QueryPoses, ctx: StageContext, memory: StreamMemory | None
    ) -> Tensor:
        """The history GAM and the lane GAM from the same ``queries [Q, D]``, summed: ``[Q, D]``, the
        paper's :math:`P_{t,n,k} = HP(E_m, E_e, E_a^{t,n})` (HPNet's temporal + lane attention)."""
        rows = _Rows(poses, ctx.layout)
        history = rows.from_pair_edges(ctx.history_edges, source_is_row=False)  # [2, E]
        src, dst = history
        geometry = relative_pose(
            ctx.states.position[src], ctx.states.heading[src], poses.position[dst], poses.heading[dst]
        )
        delta_t = (ctx.states.time[src] - rows.from_pairs(ctx.pairs.time)[dst]).unsqueeze(-1)  # [E, 1] delta_e
        history = rows.relation(
            history, self.history_edge_encoder(geometry, delta_t), ctx.temporal_sequences, source_is_row=False
        )
        lanes = rows.lane_edges(ctx, poses, self.lane_radius, self.max_num_neighbors)  # [2, E]
        src, dst = lanes
        geometry = relative_pose(
            ctx.lanes.position[src], ctx.lanes.heading[src], poses.position[dst], poses.heading[dst]
        )
        lanes = rows.relation(lanes, self.lane_edge_encoder(geometry), ctx.temporal_sequences, source_is_row=False)
        x_history = history.attend(self.history_gam, queries, memory, key="history", x_src=ctx.states.embedding)
        x_lane = lanes.attend(self.lane_gam, queries, memory, key="lane", x_src=ctx.lanes.embedding)  # [Q, D]
        return x_history + x_lane

    def _backbone_graphs(self, poses: QueryPoses, ctx: StageContext, memory: StreamMemory | None) -> BackboneGraphs:
        """The edges, edge embeddings :math:`E_e` and Mamba orders of the Agent, Historical Prediction
        and Mode GAMs (see :mod:`gamdtp.modules.backbone`)."""
        rows, layout = _Rows(poses, ctx.layout), ctx.layout
        current = TimedPoses(poses.position, poses.heading, rows.from_pairs(ctx.pairs.time))  # [R]
        earlier = current  # rows the historical edges read: these rows, or (streaming) the cached ones first
        if memory is not None:
            earlier = TimedPoses(*(memory.with_history(f"rows.{name}", v) for name, v in current._asdict().items()))

        def relation(
            edge_index: Tensor,
            encoder: RelativeEdgeEncoder,
            sequences: SequenceLayout | None,
            *,
            source: TimedPoses,
            timed: bool,
        ) -> Relation:
            """Row-level ``edge_index [2, E]`` from the ``source`` rows to the current rows with their edge
            embeddings ``E_e`` (``timed``: with the time difference ``delta_e`` among the features)."""
            src, dst = edge_index
            geometry = relative_pose(source.position[src], source.heading[src], poses.position[dst], poses.heading[dst])
            extra = (source.time[src] - current.time[dst]).unsqueeze(-1) if timed else None  # [E, 1]
            return rows.relation(edge_index, encoder(geometry, extra), sequences)

        agent = rows.agent_edges(
            ctx, poses, self.agent_radius, self.max_num_neighbors
        )  # [2, E] (n', t, k) -> (n, t, k)
        historical = rows.from_pair_edges(ctx.historical_edges)  # [2, E] (n, t', k) -> (n, t, k)
        modes = mode_edges(layout.num_pairs, layout.num_modes, poses.position.device)  # [2, E] (n, t, k') -> (n, t, k)
        src, dst = modes
        mode_position, mode_heading = rows.to_queries(poses.position), rows.to_queries(poses.heading)  # [Q, 2], [Q]
        geometry = relative_pose(mode_position[src], mode_heading[src], mode_position[dst], mode_heading[dst])
        agent_relation = relation(agent, self.agent_edge_encoder, ctx.agent_sequences, source=current, timed=False)
        mode_relation = Relation(modes, self.mode_edge_encoder(geometry), ctx.mode_sequences)
        if self.agent_order == "neighbourhood":
            distance = torch.linalg.vector_norm(poses.position[agent[0]] - poses.position[agent[1]], dim=-1)  # [E]
            agent_rows = neighbourhood_sequences(agent, distance, poses.position.size(0))  # [R, L]
            agent_relation.sequences = SequenceLayout(rows.rows_to_queries(agent_rows), layout.num_queries, "last")
            agent_relation.readout = "last"  # [Q, L] rows
        if self.mode_order == "neighbourhood":
            distance = torch.linalg.vector_norm(mode_position[src] - mode_position[dst], dim=-1)  # [E]
            mode_rows = neighbourhood_sequences(modes, distance, layout.num_queries)  # [Q, K]
            mode_relation.sequences = SequenceLayout(mode_rows, layout.num_queries, "last")
            mode_relation.readout = "last"
        historical_relation = relation(
            historical, self.historical_edge_encoder, ctx.temporal_sequences, source=earlier, timed=True
        )
        return BackboneGraphs(agent=agent_relation, historical=historical_relation, mode=mode_relation)


class _Rows:
    """Per-row (pair or query, see :class:`QueryPoses`) scene, group and time, and the query-level
    :class:`Relation` of row-level edges."""

    def __init__(self, poses: QueryPoses, layout: QueryLayout) -> None:
        self.shared = poses.shared_over_modes
        self.layout = layout
        self.k = layout.num_modes
        if self.shared:
            self.scene, self.group = layout.scene, layout.group  # [P]
        else:
            modes = torch.arange(layout.num_queries, device=layout.scene.device) % self.k  # [Q]
            self.scene = layout.expand(layout.scene)  # [Q]
            self.group = layout.expand(layout.group) * self.k + modes  # [Q] (scene, t, k)

    def lane_edges(self, ctx: StageContext, poses: QueryPoses, r: float, max_num_neighbors: int | None) -> Tensor:
        """Lane -> row edges ``[2, E]``: the lanes of the row's scene within ``r`` of the row's position."""
        if ctx.candidates is None:
            return grouped_radius(ctx.lanes.position, ctx.lanes.scene, poses.position, self.scene, r, max_num_neighbors)
        _no_cap_with_candidates(max_num_neighbors)
        return candidate_radius(ctx.lanes.position, poses.position, ctx.candidates.lanes[self.scene], r)

    def agent_edges(self, ctx: StageContext, poses: QueryPoses, r: float, max_num_neighbors: int | None) -> Tensor:
        """Row -> row edges ``[2, E]`` within each (scene, step[, mode]) group closer than ``r``, no self-loops."""
        if ctx.candidates is None:
            return grouped_radius_graph(poses.position, self.group, r, max_num_neighbors)
        _no_cap_with_candidates(max_num_neighbors)
        table = ctx.candidates.groups[ctx.candidates.pair_group]  # [P, N_max] the pairs of each pair's group
        if not self.shared:
            table = expand_rows_over_modes(table, self.k)  # [Q, N_max] the same mode's queries
        own = torch.arange(table.size(0), device=table.device).unsqueeze(-1)  # [R, 1]
        return candidate_radius(poses.position, poses.position, torch.where(table == own, -1, table), r)

    def from_pairs(self, values: Tensor) -> Tensor:
        """Per-pair ``values [P, ...]`` at row level ``[R, ...]``."""
        return values if self.shared else self.layout.expand(values)

    def to_queries(self, values: Tensor) -> Tensor:
        """Per-row ``values [R, ...]`` at query level ``[Q, ...]``."""
        return self.layout.expand(values) if self.shared else values

    def rows_to_queries(self, sequences: Tensor) -> Tensor:
        """Sequence rows over rows ``[R, L]`` as rows over queries ``[Q, L]`` (one per mode when rows
        are pairs)."""
        return expand_rows_over_modes(sequences, self.k) if self.shared else sequences

    def from_pair_edges(self, edge_index: Tensor, *, source_is_row: bool = True) -> Tensor:
        """Pair-level edges ``[2, E]`` at row level (expanded over the modes when rows are queries)."""
        return edge_index if self.shared else expand_over_modes(edge_index, self.k, source_is_query=source_is_row)

    def relation(
        self, edge_index: Tensor, edge_attr: Tensor, sequences: SequenceLayout | None, *, source_is_row: bool = True
    ) -> Relation:
        """Row-level edges and attributes as a relation between queries: when rows are pairs, the
        edges are shared by the ``K`` mode queries of each pair (``group_size = K``), which gives
        the same attention as repeating them over the modes at a ``K``-th of the edge work."""
        if not self.shared:
            return Relation(edge_index, edge_attr, sequences)
        return Relation(edge_index, edge_attr, sequences, group_size=self.k, grouped_source=source_is_row)


def _no_cap_with_candidates(max_num_neighbors: int | None) -> None:
    if max_num_neighbors is not None:
        raise ValueError("max_num_neighbors is not supported with RadiusCandidates (exported graphs); set it to None")
