"""Transforms: mirror geometry by hand and by construction, occlusions, targets against a loop."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from raw_scenarios import hand_made_raw, random_raw

from datamodules.graph import (
    AGENT,
    EDGE_TYPES,
    LANE,
    LANE_PIECE,
    LANE_RELATIONS,
    PIECE_TO_LANE,
    ScenarioData,
    build_graph,
)
from datamodules.scenario import POLYLINE_SIDES
from datamodules.transforms import (
    AgentOcclusion,
    HorizontalFlip,
    LaneOcclusion,
    TargetBuilder,
    horizontal_flip,
    wrap_angle,
)

LEFT, RIGHT = POLYLINE_SIDES.index("left"), POLYLINE_SIDES.index("right")


def _close(actual: torch.Tensor, expected) -> None:
    torch.testing.assert_close(actual, torch.as_tensor(expected, dtype=actual.dtype), atol=1e-5, rtol=0)


def _angles_close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    assert (wrap_angle(actual - expected).abs() < 1e-5).all()


def _assert_same(first: ScenarioData, second: ScenarioData) -> None:
    for store in first.stores:
        other = second[store._key] if store._key else second._global_store
        assert set(store.keys()) == set(other.keys())
        for name, value in store.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                if name == "heading":
                    _angles_close(value, other[name])
                else:
                    torch.testing.assert_close(value, other[name], atol=1e-5, rtol=0)
            elif isinstance(value, torch.Tensor):
                assert torch.equal(value, other[name]), name
            else:
                assert value == other[name], name


def _graph(seed: int) -> ScenarioData:
    return TargetBuilder(1)(build_graph(random_raw(seed)))


@pytest.mark.parametrize("seed", range(6))
def test_flipping_twice_is_the_identity(seed: int) -> None:
    data = _graph(seed)
    _assert_same(horizontal_flip(horizontal_flip(_graph(seed))), data)


def test_flipped_hand_made_scene_by_hand() -> None:
    data = horizontal_flip(build_graph(hand_made_raw()))
    _close(data.origin, [[-12.0, 20.0]])
    agent, lane, piece = data[AGENT], data[LANE], data[LANE_PIECE]
    _close(agent.position[0], [[2.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [-2.0, 0.0]])
    _close(agent.position[1, 1:], [[12.0, -14.0], [12.0, -13.0], [12.0, -12.0], [12.0, -11.0]])
    _angles_close(agent.heading[0], torch.full((5,), math.pi))
    _close(agent.heading[1], [0.0] + [math.pi / 2] * 4)
    _close(agent.heading[2], [0.0] * 5)  # unknown headings stay 0
    _close(agent.velocity[0], [[-10.0, 0.0]] * 5)
    _close(agent.velocity[1, 1:], [[0.0, 10.0]] * 4)
    _close(lane.position, [[9.0, -16.0], [2.0, -20.0], [0.0, -23.0]])
    _angles_close(lane.heading, torch.tensor([math.pi / 2, math.pi, math.pi]))
    _angles_close(piece.heading[:3], torch.tensor([math.atan2(4.0, -3.0)] * 2 + [math.pi / 2]))
    _close(piece.position[0], [11.5, -18.0])
    assert piece.side.tolist() == [2, 1, 1, 0, 0, 1]
    assert lane.turn_direction.tolist() == [2, 1, 0]  # left <-> right, none stays
    assert data[LANE, "left", LANE].edge_index.tolist() == [[0], [1]]
    assert data[LANE, "right", LANE].edge_index.tolist() == [[1], [0]]
    assert data[LANE, "successor", LANE].edge_index.tolist() == [[2, 0], [1, 1]]


def _cross(direction: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    return direction[:, 0] * offset[:, 1] - direction[:, 1] * offset[:, 0]


def _check_left_is_left(data: ScenarioData) -> None:
    """Left neighbours and left boundaries lie to the left of a lane's direction (cross product > 0)."""
    lane, piece = data[LANE], data[LANE_PIECE]
    direction = torch.stack([torch.cos(lane.heading), torch.sin(lane.heading)], dim=1)  # [M, 2]
    for relation, sign in (("left", 1.0), ("right", -1.0)):
        source, target = data[LANE, relation, LANE].edge_index
        assert len(source) > 0
        assert (sign * _cross(direction[target], lane.position[source] - lane.position[target]) > 0).all(), relation
    pieces, lanes = data[PIECE_TO_LANE].edge_index
    for side, sign in ((LEFT, 1.0), (RIGHT, -1.0)):
        chosen = piece.side[pieces] == side
        offset = piece.position[pieces[chosen]] - lane.position[lanes[chosen]]
        assert (sign * _cross(direction[lanes[chosen]], offset) > 0).all()


def test_flipped_real_format_scene_keeps_left_on_the_left(tmp_path: Path) -> None:
    pytest.importorskip("av2")
    from synthetic_av2 import write_av2_scenario

    from datamodules.readers.av2 import read_av2_scenario

    folder = write_av2_scenario(tmp_path, seed=2, num_lanes_across=3, num_segments_along=1, rotation=0.9)
    data = build_graph(read_av2_scenario(folder, split="train"))
    _check_left_is_left(data)
    flipped = horizontal_flip(build_graph(read_av2_scenario(folder, split="train")))
    _check_left_is_left(flipped)
    # a left neighbour becomes a right neighbour
    assert torch.equal(flipped[LANE, "right", LANE].edge_index, data[LANE, "left", LANE].edge_index)


def test_relative_angles_are_negated_by_the_flip() -> None:
    data = _graph(4)
    flipped = horizontal_flip(_graph(4))
    known = data[AGENT].velocity_mask & (data[AGENT].velocity.norm(dim=-1) > 0)

    def relative(graph: ScenarioData) -> torch.Tensor:
        velocity = graph[AGENT].velocity
        return wrap_angle(torch.atan2(velocity[..., 1], velocity[..., 0]) - graph[AGENT].heading)[known]

    _angles_close(relative(flipped), -relative(data))


def test_flip_probability_and_no_mutation_of_the_input() -> None:
    data = build_graph(hand_made_raw())
    before = data[AGENT].position.clone()
    flipped = HorizontalFlip(1.0)(data)
    assert torch.equal(data[AGENT].position, before)
    _close(flipped[AGENT].position[0, 0], [2.0, 0.0])
    assert torch.equal(HorizontalFlip(0.0)(data)[AGENT].position, before)
    with pytest.raises(ValueError):
        HorizontalFlip(1.5)


@pytest.mark.parametrize("keep_current_step", [False, True])
def test_agent_occlusion_hides_the_ratio_of_historical_cells(keep_current_step: bool) -> None:
    data = build_graph(random_raw(8, num_historical_steps=6, num_future_steps=3))
    h = data.num_historical_steps
    agent = data[AGENT]
    visible_before = agent.visible_mask.clone()
    candidates = visible_before[:, : h - 1 if keep_current_step else h]
    occluded = AgentOcclusion(0.5, keep_current_step)(data)[AGENT]
    hidden = visible_before & ~occluded.visible_mask  # [N, T]
    assert int(hidden.sum()) == int(0.5 * int(candidates.sum())) > 0
    assert not hidden[:, h - (1 if keep_current_step else 0) :].any()
    assert not (occluded.visible_mask & ~visible_before).any()
    assert (occluded.position[hidden] == 0).all() and (occluded.heading[hidden] == 0).all()
    assert (occluded.velocity[hidden] == 0).all()
    assert not (occluded.heading_mask & hidden).any() and not (occluded.velocity_mask & hidden).any()
    kept = ~hidden
    assert torch.equal(occluded.position[kept], agent.position[kept])
    assert torch.equal(agent.visible_mask, visible_before)  # the input is untouched


def test_lane_occlusion_drops_edges_from_occluded_sources() -> None:
    data = build_graph(random_raw(9))
    while data[LANE].num_nodes < 4:
        data = build_graph(random_raw(int(torch.randint(10, 100, ()))))
    num_lanes = data[LANE].num_nodes
    occluded = LaneOcclusion(0.5)(data)
    visible = occluded[LANE].visible_mask
    assert int((~visible).sum()) == int(0.5 * num_lanes)
    for relation in LANE_RELATIONS:
        kept = [tuple(edge) for edge in data[LANE, relation, LANE].edge_index.T.tolist() if visible[edge[0]]]
        assert occluded[LANE, relation, LANE].edge_index.T.tolist() == [list(edge) for edge in kept]
    assert torch.equal(occluded[PIECE_TO_LANE].edge_index, data[PIECE_TO_LANE].edge_index)
    assert LaneOcclusion(0.0)(data)[LANE].visible_mask.all()
    assert set(occluded.edge_types) == set(EDGE_TYPES)


def _naive_targets(data: ScenarioData, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    h, f = data.num_historical_steps, data.num_future_steps
    agent = data[AGENT]
    num_agents = agent.num_nodes
    target = torch.zeros(num_agents, h, f, 2)
    target_mask = torch.zeros(num_agents, h, f, dtype=torch.bool)
    predict_mask = torch.zeros(num_agents, h, dtype=torch.bool)
    for i in range(num_agents):
        for t in range(h):
            for k in range(f):
                if agent.visible_mask[i, t + 1 + k]:
                    target[i, t, k] = agent.position[i, t + 1 + k]
                    target_mask[i, t, k] = True
            predict_mask[i, t] = t >= n - 1 and all(bool(agent.visible_mask[i, j]) for j in range(t - n + 1, t + 1))
    return target, target_mask, predict_mask


@pytest.mark.parametrize(("seed", "n"), [(0, 1), (1, 2), (2, 3), (3, 5)])
def test_target_builder_matches_a_naive_loop(seed: int, n: int) -> None:
    data = TargetBuilder(n)(build_graph(random_raw(seed)))
    target, target_mask, predict_mask = _naive_targets(data, n)
    agent = data[AGENT]
    assert agent.target.shape == (agent.num_nodes, data.num_historical_steps, data.num_future_steps, 2)
    assert torch.equal(agent.target, target)
    assert torch.equal(agent.target_mask, target_mask)
    assert torch.equal(agent.predict_mask, predict_mask)


def test_target_builder_hand_made_scene() -> None:
    agent = TargetBuilder(2)(build_graph(hand_made_raw()))[AGENT]
    _close(agent.target[0, 2], [[1.0, 0.0], [2.0, 0.0]])  # focal agent at the current step
    assert agent.predict_mask.tolist() == [[False, True, True], [False, False, True], [False, False, False]]


def test_target_builder_rejects_bad_window() -> None:
    with pytest.raises(ValueError):
        TargetBuilder(0)
    with pytest.raises(ValueError, match="exceeds"):
        TargetBuilder(6)(build_graph(random_raw(0)))
