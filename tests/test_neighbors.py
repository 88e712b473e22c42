"""radius / radius_graph / knn / knn_graph edge-for-edge against a brute-force double loop."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from gamdtp.layers import knn, knn_graph, radius, radius_graph
from gamdtp.layers.neighbors import _block_candidates, pyg_radius_available


def _brute_force(
    x: Tensor,
    y: Tensor,
    batch_x: Tensor,
    batch_y: Tensor,
    r: float | None,
    k: int | None,
    exclude_self: bool = False,
) -> Tensor:
    """Edges (source j, target i) from a plain loop over every pair, sorted by (i, j)."""
    edges = []
    for i in range(y.size(0)):
        found = []
        for j in range(x.size(0)):
            if batch_x[j] != batch_y[i] or (exclude_self and i == j):
                continue
            d2 = float(((x[j] - y[i]) ** 2).sum())
            if r is None or d2 < r * r:
                found.append((d2, j))
        found.sort()
        if k is not None:
            found = found[:k]
        edges.extend((j, i) for _, j in sorted(found, key=lambda item: item[1]))
    return torch.tensor(edges, dtype=torch.long).reshape(-1, 2).T


def _random_batch(
    sizes: list[int], dims: int = 2, lattice: bool = False, shuffle: bool = True
) -> tuple[Tensor, Tensor]:
    """Points of several graphs, by default shuffled so that the batch vector is not sorted."""
    batch = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    points = torch.randint(0, 4, (batch.numel(), dims)).float() if lattice else torch.rand(batch.numel(), dims) * 4
    perm = torch.randperm(batch.numel()) if shuffle else torch.arange(batch.numel())
    return points[perm], batch[perm]


@pytest.mark.parametrize("lattice", [False, True])
@pytest.mark.parametrize("max_num_neighbors", [None, 0, 1, 3])
@pytest.mark.parametrize("block", [1, 7, 1 << 22])
def test_radius_bipartite_matches_brute_force(lattice: bool, max_num_neighbors: int | None, block: int) -> None:
    # graph 1 has no sources, graph 3 no targets, graph 4 neither: empty graphs of every kind
    x, batch_x = _random_batch([6, 0, 9, 4, 0, 5], lattice=lattice)
    y, batch_y = _random_batch([5, 7, 4, 0, 0, 3], lattice=lattice)
    r = 1.0 if lattice else 1.3  # on the lattice many pairs lie exactly at distance r (excluded)
    out = radius(x, y, r, batch_x, batch_y, max_num_neighbors=max_num_neighbors, pair_block_size=block)
    expected = _brute_force(x, y, batch_x, batch_y, r, max_num_neighbors)
    assert out.dtype == torch.long
    assert torch.equal(out, expected)


def test_radius_boundary_is_strict() -> None:
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 5.000001]])
    y = torch.tensor([[0.0, 0.0]])
    assert torch.equal(radius(x, y, 5.0), torch.tensor([[0], [0]]))
    assert torch.equal(radius(x, y, 5.0001), torch.tensor([[0, 1, 2], [0, 0, 0]]))
    assert radius(x, y, 0.0).size(1) == 0


@pytest.mark.parametrize("shuffle", [False, True])
@pytest.mark.parametrize("loop", [False, True])
@pytest.mark.parametrize("max_num_neighbors", [None, 2])
def test_radius_graph_matches_brute_force(shuffle: bool, loop: bool, max_num_neighbors: int | None) -> None:
    x, batch = _random_batch([8, 1, 0, 12], dims=3, lattice=True, shuffle=shuffle)
    out = radius_graph(x, 1.5, batch, loop=loop, max_num_neighbors=max_num_neighbors, pair_block_size=10)
    expected = _brute_force(x, x, batch, batch, 1.5, max_num_neighbors, exclude_self=not loop)
    assert torch.equal(out, expected)
    assert bool((out[0] == out[1]).any()) == loop


@pytest.mark.parametrize("k", [1, 4, 30])
def test_knn_matches_brute_force(k: int) -> None:
    x, batch_x = _random_batch([5, 0, 11], lattice=True)
    y, batch_y = _random_batch([3, 4, 6], lattice=True)
    out = knn(x, y, k, batch_x, batch_y, pair_block_size=13)
    assert torch.equal(out, _brute_force(x, y, batch_x, batch_y, None, k))
    # every target keeps min(k, sources in its graph) neighbours
    per_target = torch.bincount(out[1], minlength=y.size(0))
    sources = torch.bincount(batch_x, minlength=3)[batch_y]
    assert torch.equal(per_target, torch.clamp(sources, max=k))
    graph = knn_graph(x, k, batch_x)
    assert torch.equal(graph, _brute_force(x, x, batch_x, batch_x, None, k, exclude_self=True))


def test_default_single_graph_and_empty_inputs() -> None:
    x = torch.rand(10, 2)
    assert torch.equal(radius(x, x, 0.5), _brute_force(x, x, torch.zeros(10), torch.zeros(10), 0.5, None))
    empty = torch.empty(0, 2)
    assert radius(empty, x, 1.0).shape == (2, 0)
    assert radius(x, empty, 1.0).shape == (2, 0)
    assert knn(x, x, 0).shape == (2, 0)
    assert radius_graph(empty, 1.0).shape == (2, 0)


def test_nan_points_are_never_neighbours() -> None:
    x = torch.tensor([[0.0, 0.0], [float("nan"), 0.0], [0.1, 0.0]])
    assert torch.equal(radius_graph(x, 1.0), torch.tensor([[2, 0], [0, 2]]))
    assert torch.equal(knn(x, x[:1], 3), torch.tensor([[0, 2], [0, 0]]))


def test_blocks_enumerate_only_same_graph_pairs_within_budget() -> None:
    sources_per_graph = torch.tensor([3, 50, 0, 7])
    targets_batch = torch.tensor([0, 0, 1, 1, 1, 2, 3, 3])
    first_source = torch.cumsum(sources_per_graph, 0) - sources_per_graph
    blocks = _block_candidates(sources_per_graph[targets_batch], first_source[targets_batch], pair_block_size=20)
    total = sum(src.numel() for src, _ in blocks)
    assert total == int((sources_per_graph[targets_batch]).sum())  # no cross-graph pair, none twice
    for src, tgt in blocks:
        # a block exceeds the budget only when it holds a single target
        assert src.numel() <= 20 or tgt.unique().numel() == 1
        assert torch.all(src >= first_source[targets_batch[tgt]])
        assert torch.all(src < first_source[targets_batch[tgt]] + sources_per_graph[targets_batch[tgt]])


def test_bad_inputs() -> None:
    x = torch.rand(4, 2)
    with pytest.raises(ValueError, match="same F"):
        radius(x, torch.rand(3, 3), 1.0)
    with pytest.raises(ValueError, match="batch_x"):
        radius(x, x, 1.0, batch_x=torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="negative graph id"):
        radius(x, x, 1.0, batch_y=-torch.ones(4, dtype=torch.long))
    with pytest.raises(ValueError, match="non-negative"):
        radius(x, x, -1.0)
    with pytest.raises(ValueError, match="non-negative"):
        knn(x, x, -2)


def test_backend_detection_is_cached() -> None:
    assert pyg_radius_available() is pyg_radius_available()


def _fake_pyg_radius(
    x: Tensor,
    y: Tensor,
    r: float,
    batch_x: Tensor,
    batch_y: Tensor,
    max_num_neighbors: int = 32,
    batch_size: int | None = None,
) -> Tensor:
    """Stands in for pyg-lib's radius: ``[y_index, x_index]``, inclusive boundary, shuffled order."""
    same = batch_y[:, None] == batch_x[None, :]
    close = torch.cdist(y.double(), x.double()) <= r
    assert max_num_neighbors >= int((same & close).sum(dim=1).max()), "the wrapper must not let PyG truncate"
    y_index, x_index = torch.nonzero(same & close, as_tuple=True)
    perm = torch.randperm(y_index.numel())
    return torch.stack([y_index[perm], x_index[perm]])


@pytest.mark.parametrize("max_num_neighbors", [None, 2])
def test_pyg_backend_gives_the_same_edges(monkeypatch: pytest.MonkeyPatch, max_num_neighbors: int | None) -> None:
    import torch_geometric.nn

    from gamdtp.layers import neighbors

    x, batch_x = _random_batch([6, 0, 9, 4], lattice=True)
    y, batch_y = _random_batch([5, 7, 0, 3], lattice=True)
    expected = radius(x, y, 1.0, batch_x, batch_y, max_num_neighbors)
    expected_graph = radius_graph(x, 1.0, batch_x, max_num_neighbors=max_num_neighbors)
    monkeypatch.setattr(neighbors, "pyg_radius_available", lambda: True)
    monkeypatch.setattr(torch_geometric.nn, "radius", _fake_pyg_radius)
    assert torch.equal(radius(x, y, 1.0, batch_x, batch_y, max_num_neighbors), expected)
    assert torch.equal(radius_graph(x, 1.0, batch_x, max_num_neighbors=max_num_neighbors), expected_graph)
