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
    agent = data["agent"]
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
    tensors.update(map_tensors(c, data))
    tensors.update(
        {
            "history.edges": temporal_pair_edges(layout, 0, c.history_window),
            "historical.edges": temporal_pair_edges(layout, 1, c.prediction_window),
        }
    )
    tensors.update(order_tensors(c, layout, pair_position, agent.focal_mask[n], temporal_sequences(layout)))
    tensors.update(candidate_tensors(layout, tensors["lane.scene"]))
    return {name: value.contiguous() for name, value in tensors.items()}  # the layout an exported graph expects


def map_tensors(config: GAMDTPConfig, data: HeteroData) -> dict[str, Tensor]:
    """The ``lane.*`` and ``piece.*`` inputs: the map encoder's features and graphs, ``lane.visible [M']``
    (the visible lanes, which the stages read) and ``lane.scene [M']`` (their scenes)."""
    lane, piece = data["lane"], data["lane_piece"]
    tensors = {f"lane.{name}": lane[name] for name in LANE_FIELDS}
    tensors.update({f"piece.{name}": piece[name] for name in PIECE_FIELDS})
    lane_keep = lane.get("visible_mask", torch.ones(lane.num_nodes, dtype=torch.bool, device=lane.position.device))
    visible = lane_keep.nonzero().flatten()  # [M']
    edge_index, relation, hop = lane_edges(data, config.lane_hops)
    tensors.update(
        {
            "piece.edges": data["lane_piece", "to", "lane"].edge_index,
            "lane.edges": edge_index,
            "lane.edges.relation": relation,
            "lane.edges.hop": hop,
            "lane.visible": visible,
            "lane.scene": node_scenes(lane)[visible],
        }
    )
    return tensors


def order_tensors(
    config: GAMDTPConfig, layout: QueryLayout, position: Tensor, focal: Tensor, temporal: Tensor | None = None
) -> dict[str, Tensor]:
    """The one-call :class:`~gamdtp.layers.gam.SequenceLayout` tensors of the Mamba orders:
    ``agent_sequences.*`` and ``mode_sequences.*`` from the pairs' ``position [P, 2]`` and ``focal [P]``
    by the config's orders, and ``temporal.*`` of the ``temporal [S, L]`` rows when given."""
    c = config
    agent_rows, mode_rows = mamba_orders(layout, position, focal, c.agent_order, c.mode_order)
    orders = {} if temporal is None else {"temporal": (temporal, "forward")}
    orders.update({"agent_sequences": (agent_rows, c.agent_order), "mode_sequences": (mode_rows, c.mode_order)})
    tensors = {}
    for name, (rows, order) in orders.items():
        sequences = SequenceLayout(rows, layout.num_queries, one_call=True)
        if order == "bidirectional":
            sequences.flipped()  # built now, carried as flipped.*
        tensors.update({f"{name}.{key}": value for key, value in sequences.to_tensors().items()})
    return tensors


def candidate_tensors(layout: QueryLayout, lane_scene: Tensor) -> dict[str, Tensor]:
    """The ``candidates.*`` inputs (:class:`~gamdtp.modules.edges.RadiusCandidates`) for the pairs of
    ``layout`` and the visible lanes' scenes ``lane_scene [M']``."""
    candidates = RadiusCandidates.build(layout, lane_scene)
    return {
        "candidates.lanes": candidates.lanes,
        "candidates.groups": candidates.groups,
        "candidates.pair_group": candidates.pair_group,
    }


def _agent_field(agent: Any, name: str) -> Tensor:
    """An ``[N, T, ...]`` agent attribute; the optional masks default to ``visible_mask`` (as the network reads them)."""
    return agent.get(name, agent.visible_mask) if name.endswith("_mask") else agent[name]
