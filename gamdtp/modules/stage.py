"""One prediction stage (used twice, with separate weights: proposal and refinement).

A stage turns initial query embeddings ``[Q, D]`` and the queries' poses into refined embeddings
and a trajectory per query expressed *in the query's own frame*:

1. context: agent history -> queries (each query reads its agent's states ``t - W_h .. t``) plus
   lanes -> queries (lanes within ``lane_radius`` of the query position); both GAM layers start
   from the same initial embeddings and their outputs are summed, as in HPNet;
2. :class:`~gamdtp.modules.backbone.GAMBackbone` over the agent / historical / mode graphs;
3. a two-layer MLP head to ``F x 2`` coordinates.

The proposal stage's queries sit at the agents' poses at ``t`` (the same for all modes, so radius
searches run once per pair and are shared over the modes); the refinement stage's queries sit at
each proposal's anchor (one pose per mode). Edge geometry is always relative to the destination
query's pose, so both stages are query-centric.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from gamdtp.layers.gam import GAMLayer
from gamdtp.modules.backbone import BackboneGraphs, GAMBackbone, Relation
from gamdtp.modules.edges import (
    QueryLayout,
    expand_over_modes,
    grouped_radius,
    grouped_radius_graph,
    mode_edges,
)
from gamdtp.modules.embeddings import RelativeEdgeEncoder, TwoLayerMLP
from gamdtp.modules.geometry import relative_pose


@dataclass
class StageContext:
    """Everything a stage reads besides its queries; built once per forward by the network.

    Shapes: ``P`` (agent, step) pairs = agent-state nodes, ``M`` lanes, ``Q = P * K`` queries.
    """

    layout: QueryLayout
    state_embedding: Tensor  # [P, D]
    state_position: Tensor  # [P, 2]
    state_heading: Tensor  # [P]
    state_time: Tensor  # [P] seconds
    lane_embedding: Tensor  # [M', D] (visible lanes only)
    lane_position: Tensor  # [M', 2]
    lane_heading: Tensor  # [M']
    lane_scene: Tensor  # [M']
    history_edges: Tensor  # [2, E] pair-level state (n, t') -> pair (n, t), 0 <= t - t' <= W_h
    historical_edges: Tensor  # [2, E] pair-level (n, t') -> (n, t), 0 < t - t' <= W_p
    temporal_sequences: Tensor  # [S, L] queries along time per (n, k)
    agent_sequences: Tensor  # [S, L] queries along agents per (scene, t, k)
    mode_sequences: Tensor  # [P, K]


@dataclass
class QueryPoses:
    """Pose of each query ``[Q, 2]``, ``[Q]``; ``shared_over_modes`` when all K modes of a pair coincide."""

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
    ) -> None:
        super().__init__()
        self.num_future_steps = num_future_steps
        self.lane_radius = lane_radius
        self.agent_radius = agent_radius
        self.max_num_neighbors = max_num_neighbors
        gam = dict(num_heads=num_heads, edge_dim=hidden_dim, dropout=dropout, fusion=fusion, mamba_kwargs=mamba_kwargs)
        self.history_gam = GAMLayer(hidden_dim, bipartite=True, **gam)
        self.lane_gam = GAMLayer(hidden_dim, bipartite=True, **gam)
        self.history_edge_encoder = RelativeEdgeEncoder(hidden_dim, extra_dim=1)
        self.lane_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.agent_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.historical_edge_encoder = RelativeEdgeEncoder(hidden_dim, extra_dim=1)
        self.mode_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.backbone = GAMBackbone(hidden_dim, num_heads, num_rep, fusion, dropout, num_mamba_layers, mamba_kwargs)
        self.trajectory_head = TwoLayerMLP(hidden_dim, hidden_dim, num_future_steps * 2)

    def forward(self, queries: Tensor, poses: QueryPoses, context: StageContext) -> tuple[Tensor, Tensor]:
        """``queries [Q, D]`` -> (embeddings ``[Q, D]``, trajectories ``[Q, F, 2]`` in each query's frame)."""
        x = self._encode_context(queries, poses, context)  # [Q, D]
        x = self.backbone(x, self._backbone_graphs(poses, context))  # [Q, D]
        return x, self.trajectory_head(x).view(-1, self.num_future_steps, 2)

    def _encode_context(self, queries: Tensor, poses: QueryPoses, ctx: StageContext) -> Tensor:
        k = ctx.layout.num_modes
        history = expand_over_modes(ctx.history_edges, k, source_is_query=False)  # [2, E_h]
        src, dst = history
        geometry = relative_pose(ctx.state_position[src], ctx.state_heading[src], poses.position[dst], poses.heading[dst])
        delta_t = (ctx.state_time[src] - ctx.state_time[dst // k]).unsqueeze(-1)  # [E_h, 1]
        x_history = self.history_gam(
            queries, history, sequences=ctx.temporal_sequences,
            edge_attr=self.history_edge_encoder(geometry, delta_t), x_src=ctx.state_embedding,
        )  # [Q, D]
        lanes = self._lane_edges(poses, ctx)  # [2, E_l]
        src, dst = lanes
        geometry = relative_pose(ctx.lane_position[src], ctx.lane_heading[src], poses.position[dst], poses.heading[dst])
        x_lane = self.lane_gam(
            queries, lanes, sequences=ctx.temporal_sequences,
            edge_attr=self.lane_edge_encoder(geometry), x_src=ctx.lane_embedding,
        )  # [Q, D]
        return x_history + x_lane

    def _lane_edges(self, poses: QueryPoses, ctx: StageContext) -> Tensor:
        layout, r = ctx.layout, self.lane_radius
        if poses.shared_over_modes:
            pair_position = poses.position[:: layout.num_modes]  # [P, 2]
            edges = grouped_radius(ctx.lane_position, ctx.lane_scene, pair_position, layout.scene, r, self.max_num_neighbors)
            return expand_over_modes(edges, layout.num_modes, source_is_query=False)
        return grouped_radius(
            ctx.lane_position, ctx.lane_scene, poses.position, layout.expand(layout.scene), r, self.max_num_neighbors
        )

    def _agent_edges(self, poses: QueryPoses, layout: QueryLayout) -> Tensor:
        k = layout.num_modes
        if poses.shared_over_modes:
            edges = grouped_radius_graph(poses.position[::k], layout.group, self.agent_radius, self.max_num_neighbors)
            return expand_over_modes(edges, k)
        modes = torch.arange(layout.num_queries, device=poses.position.device) % k  # [Q]
        group = layout.expand(layout.group) * k + modes  # [Q] (scene, t, k)
        return grouped_radius_graph(poses.position, group, self.agent_radius, self.max_num_neighbors)

    def _backbone_graphs(self, poses: QueryPoses, ctx: StageContext) -> BackboneGraphs:
        layout = ctx.layout
        time = layout.expand(ctx.state_time)  # [Q]

        def relation(edge_index: Tensor, encoder: RelativeEdgeEncoder, sequences: Tensor, timed: bool) -> Relation:
            src, dst = edge_index
            geometry = relative_pose(poses.position[src], poses.heading[src], poses.position[dst], poses.heading[dst])
            extra = (time[src] - time[dst]).unsqueeze(-1) if timed else None  # [E, 1]
            return Relation(edge_index, encoder(geometry, extra), sequences)

        historical = expand_over_modes(ctx.historical_edges, layout.num_modes)  # [2, E]
        return BackboneGraphs(
            agent=relation(self._agent_edges(poses, layout), self.agent_edge_encoder, ctx.agent_sequences, False),
            historical=relation(historical, self.historical_edge_encoder, ctx.temporal_sequences, True),
            mode=relation(
                mode_edges(layout.num_pairs, layout.num_modes, poses.position.device),
                self.mode_edge_encoder, ctx.mode_sequences, False,
            ),
        )
