"""``prepare``: a one-scene :class:`~datamodules.graph.ScenarioData` as the plain tensors of the exported network.

Everything whose *size* depends on the data and that no exporter can trace stays here, in plain
PyTorch: which (agent, step) pairs carry queries, the temporal edges between them, the Mamba orders
(time per agent and mode, padded to ``H`` columns; agents by distance per step), the lane-lane
relation edges over several hops and the visible lanes. The distance searches (lanes and agents
within a radius of each query, in both stages) run inside the exported graph
(:mod:`gamdtp.export.search`), because the refinement searches around the proposals it predicts.

:data:`INPUT_NAMES` is the order of the exported graph's inputs; every one is a tensor (int64 indices,
bool masks, float coordinates in the scene's origin frame). ``N`` agents, ``H`` historical steps,
``P`` pairs, ``M`` lanes, ``S`` lane pieces.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.data import Batch, HeteroData

from gamdtp.modules.edges import (
    QueryLayout,
    mamba_orders,
    temporal_pair_edges,
    temporal_sequences,
)
from gamdtp.network import GAMDTP

AGENT_FIELDS = (
    "position",
    "velocity",
    "heading",
    "heading_mask",
    "velocity_mask",
)  # [N, H, ...] per step
AGENT_STATIC = ("type", "length", "width", "size_mask")  # [N]
LANE_FIELDS = (
    "length",
    "type",
    "is_intersection",
    "turn_direction",
    "traffic_control",
    "position",
    "heading",
)
PIECE_FIELDS = ("length", "side", "position", "heading")

INPUT_NAMES: tuple[str, ...] = (
    *(f"agent_{name}" for name in AGENT_FIELDS + AGENT_STATIC),
    "timestamps",  # [H] seconds
    "pair_agent",  # [P] agent row of each pair
    "pair_step",  # [P] historical step of each pair
    "history_edges",  # [2, E] pair (n, t') -> pair (n, t), 0 <= t - t' <= history_window
    "historical_edges",  # [2, E] pair (n, t') -> pair (n, t), 0 < t - t' <= prediction_window
    "temporal_sequences",  # [S_t, H] queries of one (agent, mode) by step, -1 padded on the right
    "agent_sequences",  # [S_a, L_a] queries of one (step, mode) by distance rank, -1 padded on the right
    *(f"lane_{name}" for name in LANE_FIELDS),
    *(f"piece_{name}" for name in PIECE_FIELDS),
    "piece_edges",  # [2, E] lane piece -> lane
    "lane_edges",  # [2, E] lane -> lane
    "lane_relation",  # [E] index into LANE_RELATIONS
    "lane_hop",  # [E] hop count
    "lane_keep",  # [M'] the visible lanes (the only ones queries read)
)


def check_exportable_orders(model: GAMDTP) -> None:
    """The export carries the ``forward``, ``reverse`` and ``bidirectional`` Mamba orders; the per-query
    ``neighbourhood`` orders build their sequences from each stage's radius graph with data-dependent
    shapes, which the exported graph cannot hold yet."""
    from gamdtp.export.exporter import ExportError

    for name in ("agent_order", "mode_order"):
        if getattr(model.config, name) == "neighbourhood":
            raise ExportError(
                f"GAMDTPConfig.{name}='neighbourhood' cannot be exported (its per-query sequences have "
                "data-dependent lengths); train with 'forward', 'reverse' or 'bidirectional' to export"
            )


def prepare(model: GAMDTP, data: HeteroData) -> dict[str, Tensor]:
    """The inputs of the exported ``model`` for one scene ``data``, keyed (and ordered) by :data:`INPUT_NAMES`."""
    if isinstance(data, Batch) and data.num_graphs != 1:
        raise ValueError(f"prepare takes one scene, got a batch of {data.num_graphs}")
    c, agent, lane = model.config, data["agent"], data["lane"]
    h = c.num_historical_steps
    check_exportable_orders(model)
    if agent.position.size(1) < h:
        raise ValueError(f"the model expects {h} historical steps, the data has only {agent.position.size(1)} steps")
    num_agents = agent.position.size(0)
    layout = QueryLayout.from_visibility(
        agent.visible_mask[:, :h],
        torch.zeros(num_agents, dtype=torch.long),
        c.num_modes,
        1,
    )
    n = layout.agent
    agent_order, _ = mamba_orders(layout, agent.position[n, layout.step], agent.focal_mask[n], c.agent_order, "forward")
    temporal = temporal_sequences(layout)  # [S_t, L <= H]
    lane_edges, relation, hop = model.map_encoder.lane_edges(data)
    visible_lanes = lane.get("visible_mask", torch.ones(lane.num_nodes, dtype=torch.bool))  # [M]
    out = {f"agent_{name}": agent.get(name, agent.visible_mask)[:, :h] for name in AGENT_FIELDS}
    out |= {f"agent_{name}": agent[name] for name in AGENT_STATIC}
    out |= {
        "timestamps": data.timestamps.view(-1)[:h],
        "pair_agent": n,
        "pair_step": layout.step,
        "history_edges": temporal_pair_edges(layout, 0, c.history_window),
        "historical_edges": temporal_pair_edges(layout, 1, c.prediction_window),
        "temporal_sequences": F.pad(temporal, (0, h - temporal.size(1)), value=-1),
        "agent_sequences": agent_order,  # [S_a, L_a] forward or reverse (bidirectional: scanned both ways)
    }
    out |= {f"lane_{name}": lane[name] for name in LANE_FIELDS}
    out |= {f"piece_{name}": data["lane_piece"][name] for name in PIECE_FIELDS}
    out |= {
        "piece_edges": data["lane_piece", "to", "lane"].edge_index,
        "lane_edges": lane_edges,
        "lane_relation": relation,
        "lane_hop": hop,
        "lane_keep": visible_lanes.nonzero().flatten(),
    }
    # contiguous: slices like [:, :H] would hand the compiled PT2 kernels the strides of this scene
    return {name: out[name].contiguous() for name in INPUT_NAMES}
