"""GraphAttention against a per-destination loop reference, equivariance and edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from gamdtp.layers import GraphAttention


def _loop_reference(
    layer: GraphAttention, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor | None
) -> Tensor:
    """Plain per-destination, per-head softmax attention written from the formula."""
    heads, width = layer.num_heads, layer.head_dim
    out = torch.zeros(x_dst.size(0), layer.hidden_dim, dtype=x_dst.dtype)
    for i in range(x_dst.size(0)):
        incoming = (edge_index[1] == i).nonzero().flatten().tolist()
        if not incoming:
            continue
        heads_out = []
        for h in range(heads):
            cols = slice(h * width, (h + 1) * width)
            q = x_dst[i] @ layer.to_q.weight[cols].T + layer.to_q.bias[cols]
            keys, values = [], []
            for e in incoming:
                j = edge_index[0, e]
                k = x_src[j] @ layer.to_k.weight[cols].T + layer.to_k.bias[cols]
                v = x_src[j] @ layer.to_v.weight[cols].T + layer.to_v.bias[cols]
                if edge_attr is not None:
                    k = k + edge_attr[e] @ layer.to_k_edge.weight[cols].T
                    v = v + edge_attr[e] @ layer.to_v_edge.weight[cols].T
                keys.append(k)
                values.append(v)
            scores = torch.stack([(q * k).sum() / math.sqrt(width) for k in keys])
            weights = torch.exp(scores - scores.max())
            weights = weights / weights.sum()
            heads_out.append(sum(w * v for w, v in zip(weights, values)))
        out[i] = torch.cat(heads_out) @ layer.to_out.weight.T
    return out


def _random_edges(num_src: int, num_dst: int, num_edges: int, skip_dst: int) -> Tensor:
    """Random edges (duplicates allowed) that never enter destination ``skip_dst``."""
    src = torch.randint(0, num_src, (num_edges,))
    dst = torch.randint(0, num_dst - 1, (num_edges,))
    dst = dst + (dst >= skip_dst).long()
    return torch.stack([src, dst])


@pytest.mark.parametrize("edge_dim", [None, 5])
@pytest.mark.parametrize(("num_src", "num_dst"), [(9, 9), (7, 4), (3, 6)])
def test_matches_loop_reference(edge_dim: int | None, num_src: int, num_dst: int) -> None:
    layer = GraphAttention(16, num_heads=4, edge_dim=edge_dim).double()
    x_src = torch.randn(num_src, 16, dtype=torch.float64)
    homogeneous = num_src == num_dst
    x_dst = x_src if homogeneous else torch.randn(num_dst, 16, dtype=torch.float64)
    edge_index = _random_edges(num_src, num_dst, 25, skip_dst=1)
    edge_index = torch.cat([edge_index, edge_index[:, :3]], dim=1)  # duplicated edges count twice
    edge_attr = None if edge_dim is None else torch.randn(edge_index.size(1), edge_dim, dtype=torch.float64)
    out = layer(x_src if homogeneous else (x_src, x_dst), edge_index, edge_attr)
    assert out.shape == (x_dst.size(0), 16)
    expected = _loop_reference(layer, x_src, x_dst, edge_index, edge_attr)
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)
    assert torch.all(out[1] == 0)


def test_permutation_equivariance() -> None:
    layer = GraphAttention(32, num_heads=8, edge_dim=4)
    x_src, x_dst = torch.randn(11, 32), torch.randn(6, 32)
    edge_index = _random_edges(11, 6, 40, skip_dst=5)
    edge_attr = torch.randn(40, 4)
    out = layer((x_src, x_dst), edge_index, edge_attr)

    perm_src, perm_dst, perm_edge = torch.randperm(11), torch.randperm(6), torch.randperm(40)
    inv_src, inv_dst = torch.argsort(perm_src), torch.argsort(perm_dst)
    permuted_index = torch.stack([inv_src[edge_index[0]], inv_dst[edge_index[1]]])[:, perm_edge]
    out_perm = layer((x_src[perm_src], x_dst[perm_dst]), permuted_index, edge_attr[perm_edge])
    torch.testing.assert_close(out_perm, out[perm_dst], rtol=1e-5, atol=1e-6)


def test_no_edges_gives_zeros_and_no_self_loops() -> None:
    layer = GraphAttention(8, num_heads=2)
    x = torch.randn(5, 8, requires_grad=True)
    out = layer(x, torch.empty(2, 0, dtype=torch.long))
    assert out.shape == (5, 8)
    assert torch.all(out == 0)
    out.sum().backward()  # an empty graph still builds a valid autograd graph

    # With the single edge 0 -> 1, node 1 receives exactly the value of node 0 and nobody else
    # receives anything: no implicit self-loop was added.
    edge_index = torch.tensor([[0], [1]])
    out = layer(x, edge_index)
    assert torch.all(out[[0, 2, 3, 4]] == 0)
    expected = layer.to_out(layer.to_v(x[0]))
    torch.testing.assert_close(out[1], expected)


def test_dropout_only_in_training_and_gradients() -> None:
    layer = GraphAttention(16, num_heads=4, edge_dim=3, dropout=0.5)
    x = torch.randn(10, 16)
    edge_index = _random_edges(10, 10, 60, skip_dst=0)
    edge_attr = torch.randn(60, 3, requires_grad=True)
    layer.eval()
    first, second = layer(x, edge_index, edge_attr), layer(x, edge_index, edge_attr)
    torch.testing.assert_close(first, second)
    layer.train()
    assert not torch.allclose(layer(x, edge_index, edge_attr), first)
    layer(x, edge_index, edge_attr).square().sum().backward()
    assert edge_attr.grad is not None and edge_attr.grad.abs().sum() > 0
    assert all(p.grad is not None for p in layer.parameters())


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="divisible"):
        GraphAttention(10, num_heads=4)
    layer = GraphAttention(8, num_heads=2)
    edge_index = torch.tensor([[0, 1], [1, 0]])
    with pytest.raises(ValueError, match="edge_attr"):
        layer(torch.randn(2, 8), edge_index, torch.randn(2, 3))
    with pytest.raises(ValueError, match=r"\[2, E\]"):
        layer(torch.randn(2, 8), edge_index.T.reshape(-1))
    with_edges = GraphAttention(8, num_heads=2, edge_dim=3)
    with pytest.raises(ValueError, match="edge_attr"):
        with_edges(torch.randn(2, 8), edge_index)


def test_reset_parameters_reinitialises() -> None:
    layer = GraphAttention(8, num_heads=2, edge_dim=2)
    before = {name: p.detach().clone() for name, p in layer.named_parameters()}
    layer.reset_parameters()
    changed = [name for name, p in layer.named_parameters() if not torch.equal(p, before[name])]
    assert "to_q.weight" in changed and "to_k_edge.weight" in changed
    assert torch.all(layer.to_q.bias == 0)
