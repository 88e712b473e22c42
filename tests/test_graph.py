"""The HeteroData layout: values by hand, batching of node pointers, cache round trip."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from raw_scenarios import hand_made_raw, random_raw
from torch_geometric.data import Batch
from torch_geometric.loader import DataLoader

from datamodules.graph import (
    AGENT,
    EDGE_TYPES,
    LANE,
    LANE_PIECE,
    PIECE_TO_LANE,
    ScenarioData,
    build_graph,
    graph_from_dict,
    graph_to_dict,
    node_scenes,
)


def _close(actual: torch.Tensor, expected: list | float) -> None:
    torch.testing.assert_close(actual, torch.tensor(expected, dtype=actual.dtype), atol=1e-5, rtol=0)


def test_hand_made_scene_graph_level() -> None:
    data = build_graph(hand_made_raw())
    assert isinstance(data, ScenarioData)
    assert (data.dataset, data.split, data.scenario_id, data.city, data.case_id) == (
        "av2",
        "val",
        "hand-made",
        "nowhere",
        -1,
    )
    assert data.origin.dtype == torch.float64
    _close(data.origin, [[12.0, 20.0]])
    assert (data.num_historical_steps, data.num_future_steps) == (3, 2)
    _close(data.timestamps, [[-0.25, -0.15, 0.0, 0.1, 0.2]])


def test_hand_made_scene_agents() -> None:
    agent = build_graph(hand_made_raw())[AGENT]
    assert agent.num_nodes == 3  # agent 2 is visible in the future only
    assert agent.id.tolist() == [7, -1, 11] and agent.id.dtype == torch.int64
    assert agent.track_id == ["7", "AV", "11"]
    _close(agent.position[0], [[-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    _close(agent.position[1], [[0.0, 0.0], [-12.0, -14.0], [-12.0, -13.0], [-12.0, -12.0], [-12.0, -11.0]])
    _close(agent.position[2], [[18.0, 5.0]] + [[0.0, 0.0]] * 4)
    assert agent.position.dtype == torch.float32
    assert agent.visible_mask.tolist() == [[True] * 5, [False] + [True] * 4, [True] + [False] * 4]
    assert agent.heading_mask.tolist() == [[True] * 5, [False] + [True] * 4, [False] * 5]
    assert agent.velocity_mask.tolist() == agent.heading_mask.tolist()
    half_pi = math.pi / 2
    _close(agent.heading, [[0.0] * 5, [0.0] + [half_pi] * 4, [0.0] * 5])
    _close(agent.velocity[0], [[10.0, 0.0]] * 5)
    _close(agent.velocity[1], [[0.0, 0.0]] + [[0.0, 10.0]] * 4)
    _close(agent.velocity[2], [[0.0, 0.0]] * 5)
    assert agent.type.tolist() == [0, 0, 1] and agent.category.tolist() == [3, 1, 0]
    _close(agent.length, [4.5, 0.0, 0.0])
    _close(agent.width, [2.0, 0.0, 0.5])
    assert agent.size_mask.tolist() == [True, False, False]
    assert agent.focal_mask.tolist() == [True, False, False]
    assert agent.scored_mask.tolist() == [True, False, False]
    assert agent.av_mask.tolist() == [False, True, False]


def test_hand_made_scene_lanes_and_pieces() -> None:
    data = build_graph(hand_made_raw())
    lane, piece = data[LANE], data[LANE_PIECE]
    assert lane.num_nodes == 3 and lane.id.tolist() == [100, 101, 102]
    _close(lane.position, [[-9.0, -16.0], [-2.0, -20.0], [0.0, -23.0]])
    _close(lane.heading, [math.pi / 2, 0.0, 0.0])
    _close(lane.length, [11.0, 2.0, 10.0])
    assert lane.type.tolist() == [0, 1, -1]
    assert lane.is_intersection.tolist() == [1, 0, -1]
    assert lane.turn_direction.tolist() == [1, 2, 0]
    assert lane.traffic_control.tolist() == [0, 1, -1]
    assert lane.visible_mask.tolist() == [True, True, True]
    assert piece.num_nodes == 6  # the one-point polyline gives no piece
    _close(piece.position, [[-11.5, -18.0], [-10.5, -18.0], [-9.0, -13.0], [-1.5, -21.0], [-0.5, -21.0], [0.0, -21.5]])
    slope = math.atan2(4.0, 3.0)
    _close(piece.heading, [slope, slope, math.pi / 2, 0.0, 0.0, -math.pi / 2])
    _close(piece.length, [5.0, 5.0, 6.0, 1.0, 1.0, 3.0])
    assert piece.side.tolist() == [0, 1, 1, 2, 2, 1]
    assert data[PIECE_TO_LANE].edge_index.tolist() == [[0, 1, 2, 3, 4, 5], [0, 0, 0, 1, 1, 2]]
    assert data[LANE, "left", LANE].edge_index.tolist() == [[1], [0]]
    assert data[LANE, "right", LANE].edge_index.tolist() == [[0], [1]]
    assert data[LANE, "predecessor", LANE].edge_index.tolist() == [[1], [2]]
    assert data[LANE, "successor", LANE].edge_index.tolist() == [[2, 0], [1, 1]]
    assert set(data.edge_types) == set(EDGE_TYPES)


def test_origin_falls_back_to_mean_of_agents_visible_now() -> None:
    raw = hand_made_raw()
    raw.focal_index = -1
    data = build_graph(raw)
    _close(data.origin, [[(12.0 + 0.0) / 2, (20.0 + 7.0) / 2]])  # agents 0 and 1 at step 2
    assert not data[AGENT].focal_mask.any()


def test_builder_is_deterministic() -> None:
    first, second = graph_to_dict(build_graph(random_raw(3))), graph_to_dict(build_graph(random_raw(3)))
    assert first.keys() == second.keys()
    for key, value in first.items():
        if isinstance(value, dict):
            for name, item in value.items():
                assert (
                    torch.equal(item, second[key][name])
                    if isinstance(item, torch.Tensor)
                    else item == second[key][name]
                )


def test_short_centerline_is_an_error_naming_the_lane() -> None:
    raw = hand_made_raw()
    raw.lane_centerline_offsets = np.array([0, 3, 3, 9])
    raw.lane_centerline_points = raw.lane_centerline_points[[0, 1, 2, 3, 4, 5, 6, 7, 8]]
    with pytest.raises(ValueError, match="lane id 101 has a centerline of 0 point"):
        build_graph(raw)


def _endpoints(graphs: list[ScenarioData]) -> dict[tuple[str, str, str], torch.Tensor]:
    """Per edge type, [E, 4 + 2] rows (source position, target position, graph, graph) over graphs."""
    rows: dict[tuple[str, str, str], list[torch.Tensor]] = {edge_type: [] for edge_type in EDGE_TYPES}
    for number, data in enumerate(graphs):
        for edge_type in EDGE_TYPES:
            source, _, target = edge_type
            edge_index = data[edge_type].edge_index  # [2, E]
            graph = torch.full((edge_index.shape[1], 2), float(number))
            rows[edge_type].append(
                torch.cat(
                    [_node_key(data[source])[edge_index[0]], _node_key(data[target])[edge_index[1]], graph], dim=1
                )
            )
    return {edge_type: torch.cat(value) for edge_type, value in rows.items()}


def _node_key(store) -> torch.Tensor:
    """A per-node fingerprint: position and heading (distinct for the random scenes)."""
    return torch.cat([store.position, store.heading[:, None]], dim=1)  # [n, 3]


def test_batching_keeps_every_edge_on_its_nodes() -> None:
    graphs = [build_graph(random_raw(seed)) for seed in (1, 2, 5)]
    assert sum(graph[PIECE_TO_LANE].num_edges for graph in graphs) > 0
    expected = _endpoints(graphs)
    batch = next(iter(DataLoader(graphs, batch_size=3, shuffle=False)))
    assert batch.num_graphs == 3
    for edge_type in EDGE_TYPES:
        source, _, target = edge_type
        edge_index = batch[edge_type].edge_index  # [2, E]
        actual = torch.cat(
            [
                _node_key(batch[source])[edge_index[0]],
                _node_key(batch[target])[edge_index[1]],
                batch[source].batch[edge_index[0], None].float(),
                batch[target].batch[edge_index[1], None].float(),
            ],
            dim=1,
        )
        torch.testing.assert_close(actual, expected[edge_type], rtol=0, atol=0)
    assert batch.scenario_id == ["random-1", "random-2", "random-5"]
    assert batch.origin.shape == (3, 2) and batch.timestamps.shape == (3, 9)
    assert batch[AGENT].track_id == [graph[AGENT].track_id for graph in graphs]
    unbatched = Batch.from_data_list(graphs).to_data_list()
    for original, restored in zip(graphs, unbatched):
        for edge_type in EDGE_TYPES:
            assert torch.equal(original[edge_type].edge_index, restored[edge_type].edge_index)


def test_batching_a_scene_without_lanes() -> None:
    raws = [random_raw(seed) for seed in range(12)]
    empty = [raw for raw in raws if raw.num_lanes == 0]
    assert empty, "random_raw should produce a lane-free scene for one of these seeds"
    graphs = [build_graph(raw) for raw in raws[:3] + empty[:1]]
    batch = Batch.from_data_list(graphs)
    assert batch[LANE].num_nodes == sum(raw.num_lanes for raw in raws[:3])
    assert batch[PIECE_TO_LANE].edge_index.shape[0] == 2


def _assert_same_graph(first: ScenarioData, second: ScenarioData) -> None:
    assert first.keys() == second.keys() and set(first.node_types) == set(second.node_types)
    assert set(first.edge_types) == set(second.edge_types)
    for store, other in zip(first.stores, [second[s._key] if s._key else second._global_store for s in first.stores]):
        for name, value in store.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == other[name].dtype and torch.equal(value, other[name]), name
            else:
                assert value == other[name], name


def test_dict_round_trip_through_torch_save_weights_only() -> None:
    data = build_graph(hand_made_raw())
    buffer = io.BytesIO()
    torch.save(graph_to_dict(data), buffer)
    buffer.seek(0)
    restored = graph_from_dict(torch.load(buffer, weights_only=True))
    assert isinstance(restored, ScenarioData)
    _assert_same_graph(data, restored)
    assert restored[AGENT].num_nodes == 3 and restored[LANE_PIECE].num_nodes == 6


def test_graph_to_dict_refuses_numpy_values() -> None:
    data = build_graph(hand_made_raw())
    data[AGENT].extra = np.zeros(3)
    with pytest.raises(TypeError, match="extra"):
        graph_to_dict(data)


def test_node_scenes_single_scenario_and_batch() -> None:
    graphs = [build_graph(random_raw(seed)) for seed in (1, 2, 5)]
    single = node_scenes(graphs[0][AGENT])
    assert single.dtype == torch.long and single.tolist() == [0] * graphs[0][AGENT].num_nodes
    batch = Batch.from_data_list(graphs)
    for store in (AGENT, LANE):
        expected = [i for i, graph in enumerate(graphs) for _ in range(graph[store].num_nodes)]
        assert node_scenes(batch[store]).tolist() == expected
