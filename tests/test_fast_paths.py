"""Fast paths give the results of the plain computation: edges shared by the K mode queries of a
pair (``group_size``) equal the K-times repeated edge set; Mamba over length buckets equals one call."""

from __future__ import annotations

import pytest
import torch

from gamdtp.layers import GAMLayer, GraphAttention
from gamdtp.layers import gam as gam_module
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


def test_mamba_over_length_buckets_equals_one_call(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    layer = GAMLayer(8, num_heads=2, fusion="mamba", mamba_kwargs={"d_state": 4, "head_dim": 4}).double().eval()
    x = torch.randn(60, 8, dtype=torch.float64)
    lengths = [12, 11, 7, 6, 5, 3, 2, 1, 1, 0]
    sequences = torch.full((len(lengths), 14), -1)
    nodes = iter(torch.randperm(60).tolist())
    for row, length in enumerate(lengths):  # rows padded left, right and in the middle
        columns = torch.randperm(14)[:length].sort().values
        sequences[row, columns] = torch.tensor([next(nodes) for _ in range(length)], dtype=torch.long)
    buckets = gam_module._length_buckets(sequences, sequences >= 0)
    assert len(buckets) > 1 and sum(int((b >= 0).sum()) for b in buckets) == sum(lengths)
    assert all(bool(((b >= 0)[:, 1:] <= (b >= 0)[:, :-1]).all()) for b in buckets)  # right-padded
    fast = layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=sequences)
    monkeypatch.setattr(gam_module, "_length_buckets", lambda seq, valid, max_buckets=4: [seq])
    plain = layer(x, torch.zeros(2, 0, dtype=torch.long), sequences=sequences)
    assert torch.allclose(fast, plain, atol=1e-12)
