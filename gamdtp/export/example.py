"""A synthetic scene to export with: every size the exported graph treats as dynamic is at least 2.

``torch.export`` specialises a dimension whose example size is 0 or 1, so the example must have
several agents, steps, lanes, pieces, edges of every kind and sequences of every order; the graph
then runs on scenes of any size (one agent, no lanes included). Only shapes and dtypes of the
example matter.
"""

from __future__ import annotations

import math

import numpy as np

from datamodules.graph import ScenarioData, build_graph
from datamodules.scenario import RawScenario


def example_scene(num_historical_steps: int, num_future_steps: int, seed: int = 0) -> ScenarioData:
    """Five agents on arcs (one seen only from the middle of the history), seven lanes in a ring, each
    with a left and a right boundary, lane neighbours and predecessors / successors."""
    rng = np.random.default_rng(seed)
    h, t = num_historical_steps, num_historical_steps + num_future_steps
    num_agents, num_lanes = 5, 7
    start = rng.normal(0.0, 6.0, (num_agents, 2))
    speed = rng.uniform(2.0, 6.0, num_agents)
    yaw = rng.uniform(-math.pi, math.pi, num_agents)[:, None] + 0.05 * np.arange(t)  # [N, T]
    velocity = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None, None]  # [N, T, 2]
    position = start[:, None] + np.cumsum(velocity * 0.1, axis=1)  # [N, T, 2]
    visible = np.ones((num_agents, t), dtype=bool)
    visible[-1, : max(h // 2, 1)] = False  # an agent that appears late
    nan2 = np.where(visible[..., None], 0.0, np.nan)
    angle = np.arange(num_lanes) * 2 * math.pi / num_lanes
    unit = np.stack([np.cos(angle + math.pi / 2), np.sin(angle + math.pi / 2)], -1)  # [M, 2] along the ring
    normal = np.stack([-unit[:, 1], unit[:, 0]], -1)
    lane_start = 12.0 * np.stack([np.cos(angle), np.sin(angle)], -1)  # [M, 2]
    center = lane_start[:, None] + np.linspace(0.0, 10.0, 5)[None, :, None] * unit[:, None]  # [M, 5, 2]
    polylines = [c + side * 1.8 * n for c, n in zip(center, normal) for side in (1, -1)]
    ring = np.arange(num_lanes)
    following = np.stack([ring, (ring + 1) % num_lanes])  # lane i precedes lane i + 1
    neighbour = np.stack([ring, (ring + 3) % num_lanes])
    return build_graph(
        RawScenario(
            dataset="av2",
            split="export",
            scenario_id="export-example",
            city="synthetic",
            num_historical_steps=h,
            num_future_steps=num_future_steps,
            timestamps=np.arange(t) * 0.1,
            agent_track_ids=[f"track{i}" for i in range(num_agents)],
            agent_ids=np.arange(num_agents, dtype=np.int64),
            agent_position=position + nan2,
            agent_heading=np.where(visible, yaw, np.nan),
            agent_velocity=velocity + nan2,
            agent_visible=visible,
            agent_type=np.arange(num_agents) % 4,
            agent_category=np.full(num_agents, 2),
            agent_length=np.full(num_agents, 4.5),
            agent_width=np.full(num_agents, 2.0),
            focal_index=0,
            av_index=1,
            agent_scored=np.ones(num_agents, dtype=bool),
            lane_ids=np.arange(num_lanes, dtype=np.int64),
            lane_centerline_offsets=np.arange(num_lanes + 1, dtype=np.int64) * 5,
            lane_centerline_points=center.reshape(-1, 2),
            lane_type=ring % 3,
            lane_is_intersection=ring % 2,
            lane_turn_direction=ring % 3,
            lane_traffic_control=ring % 2,
            polyline_offsets=np.arange(2 * num_lanes + 1, dtype=np.int64) * 5,
            polyline_points=np.concatenate(polylines),
            polyline_lane=np.repeat(ring, 2),
            polyline_side=np.tile([0, 2], num_lanes),
            lane_left=neighbour,
            lane_right=neighbour[::-1],
            lane_predecessor=following,
            lane_successor=following[::-1],
        )
    )
