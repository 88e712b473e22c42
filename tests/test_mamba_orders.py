"""The Mamba orders of the Agent and Mode GAMs (``agent_order`` / ``mode_order``), each against
sequences built by plain Python loops, and the GAM layer's bidirectional scan and neighbourhood
read-out against per-row loops over :class:`Mamba2`."""

from __future__ import annotations

import pytest
import torch

from gamdtp.layers import GAMLayer, neighbourhood_sequences
from gamdtp.modules.edges import ORDERS, QueryLayout, mamba_orders
from gamdtp.network import GAMDTP, GAMDTPConfig
from tests.test_network import TINY


def _layout() -> tuple[QueryLayout, torch.Tensor, torch.Tensor]:
    """Two scenes, 3 steps, 2 modes; agents 0-3 in scene 0 (focal 1), 4-6 in scene 1 (no focal)."""
    visible = torch.tensor(
        [[1, 1, 1], [1, 1, 1], [0, 1, 1], [1, 0, 1], [1, 1, 1], [1, 1, 0], [0, 1, 1]], dtype=torch.bool
    )
    scene = torch.tensor([0, 0, 0, 0, 1, 1, 1])
    layout = QueryLayout.from_visibility(visible, scene, 2, 2)
    generator = torch.Generator().manual_seed(3)
    position = torch.randn(layout.num_pairs, 2, generator=generator) * 10  # [P, 2]
    focal = layout.agent == 1  # [P]
    return layout, position, focal


def _loop_agent_sequences(layout: QueryLayout, position: torch.Tensor, focal: torch.Tensor, reverse: bool):
    """Per (scene, step, mode): the queries by distance to the focal agent (else the mean of the
    visible agents), ties by agent row; reversed for ``reverse``."""
    rows = []
    for scene in range(layout.num_scenes):
        for t in range(layout.num_steps):
            pairs = [p for p in range(layout.num_pairs) if layout.scene[p] == scene and layout.step[p] == t]
            if not pairs:
                continue
            focal_pairs = [p for p in pairs if focal[p]]
            centre = position[focal_pairs].mean(0) if focal_pairs else position[pairs].mean(0)
            ordered = sorted(pairs, key=lambda p: (float((position[p] - centre).norm()), p))
            ordered = ordered[::-1] if reverse else ordered
            for k in range(layout.num_modes):
                rows.append([p * layout.num_modes + k for p in ordered])
    return rows


def _as_lists(sequences: torch.Tensor) -> list[list[int]]:
    return [[int(v) for v in row if v >= 0] for row in sequences]


@pytest.mark.parametrize("order", ["forward", "reverse", "bidirectional"])
def test_agent_and_mode_sequences_match_python_loops(order: str) -> None:
    layout, position, focal = _layout()
    agents, modes = mamba_orders(layout, position, focal, order, order)
    expected = _loop_agent_sequences(layout, position, focal, reverse=order == "reverse")
    assert sorted(_as_lists(agents)) == sorted(expected)
    k = layout.num_modes
    expected_modes = [[p * k + m for m in range(k)] for p in range(layout.num_pairs)]
    expected_modes = [row[::-1] for row in expected_modes] if order == "reverse" else expected_modes
    assert _as_lists(modes) == expected_modes
    if order == "reverse":  # the focal agent ends its sequence: it reads every other agent
        focal_queries = {int(p) * k + m for p in focal.nonzero().flatten() for m in range(k)}
        assert {row[-1] for row in _as_lists(agents)} >= focal_queries


def test_neighbourhood_orders_are_left_to_the_stages() -> None:
    layout, position, focal = _layout()
    assert mamba_orders(layout, position, focal, "neighbourhood", "neighbourhood") == (None, None)
    with pytest.raises(ValueError, match="agent_order"):
        mamba_orders(layout, position, focal, "random", "forward")
    with pytest.raises(ValueError, match="mode_order"):
        GAMDTPConfig(mode_order="sideways")


def test_neighbourhood_sequences_match_a_python_loop() -> None:
    generator = torch.Generator().manual_seed(0)
    num_nodes = 7
    edges = torch.randint(0, num_nodes, (2, 30), generator=generator)
    edges = edges[:, edges[0] != edges[1]]
    distance = torch.randint(0, 4, (edges.size(1),), generator=generator).float()  # ties on purpose
    rows = neighbourhood_sequences(edges, distance, num_nodes)
    for node in range(num_nodes):
        incoming = [e for e in range(edges.size(1)) if edges[1, e] == node]
        incoming.sort(key=lambda e: (-float(distance[e]), e))
        assert _as_lists(rows[node : node + 1])[0] == [int(edges[0, e]) for e in incoming] + [node]
    assert rows.size(1) == int(torch.bincount(edges[1], minlength=num_nodes).max()) + 1
    empty = neighbourhood_sequences(torch.zeros(2, 0, dtype=torch.long), torch.zeros(0), 3)
    assert empty.tolist() == [[0], [1], [2]]


def _layer(direction: str = "forward") -> GAMLayer:
    torch.manual_seed(0)
    layer = GAMLayer(
        16, num_heads=2, fusion="mamba", ffn=False, direction=direction, mamba_kwargs={"d_state": 4, "head_dim": 8}
    )
    return layer.double().eval()


def test_neighbourhood_readout_equals_a_loop_over_rows() -> None:
    """Row ``j`` is scanned alone and its last output goes to its last node; nodes ending no row
    run alone (length 1). Padding anywhere in a row is skipped (mask semantics)."""
    layer = _layer()
    x = torch.randn(6, 16, dtype=torch.float64)
    rows = torch.tensor([[3, 1, 0], [0, 2, 1], [4, -1, 5], [-1, 2, 3]])  # nodes repeat as context
    out = layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=rows, sequence_readout="last")
    h = layer.norm(x)
    expected = x.clone()
    for row in _as_lists(rows):
        expected[row[-1]] = x[row[-1]] + layer.mamba(h[row].unsqueeze(0))[0, -1]
    for loose in (2, 4):
        expected[loose] = x[loose] + layer.mamba(h[loose].view(1, 1, -1))[0, 0]
    assert torch.allclose(out, expected, atol=1e-12)
    with pytest.raises(ValueError, match="ends more than one row"):
        layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=torch.tensor([[1, 0], [2, 0]]), sequence_readout="last")


def test_bidirectional_scan_equals_forward_and_backward_loops() -> None:
    layer = _layer("bidirectional")
    x = torch.randn(7, 16, dtype=torch.float64)
    rows = torch.tensor([[3, -1, 1, 0], [5, 2, -1, -1], [-1, 6, -1, -1]])  # node 4 in no row
    out = layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=rows)
    h = layer.norm(x)
    expected = x.clone()
    for row in _as_lists(rows):
        forward = layer.mamba(h[row].unsqueeze(0))[0]  # [L, D]
        backward = layer.mamba_backward(h[row[::-1]].unsqueeze(0))[0].flip(0)  # [L, D], back in row order
        for i, node in enumerate(row):
            expected[node] = x[node] + 0.5 * (forward[i] + backward[i])
    single = h[4].view(1, 1, -1)
    expected[4] = x[4] + 0.5 * (layer.mamba(single) + layer.mamba_backward(single))[0, 0]
    assert torch.allclose(out, expected, atol=1e-12)
    with pytest.raises(ValueError, match="forward scan"):
        layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=rows, return_mamba_state=True)


@pytest.mark.parametrize("order", ORDERS)
def test_every_order_trains(order: str) -> None:
    """Each order builds, runs forward and backward on a batch, and the agent/mode layers hold the
    Mamba2 layers the order needs (two per layer when bidirectional)."""
    from torch_geometric.data import Batch

    from tests.test_network import graph, make_raw

    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**{**TINY, "agent_order": order, "mode_order": order}))
    out = model(Batch.from_data_list([graph(make_raw(1)), graph(make_raw(2, num_agents=3))]))
    (out.proposal.sum() + out.refinement.sum()).backward()
    backbone = model.proposal.backbone
    for layer in (*backbone.agent_layers, *backbone.mode_layers):
        assert (layer.mamba_backward is not None) == (order == "bidirectional")
        assert layer.mamba.in_proj.weight.grad is not None
    assert all(layer.mamba_backward is None for layer in backbone.historical_layers)
