"""Map encoder: lane-piece embeddings -> lanes, then lanes -> lanes over multi-hop relations.

As HPNet's map encoder, with one attention layer each: pieces (boundary/centerline segments) are
aggregated into their lane, and each lane attends to its left/right neighbours (1 hop) and to its
predecessors/successors up to ``lane_hops`` hops. Edge features: :func:`relative_pose` of the
source in the target lane's frame, plus the hop count and a one-hot of the relation. The map has
no natural sequence order, so its layers are attention-only GAM layers (``fusion="attention"``:
pre-norm residual attention + feed-forward); the GAM fusion is used where the model has an axis.
Occluded lanes (``lane.visible_mask`` false) send no message.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

from datamodules.graph import LANE_RELATIONS
from datamodules.scenario import LANE_TYPES, POLYLINE_SIDES, TURN_DIRECTIONS
from gamdtp.layers.gam import GAMLayer
from gamdtp.modules.edges import lane_relation_edges
from gamdtp.modules.embeddings import LaneEncoder, LanePieceEncoder, RelativeEdgeEncoder
from gamdtp.modules.geometry import relative_pose


class MapEncoder(nn.Module):
    """Lane embeddings ``[M, D]`` from the ``lane`` and ``lane_piece`` stores of a scenario batch."""

    def __init__(self, hidden_dim: int, num_heads: int, dropout: float, lane_hops: int = 4) -> None:
        super().__init__()
        self.lane_hops = lane_hops
        self.lane_encoder = LaneEncoder(hidden_dim, (len(LANE_TYPES), 2, len(TURN_DIRECTIONS), 2))
        self.piece_encoder = LanePieceEncoder(hidden_dim, len(POLYLINE_SIDES))
        self.piece_edge_encoder = RelativeEdgeEncoder(hidden_dim)
        self.lane_edge_encoder = RelativeEdgeEncoder(hidden_dim, extra_dim=1 + len(LANE_RELATIONS))
        kwargs = {"num_heads": num_heads, "edge_dim": hidden_dim, "dropout": dropout, "fusion": "attention"}
        self.piece_to_lane = GAMLayer(hidden_dim, bipartite=True, **kwargs)
        self.lane_to_lane = GAMLayer(hidden_dim, **kwargs)

    def forward(self, data: HeteroData) -> Tensor:
        return self.embed(
            data["lane"],
            data["lane_piece"],
            data["lane_piece", "to", "lane"].edge_index,
            lane_edges(data, self.lane_hops),
        )  # [M, D]

    def embed(
        self, lane: Any, piece: Any, piece_edge_index: Tensor, lane_graph: tuple[Tensor, Tensor, Tensor]
    ) -> Tensor:
        """The lane embeddings ``[M, D]`` from the ``lane`` and ``lane_piece`` stores (any objects with their
        attributes), the piece -> lane edges ``[2, E_p]`` and the lane -> lane edges of :func:`lane_edges`
        (no step here depends on the values of the edges, so an exported graph holds it)."""
        x_lane = self.lane_encoder(
            lane.length, [lane.type, lane.is_intersection, lane.turn_direction, lane.traffic_control]
        )  # [M, D]
        x_piece = self.piece_encoder(piece.length, piece.side)  # [S, D]
        src, dst = piece_edge_index
        geometry = relative_pose(
            piece.position[src], piece.heading[src], lane.position[dst], lane.heading[dst]
        )  # [E, 3]
        x_lane = self.piece_to_lane(
            x_lane, piece_edge_index, edge_attr=self.piece_edge_encoder(geometry), x_src=x_piece
        )  # [M, D]
        edge_index, relation, hop = lane_graph
        src, dst = edge_index
        geometry = relative_pose(lane.position[src], lane.heading[src], lane.position[dst], lane.heading[dst])  # [E, 3]
        one_hot = torch.nn.functional.one_hot(relation, len(LANE_RELATIONS)).to(geometry.dtype)  # [E, R]
        extra = torch.cat([hop.to(geometry.dtype).unsqueeze(-1), one_hot], dim=-1)  # [E, 1 + R]
        return self.lane_to_lane(x_lane, edge_index, edge_attr=self.lane_edge_encoder(geometry, extra))  # [M, D]


def lane_edges(data: HeteroData, lane_hops: int) -> tuple[Tensor, Tensor, Tensor]:
    """The lane -> lane edges ``[2, E]`` of the scenario's relations (left / right neighbours 1 hop,
    predecessors / successors up to ``lane_hops`` hops), with the relation ``[E]`` and hop count ``[E]``
    of each; occluded source lanes dropped."""
    lane = data["lane"]
    relations = [data["lane", name, "lane"].edge_index for name in LANE_RELATIONS]
    hops = [1, 1, lane_hops, lane_hops]
    edge_index, relation, hop = lane_relation_edges(relations, lane.num_nodes, hops)
    if "visible_mask" in lane:
        keep = lane.visible_mask[edge_index[0]]  # [E]
        edge_index, relation, hop = edge_index[:, keep], relation[keep], hop[keep]
    return edge_index, relation, hop
