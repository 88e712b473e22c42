"""SequenceLayout (the Mamba2 calls of a GAM layer, built once per forward) against plain Python loops."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from gamdtp.layers import GAMLayer, Mamba2, SequenceLayout, neighbourhood_sequences
from gamdtp.layers import gam as gam_module

MAMBA = {"d_state": 4, "head_dim": 4, "chunk_size": 4}


def _random_sequences(num_nodes: int, lengths: list[int], width: int, seed: int) -> Tensor:
    """Rows of distinct nodes with the given numbers of valid entries, padded left, right or in the middle."""
    generator = torch.Generator().manual_seed(seed)
    nodes = iter(torch.randperm(num_nodes, generator=generator).tolist())
    sequences = torch.full((len(lengths), width), -1)
    for row, length in enumerate(lengths):
        columns = torch.randperm(width, generator=generator)[:length].sort().values
        sequences[row, columns] = torch.tensor([next(nodes) for _ in range(length)], dtype=torch.long)
    return sequences


def _calls_as_lists(layout: SequenceLayout) -> list[tuple[list[list[int]], list[int]]]:
    """Every call as its rows of valid nodes (in scan order) and the flat positions of its steps."""
    calls, offset = [], 0
    for nodes, mask, (rows, length) in layout.calls:
        nodes = nodes.view(rows, length).tolist()
        valid = [[True] * length] * rows if mask is None else mask.tolist()
        calls.append(([[n for n, v in zip(r, m) if v] for r, m in zip(nodes, valid)], offset))
        for r, m in zip(nodes, valid):  # valid entries first: every call is right-padded
            assert m == sorted(m, reverse=True)
        offset += rows * length
    return calls


def _loop_layout(sequences: list[list[int]], num_nodes: int, readout: str) -> tuple[list[list[int]], dict[int, tuple]]:
    """The compacted non-empty rows, and for each node the (row, step) whose output it takes (``None``:
    a length-1 sequence of its own)."""
    rows = [[n for n in row if n >= 0] for row in sequences]
    rows = [row for row in rows if row]
    source: dict[int, tuple | None] = dict.fromkeys(range(num_nodes))
    for r, row in enumerate(rows):
        for step, node in enumerate(row):
            if readout == "each" or step == len(row) - 1:
                source[node] = (tuple(row), step)
    return rows, source


@pytest.mark.parametrize("readout", ["each", "last"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_layout_matches_python_loop(readout: str, seed: int) -> None:
    num_nodes = 70
    lengths = [12, 11, 7, 6, 5, 3, 2, 1, 1, 0, 9, 4]
    if readout == "each":
        sequences = _random_sequences(num_nodes, lengths, 14, seed)
    else:  # neighbourhoods: nodes appear in several rows, each row ends at a distinct node
        generator = torch.Generator().manual_seed(seed)
        ends = torch.randperm(num_nodes, generator=generator)[: len(lengths)].tolist()
        sequences = torch.full((len(lengths), 14), -1)
        for row, (length, end) in enumerate(zip(lengths, ends)):
            if length:
                context = [n for n in torch.randperm(num_nodes, generator=generator).tolist() if n != end][: length - 1]
                sequences[row, : length - 1] = torch.tensor(context, dtype=torch.long)
                sequences[row, length - 1] = end
    layout = SequenceLayout(sequences, num_nodes, readout)
    expected_rows, expected_source = _loop_layout(sequences.tolist(), num_nodes, readout)
    calls = _calls_as_lists(layout)
    singles = [n for n, s in expected_source.items() if s is None]
    row_calls = calls[:-1] if singles else calls
    assert sorted(row for rows, _ in row_calls for row in rows) == sorted(expected_rows)  # every row, compacted, once
    if singles:
        assert calls[-1][0] == [[n] for n in singles] and layout.calls[-1][2] == (len(singles), 1)
    flat = []  # (row of the call, step) of every flat output position, in the order run() concatenates them
    for (nodes, mask, (rows, length)), (row_lists, _) in zip(layout.calls, calls):
        for r in range(rows):
            flat.extend((tuple(row_lists[r]), step) for step in range(length))
    for node, position in enumerate(layout.inverse.tolist()):
        row, step = flat[position]
        if expected_source[node] is None:
            assert row == (node,) and step == 0
        else:
            assert (row, step) == expected_source[node]
    assert layout.calls[0][1] is None or layout.calls[0][1].dtype == torch.bool


def test_length_buckets_split_only_where_it_saves_padding() -> None:
    def lengths_of(sequences: Tensor) -> list[list[int]]:
        return [(bucket >= 0).sum(dim=1).tolist() for bucket in gam_module._length_buckets(sequences, sequences >= 0)]

    def rows(lengths: list[int], width: int) -> Tensor:
        return torch.tensor([[1] * length + [-1] * (width - length) for length in lengths])

    # a few short rows: one call (splitting them off saves 1% of the steps)
    assert [len(b) for b in lengths_of(rows([10] * 294 + [5] * 6, 10))] == [300]
    # half the rows half as long: two calls (saves a quarter of the steps)
    buckets = lengths_of(rows([32] * 60 + [16] * 60, 32))
    assert buckets == [[32] * 60, [16] * 60]
    # plain loop reference of the rule: greedy over the sorted lengths
    lengths = [12, 11, 7, 6, 5, 3, 2, 1, 1, 0]
    sorted_lengths = sorted((n for n in lengths if n), reverse=True)
    expected, start = [], 0
    while start < len(sorted_lengths):
        stop = start + 1
        while stop < len(sorted_lengths) and len(expected) < 3:
            longest, here, remaining = sorted_lengths[start], sorted_lengths[stop], len(sorted_lengths) - stop
            if 2 * here <= longest and remaining * (longest - here) >= 0.125 * (len(sorted_lengths) - start) * longest:
                break
            stop += 1
        stop = len(sorted_lengths) if len(expected) == 3 else stop
        expected.append(sorted_lengths[start:stop])
        start = stop
    assert lengths_of(rows(lengths, 14)) == expected


@pytest.mark.parametrize("readout", ["each", "last"])
def test_run_equals_mamba_on_every_sequence(readout: str) -> None:
    torch.manual_seed(0)
    mamba = Mamba2(8, **MAMBA).double()
    num_nodes = 40
    h = torch.randn(num_nodes, 8, dtype=torch.float64)
    if readout == "each":
        sequences = _random_sequences(num_nodes, [9, 8, 3, 1, 0, 6], 10, seed=4)
    else:
        edges = torch.randint(0, num_nodes, (2, 90))
        edges = edges[:, edges[0] != edges[1]]
        sequences = neighbourhood_sequences(edges, torch.rand(edges.size(1)), num_nodes)
    out = SequenceLayout(sequences, num_nodes, readout).run(mamba, h)
    expected = torch.empty_like(h)
    covered = set()
    for row in sequences.tolist():
        nodes = [n for n in row if n >= 0]
        if not nodes:
            continue
        y = mamba(h[nodes].unsqueeze(0))[0]  # [len, D]
        targets = nodes if readout == "each" else nodes[-1:]
        expected[targets] = y if readout == "each" else y[-1:]
        covered.update(targets)
    for n in set(range(num_nodes)) - covered:
        expected[n] = mamba(h[n].view(1, 1, -1))[0, 0]
    assert torch.allclose(out, expected, atol=1e-12)


@pytest.mark.parametrize("direction", ["forward", "bidirectional"])
def test_gam_layer_takes_a_layout_or_the_tensor_alike(direction: str) -> None:
    torch.manual_seed(0)
    layer = GAMLayer(8, num_heads=2, dropout=0.0, mamba_kwargs=MAMBA, direction=direction).double()
    x = torch.randn(30, 8, dtype=torch.float64, requires_grad=True)
    edge_index = torch.randint(0, 30, (2, 80))
    edge_attr = torch.randn(80, 8, dtype=torch.float64)
    sequences = _random_sequences(30, [7, 5, 5, 2, 1], 8, seed=1)
    layout = SequenceLayout(sequences, 30)
    plain = layer(x, edge_index, sequences=sequences, edge_attr=edge_attr)
    grad_plain = torch.autograd.grad(plain.square().sum(), x)[0]
    reused = [layer(x, edge_index, sequences=layout, edge_attr=edge_attr) for _ in range(2)]  # reused
    assert all(torch.equal(plain, out) for out in reused)
    assert torch.equal(grad_plain, torch.autograd.grad(reused[0].square().sum(), x)[0])
    with pytest.raises(ValueError, match="readout"):
        layer(x, edge_index, sequences=layout, edge_attr=edge_attr, sequence_readout="last")
    with pytest.raises(ValueError, match="30 nodes"):
        layer(x[:20], edge_index[:, :0], sequences=layout, edge_attr=edge_attr[:0])


def test_bad_layouts() -> None:
    with pytest.raises(ValueError, match="more than once"):
        SequenceLayout(torch.tensor([[0, 1], [1, 2]]), 3)
    with pytest.raises(ValueError, match="ends more than one row"):
        SequenceLayout(torch.tensor([[0, 2], [1, 2]]), 3, "last")
    with pytest.raises(ValueError, match="outside"):
        SequenceLayout(torch.tensor([[0, 3]]), 3)
    empty = SequenceLayout(None, 4)
    assert [shape for _, _, shape in empty.calls] == [(4, 1)] and empty.inverse.tolist() == [0, 1, 2, 3]
