"""``prepare``: a :class:`~datamodules.graph.ScenarioData` (or a batch of them) as the plain tensors of an
exported GAMDTP graph.

Everything that depends on the *values* of the data, and so cannot be one traced graph for all
scenes, happens here, in plain PyTorch: which (agent, step) pairs carry queries, the multi-hop lane
graph, the temporal edges, the Mamba orders and their :class:`~gamdtp.layers.gam.SequenceLayout`
(as one call per order), and the candidate tables of the radius searches
(:class:`~gamdtp.modules.edges.RadiusCandidates`). The exported graph then holds every learned
operation and both radius searches (the refinement searches around the proposals it predicts), and
its sizes (agents, pairs, lanes, pieces, edges, sequences) are all dynamic.

The tensors are a ``dict`` name -> tensor; :data:`OUTPUTS` names the graph's outputs.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import Batch, HeteroData

from datamodules.graph import node_scenes
from gamdtp.layers.gam import SequenceLayout
from gamdtp.modules.edges import (
    QueryLayout,
    RadiusCandidates,
    mamba_orders,
    temporal_pair_edges,
    temporal_sequences,
)
from gamdtp.modules.map_encoder import lane_edges
from gamdtp.network import GAMDTPConfig

EXPORT_ORDERS: tuple[str, ...] = ("forward", "reverse", "bidirectional")
"""The Agent / Mode GAM orders an exported graph supports ("neighbourhood" orders are built from the
attention edges inside each stage, with data-dependent shapes)."""

OUTPUTS: tuple[str, ...] = ("proposal", "refinement", "logits", "score")
"""The graph's outputs, as :class:`~gamdtp.network.GAMDTPOutput`: ``proposal`` and ``refinement``
``[N, H, K, F, 2]`` in the origin frame, ``logits`` ``[N, H, K]``, ``score`` ``[N, H, K]`` (only with
the quality-score head); zeros where ``pair.index`` is -1."""

AGENT_FIELDS = ("position", "velocity", "velocity_mask", "heading", "heading_mask")  # [N, H, ...]
AGENT_STATIC = ("length", "width", "size_mask", "type")  # [N]
LANE_FIELDS = ("position", "heading", "length", "type", "is_intersection", "turn_direction", "traffic_control")
PIECE_FIELDS = ("position", "heading", "length", "side")


def check_exportable(config: GAMDTPConfig) -> None:
    """Raise ``ValueError`` naming the setting when a network of ``config`` cannot be exported."""
    c = config
    for name in ("agent_order", "mode_order"):
        if getattr(c, name) not in EXPORT_ORDERS:
            raise ValueError(
                f"{name}={getattr(c, name)!r} cannot be exported (its sequences are built inside each stage "
                f"with data-dependent shapes); exportable orders: {EXPORT_ORDERS}"
            )
    if c.max_num_neighbors is not None:
        raise ValueError("max_num_neighbors cannot be exported (a per-query top-k of data-dependent size); set None")


def prepare(config: GAMDTPConfig, data: HeteroData) -> dict[str, Tensor]:
    """The exported graph's inputs for ``data`` (one scenario or a :class:`~torch_geometric.data.Batch`)
    and a network of ``config`` (no weights needed: the config the export's ``.json`` file holds).

    The ``dict``'s keys are the graph's input names; a graph exported from the prepared example of one
    config runs on the prepared tensors of any scene for that config."""
    check_exportable(config)
    c = config
    h, k = c.num_historical_steps, c.num_modes
    agent, lane, piece = data["agent"], data["lane"], data["lane_piece"]
    if agent.position.size(1) < h:
        raise ValueError(f"the model expects {h} historical steps, the data has only {agent.position.size(1)} steps")
    num_scenes = int(data.num_graphs) if isinstance(data, Batch) else 1
    layout = QueryLayout.from_visibility(agent.visible_mask[:, :h], node_scenes(agent), k, num_scenes)
    n, t = layout.agent, layout.step
    pair_position = agent.position[n, t]  # [P, 2]
    tensors: dict[str, Tensor] = {f"agent.{name}": _agent_field(agent, name)[:, :h] for name in AGENT_FIELDS}
    tensors.update({f"agent.{name}": agent[name] for name in AGENT_STATIC})
    tensors.update(
        {
            "pair.index": layout.pair_index,  # [N, H]
            "pair.agent": n,
            "pair.step": t,
            "pair.scene": layout.scene,
            "pair.time": data.timestamps.view(num_scenes, -1)[layout.scene, t],  # [P]
        }
    )
    tensors.update({f"lane.{name}": lane[name] for name in LANE_FIELDS})
    tensors.update({f"piece.{name}": piece[name] for name in PIECE_FIELDS})
    lane_keep = lane.get("visible_mask", torch.ones(lane.num_nodes, dtype=torch.bool, device=lane.position.device))
    visible = lane_keep.nonzero().flatten()  # [M']
    lane_scene = node_scenes(lane)[visible]  # [M']
    edge_index, relation, hop = lane_edges(data, c.lane_hops)
    tensors.update(
        {
            "piece.edges": data["lane_piece", "to", "lane"].edge_index,
            "lane.edges": edge_index,
            "lane.edges.relation": relation,
            "lane.edges.hop": hop,
            "lane.visible": visible,
            "lane.scene": lane_scene,
            "history.edges": temporal_pair_edges(layout, 0, c.history_window),
            "historical.edges": temporal_pair_edges(layout, 1, c.prediction_window),
        }
    )
    agent_rows, mode_rows = mamba_orders(layout, pair_position, agent.focal_mask[n], c.agent_order, c.mode_order)
    orders = {
        "temporal": (temporal_sequences(layout), "forward"),
        "agent_sequences": (agent_rows, c.agent_order),
        "mode_sequences": (mode_rows, c.mode_order),
    }
    for name, (rows, order) in orders.items():
        sequences = SequenceLayout(rows, layout.num_queries, one_call=True)
        if order == "bidirectional":
            sequences.flipped()  # built now, carried as flipped.*
        tensors.update({f"{name}.{key}": value for key, value in sequences.to_tensors().items()})
    candidates = RadiusCandidates.build(layout, lane_scene)
    tensors.update(
        {
            "candidates.lanes": candidates.lanes,
            "candidates.groups": candidates.groups,
            "candidates.pair_group": candidates.pair_group,
        }
    )
    return {name: value.contiguous() for name, value in tensors.items()}  # the layout an exported graph expects


def _agent_field(agent: Any, name: str) -> Tensor:
    """An ``[N, T, ...]`` agent attribute; the optional masks default to ``visible_mask`` (as the network reads them)."""
    return agent.get(name, agent.visible_mask) if name.endswith("_mask") else agent[name]
