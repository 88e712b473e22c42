"""Unit tests of gamdtp/modules: geometry, encoders, sparse edge builders and Mamba orders, heads."""

from __future__ import annotations

import math

import pytest
import torch

from gamdtp.modules.edges import (
    QueryLayout,
    agent_sequences,
    distance_rank,
    expand_over_modes,
    grouped_radius,
    grouped_radius_graph,
    lane_relation_edges,
    mode_edges,
    mode_sequences,
    temporal_pair_edges,
    temporal_sequences,
)
from gamdtp.modules.embeddings import RelativeEdgeEncoder, agent_motion_features, frame_heading
from gamdtp.modules.geometry import relative_pose, rotate, to_global, to_local, wrap_angle
from gamdtp.modules.heads import anchor_frame
from gamdtp.modules.mamba_block import MambaBlock
from gamdtp.modules.quality import QualityScore, running_max_over_agents

MAMBA = {"d_state": 8, "head_dim": 8, "chunk_size": 4}


def edge_set(edge_index: torch.Tensor) -> set[tuple[int, int]]:
    return set(map(tuple, edge_index.t().tolist()))


def example_layout(num_modes: int = 3) -> QueryLayout:
    g = torch.Generator().manual_seed(0)
    visible = torch.rand(6, 5, generator=g) > 0.3  # [N, H]
    visible[5] = False  # an agent with no pair
    scene = torch.tensor([0, 0, 0, 1, 1, 1])
    return QueryLayout.from_visibility(visible, scene, num_modes, num_scenes=2)


def test_relative_pose_hand_case_and_zero_vector() -> None:
    # source 1 m ahead-left of a destination heading north (+y): seen at +x/-y rotated into its frame
    geometry = relative_pose(
        torch.tensor([[0.0, 2.0]]), torch.tensor([math.pi]), torch.tensor([[1.0, 2.0]]), torch.tensor([math.pi / 2])
    )
    assert geometry[0].tolist() == pytest.approx([1.0, math.pi / 2, math.pi / 2], abs=1e-6)
    # coincident poses: direction exactly 0 whatever the frame (no +-pi from signed zeros)
    same = relative_pose(torch.zeros(3, 2), torch.zeros(3), torch.zeros(3, 2), torch.tensor([0.3, -2.0, 3.1]))
    assert torch.equal(same[:, 1], torch.zeros(3))


def test_local_global_round_trip_and_wrap() -> None:
    points = torch.randn(4, 7, 2)
    position, heading = torch.randn(4, 2), torch.randn(4) * 3
    assert torch.allclose(to_global(to_local(points, position, heading), position, heading), points, atol=1e-5)
    assert torch.allclose(
        rotate(torch.tensor([[1.0, 0.0]]), torch.tensor([math.pi / 2])), torch.tensor([[0.0, 1.0]]), atol=1e-7
    )
    angles = torch.tensor([math.pi, -math.pi, 3 * math.pi + 0.1, -0.2])
    wrapped = wrap_angle(angles)
    assert ((wrapped >= -math.pi) & (wrapped < math.pi)).all()
    assert torch.allclose(torch.cos(wrapped), torch.cos(angles), atol=1e-6)


def test_motion_features_are_rotation_invariant() -> None:
    velocity, heading = torch.randn(8, 2) * 3, torch.randn(8)
    velocity[0] = 0.0
    known = torch.ones(8, dtype=torch.bool)
    size = torch.ones(8)
    features = agent_motion_features(velocity, heading, known, size * 4, size * 2, known)
    turned = agent_motion_features(rotate(velocity, torch.tensor(1.3)), heading + 1.3, known, size * 4, size * 2, known)
    assert torch.allclose(features, turned, atol=1e-5)
    assert features[0, :3].tolist() == [0.0, 1.0, 0.0]  # zero speed: phi = 0
    assert torch.allclose(features[:, 0], velocity.norm(dim=-1), atol=1e-6)


def test_frame_heading_fallbacks() -> None:
    heading = torch.tensor([0.5, 0.0, 0.0])
    velocity = torch.tensor([[1.0, 0.0], [0.0, 2.0], [0.01, 0.0]])
    got = frame_heading(heading, torch.tensor([True, False, False]), velocity, torch.ones(3, dtype=torch.bool))
    assert got.tolist() == pytest.approx([0.5, math.pi / 2, 0.0])


def test_edge_encoder_checks_columns() -> None:
    encoder = RelativeEdgeEncoder(8, extra_dim=1)
    assert encoder(torch.randn(5, 3), torch.randn(5, 1)).shape == (5, 8)
    with pytest.raises(ValueError, match="extra"):
        encoder(torch.randn(5, 3))


def test_layout_pairs() -> None:
    layout = example_layout()
    for p in range(layout.num_pairs):
        assert layout.pair_index[layout.agent[p], layout.step[p]] == p
    assert (layout.pair_index >= 0).sum() == layout.num_pairs
    assert layout.group.tolist() == (layout.scene * 5 + layout.step).tolist()


@pytest.mark.parametrize("min_offset,max_offset", [(0, 2), (1, 3), (1, 10)])
def test_temporal_pair_edges_against_a_loop(min_offset: int, max_offset: int) -> None:
    layout = example_layout()
    idx = layout.pair_index
    expected = set()
    for n in range(idx.size(0)):
        for t in range(idx.size(1)):
            for s in range(idx.size(1)):
                if idx[n, t] >= 0 and idx[n, s] >= 0 and min_offset <= t - s <= max_offset:
                    expected.add((int(idx[n, s]), int(idx[n, t])))
    edges = temporal_pair_edges(layout, min_offset, max_offset)
    assert edge_set(edges) == expected and edges.size(1) == len(expected)


def test_mode_edges_and_expansion() -> None:
    edges = mode_edges(2, 3)
    expected = {(p * 3 + a, p * 3 + b) for p in range(2) for a in range(3) for b in range(3) if a != b}
    assert edge_set(edges) == expected and edges.size(1) == len(expected)
    pair_edges = torch.tensor([[0, 2], [1, 1]])
    assert edge_set(expand_over_modes(pair_edges, 2)) == {(0, 2), (1, 3), (4, 2), (5, 3)}
    assert edge_set(expand_over_modes(pair_edges, 2, source_is_query=False)) == {(0, 2), (0, 3), (2, 2), (2, 3)}


def test_grouped_radius_against_brute_force() -> None:
    g = torch.Generator().manual_seed(1)
    points = torch.rand(30, 2, generator=g) * 10
    group = torch.randint(0, 3, (30,), generator=g)  # unsorted groups
    got = edge_set(grouped_radius_graph(points, group, 3.0))
    expected = {
        (j, i)
        for i in range(30)
        for j in range(30)
        if i != j and group[i] == group[j] and (points[i] - points[j]).pow(2).sum() < 9.0
    }
    assert got == expected
    lanes, lane_group = torch.rand(12, 2, generator=g) * 10, torch.randint(0, 3, (12,), generator=g)
    got = edge_set(grouped_radius(lanes, lane_group, points, group, 2.5))
    expected = {
        (j, i)
        for i in range(30)
        for j in range(12)
        if group[i] == lane_group[j] and (points[i] - lanes[j]).pow(2).sum() < 2.5**2
    }
    assert got == expected


def test_temporal_and_mode_sequences() -> None:
    layout = example_layout(num_modes=2)
    sequences = temporal_sequences(layout)
    seen = sequences[sequences >= 0]
    assert sorted(seen.tolist()) == list(range(layout.num_queries))
    for row in sequences.tolist():
        q = [x for x in row if x >= 0]
        pairs = [x // 2 for x in q]
        assert len({int(layout.agent[p]) for p in pairs}) == 1 and len({x % 2 for x in q}) == 1
        steps = [int(layout.step[p]) for p in pairs]
        assert steps == sorted(steps) and len(set(steps)) == len(steps)  # causal: ascending time
    assert mode_sequences(layout).tolist() == torch.arange(layout.num_queries).view(-1, 2).tolist()


def test_distance_rank_and_agent_sequences() -> None:
    layout = example_layout(num_modes=2)
    g = torch.Generator().manual_seed(2)
    position = torch.randn(layout.num_pairs, 2, generator=g) * 5
    focal = layout.agent == 0  # scene 0 has a focal agent, scene 1 none
    rank = distance_rank(layout, position, focal)
    for group in layout.group.unique().tolist():
        members = (layout.group == group).nonzero().flatten().tolist()
        focal_members = [p for p in members if focal[p]]
        ref = position[focal_members[0]] if focal_members else position[members].mean(0)
        order = sorted(members, key=lambda p: (float((position[p] - ref).norm()), p))
        assert [int(rank[p]) for p in order] == list(range(len(members)))
    sequences = agent_sequences(layout, rank)
    for row in sequences.tolist():
        pairs = [x // 2 for x in row if x >= 0]
        assert len({int(layout.group[p]) for p in pairs}) == 1
        assert [int(rank[p]) for p in pairs] == list(range(len(pairs)))


def test_lane_relation_edges_multi_hop() -> None:
    chain = torch.tensor([[0, 1, 2, 3], [1, 2, 3, 0]])  # a ring of 4 lanes: predecessor relation
    left = torch.tensor([[2], [1]])
    edges, relation, hop = lane_relation_edges([left, chain], 4, [1, 2])
    rows = {(int(s), int(d), int(r), int(h)) for (s, d), r, h in zip(edges.t().tolist(), relation, hop)}
    expected = {(2, 1, 0, 1)} | {(i, (i + 1) % 4, 1, 1) for i in range(4)} | {(i, (i + 2) % 4, 1, 2) for i in range(4)}
    assert rows == expected
    # 4 hops around a ring of 4 reach the lane itself (dropped) and keep the smallest hop count
    edges, relation, hop = lane_relation_edges([chain], 4, [4])
    assert edges.size(1) == 12 and (edges[0] != edges[1]).all()
    assert sorted(hop.tolist()) == [1] * 4 + [2] * 4 + [3] * 4


def test_anchor_frame() -> None:
    trajectory = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.0]], [[0.0, 0.0]] * 4])
    position, heading = anchor_frame(trajectory)
    assert position.tolist() == [[1.0, 2.0], [0.0, 0.0]]
    assert heading.tolist() == pytest.approx([math.pi / 2, 0.0])


def test_mamba_block_is_causal_along_its_sequences() -> None:
    torch.manual_seed(0)
    block = MambaBlock(16, num_layers=2, mamba_kwargs=MAMBA)
    x = torch.randn(9, 16)
    sequences = torch.tensor([[4, 0, 7, -1], [1, 2, 3, 5]])  # node 6 and 8 in no sequence
    out = block(x, sequences)
    changed = x.clone()
    changed[7] += 1.0  # last of the first sequence
    out_changed = block(changed, sequences)
    assert torch.allclose(out_changed[[4, 0]], out[[4, 0]], atol=1e-6)
    assert not torch.allclose(out_changed[7], out[7])
    assert torch.allclose(out_changed[[1, 2, 3, 5, 6, 8]], out[[1, 2, 3, 5, 6, 8]], atol=1e-6)
    assert torch.equal(out[[6, 8]], x[[6, 8]])  # not in a sequence: unchanged residual
    assert torch.equal(MambaBlock(16, num_layers=0)(x, sequences), x)


def test_quality_score_shapes_and_running_max() -> None:
    torch.manual_seed(0)
    head = QualityScore(16, MAMBA)
    assert head(torch.randn(6, 16), torch.tensor([[0, 1, 2], [3, 4, 5]])).shape == (6,)
    values = torch.tensor([[1.0], [3.0], [2.0], [5.0]])
    valid = torch.tensor([[True], [True], [True], [False]])
    batch = torch.tensor([0, 1, 0, 0])
    assert running_max_over_agents(values, valid, batch).flatten().tolist() == [1.0, 3.0, 2.0, 2.0]
