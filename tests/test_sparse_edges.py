"""The grid radius search: the same edges as enumerating every pair, from O(edges) candidates."""

from __future__ import annotations

import pytest
import torch

from gamdtp.layers import neighbors
from gamdtp.layers.neighbors import _grid_candidates, radius, radius_graph


def _all_pairs(monkeypatch: pytest.MonkeyPatch, fn, *args, **kwargs) -> torch.Tensor:
    with monkeypatch.context() as patch:
        patch.setattr(neighbors, "_grid_candidates", lambda *a, **k: None)
        return fn(*args, **kwargs)


@pytest.mark.parametrize("dims", [1, 2, 3])
@pytest.mark.parametrize("max_num_neighbors", [None, 3])
def test_grid_equals_all_pairs(monkeypatch: pytest.MonkeyPatch, dims: int, max_num_neighbors: int | None) -> None:
    generator = torch.Generator().manual_seed(dims)
    x = torch.rand(300, dims, generator=generator, dtype=torch.float64) * 40 - 20
    y = torch.rand(120, dims, generator=generator, dtype=torch.float64) * 40 - 20
    y[:10] = x[:10]  # coincident points
    y[10:20] = torch.round(y[10:20])  # points on cell borders (r = 2.5 divides the lattice)
    x[5] = float("nan")
    batch_x = torch.randint(0, 3, (300,), generator=generator)
    batch_y = torch.randint(0, 3, (120,), generator=generator)
    args = (x, y, 2.5, batch_x, batch_y, max_num_neighbors)
    grid = radius(*args, pair_block_size=97)
    assert grid.size(1) > 0
    assert torch.equal(grid, _all_pairs(monkeypatch, radius, *args))
    graph = radius_graph(x, 2.5, batch_x, max_num_neighbors=max_num_neighbors, pair_block_size=50)
    assert torch.equal(
        graph, _all_pairs(monkeypatch, radius_graph, x, 2.5, batch_x, max_num_neighbors=max_num_neighbors)
    )


def test_grid_candidates_grow_with_the_edges_not_the_pairs() -> None:
    generator = torch.Generator().manual_seed(0)
    for side in (100.0, 400.0):  # 16x the area and 16x the points: ~16x the edges, 256x the pairs
        n = int(side * side / 50)
        points = torch.rand(n, 2, generator=generator) * side
        batch = torch.zeros(n, dtype=torch.long)
        blocks = _grid_candidates(points, points, batch, batch, 10.0, 1 << 30)
        candidates = sum(src.numel() for src, _ in blocks)
        edges = radius(points, points, 10.0).size(1)
        assert candidates <= 3.5 * edges, (side, candidates, edges)
        assert candidates < 0.2 * n * n
