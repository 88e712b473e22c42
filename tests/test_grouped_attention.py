"""Edges shared by the K mode queries of a pair (``group_size``) equal the K-times repeated edge set."""

from __future__ import annotations

import pytest
import torch

from gamdtp.layers import GraphAttention
from gamdtp.modules.edges import expand_over_modes


@pytest.mark.parametrize("grouped_source", [False, True])
def test_grouped_edges_equal_the_repeated_edges(grouped_source: bool) -> None:
    torch.manual_seed(0)
    k, pairs, sources, dim = 3, 5, 7, 8
    layer = GraphAttention(dim, num_heads=2, edge_dim=4).double()
    x_dst = torch.randn(pairs * k, dim, dtype=torch.float64)
    x_src = torch.randn((sources * k) if grouped_source else sources, dim, dtype=torch.float64)
    edge_index = torch.stack([torch.randint(0, sources, (20,)), torch.randint(0, pairs, (20,))])
    edge_attr = torch.randn(20, 4, dtype=torch.float64)
    grouped = layer((x_src, x_dst), edge_index, edge_attr, group_size=k, grouped_source=grouped_source)
    repeated = layer(
        (x_src, x_dst),
        expand_over_modes(edge_index, k, source_is_query=grouped_source),
        edge_attr.repeat_interleave(k, dim=0),
    )
    assert torch.allclose(grouped, repeated, atol=1e-12)
    assert grouped.abs().sum() > 0


def test_group_size_must_divide_the_nodes() -> None:
    layer = GraphAttention(8, num_heads=2)
    with pytest.raises(ValueError, match="multiple of group_size"):
        layer(torch.randn(7, 8), torch.zeros(2, 1, dtype=torch.long), group_size=3)
