"""Hypothesis strategies for adversarial :class:`~datamodules.scenario.RawScenario` records.

:func:`raw_scenarios` draws the structure that matters for robustness explicitly (so hypothesis
shrinks it): the number of agents and lanes, every agent's visibility over all ``T`` steps, where the
scene is (near the world origin or at 1e5 m), whether agents stand still (heading then comes from a
zero displacement) and whether headings, velocities and sizes are known. The continuous values
come from a numpy generator seeded by a drawn integer. :func:`every_visibility_pattern` builds the
scene whose agents cover all ``2 ** T`` visibility patterns.
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import strategies as st

from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, RawScenario

NAN = float("nan")
CENTRES = {"origin": (0.0, 0.0), "city": (2500.0, -700.0), "far": (1.0e5, -1.0e5)}
MOTIONS = ("moving", "stationary", "mixed")
KNOWN = ("known", "unknown", "mixed")


def _known(rng: np.random.Generator, mode: str, shape: tuple[int, ...]) -> np.ndarray:
    if mode == "known":
        return np.ones(shape, dtype=bool)
    if mode == "unknown":
        return np.zeros(shape, dtype=bool)
    return rng.random(shape) < 0.5


def make_scenario(
    visible: np.ndarray,
    num_historical_steps: int,
    *,
    num_lanes: int = 2,
    centre: str = "city",
    motion: str = "mixed",
    heading_known: str = "mixed",
    velocity_known: str = "mixed",
    far_agents: bool = False,
    focal: bool = True,
    seed: int = 0,
) -> RawScenario:
    """A valid scene with the agents' visibility ``visible [N, T]`` and the given properties.

    ``far_agents`` puts every agent but the first about 5 km from the map; ``motion="stationary"``
    keeps every agent at one position with zero velocity.
    """
    rng = np.random.default_rng(seed)
    n, t = visible.shape
    f = t - num_historical_steps
    centre_xy = np.asarray(CENTRES[centre])
    start = centre_xy + rng.normal(0.0, 15.0, (n, 2))  # [N, 2]
    if far_agents and n > 1:
        angle = rng.uniform(-np.pi, np.pi, n - 1)
        start[1:] = centre_xy + 5000.0 * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    speed = rng.uniform(0.5, 15.0, n)  # [N]
    if motion == "stationary":
        speed[:] = 0.0
    elif motion == "mixed":
        speed[rng.random(n) < 0.5] = 0.0
    yaw = rng.uniform(-np.pi, np.pi, n)[:, None] + np.cumsum(rng.normal(0.0, 0.1, (n, t)), axis=1)  # [N, T]
    step_velocity = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1) * speed[:, None, None]  # [N, T, 2]
    position = start[:, None] + np.cumsum(step_velocity * 0.1, axis=1)  # [N, T, 2]
    heading = np.where(visible & _known(rng, heading_known, (n, t)), yaw, NAN)
    velocity = np.where((visible & _known(rng, velocity_known, (n, t)))[..., None], step_velocity, NAN)
    lane_start = centre_xy + rng.normal(0.0, 20.0, (num_lanes, 2))
    lane_yaw = rng.uniform(-np.pi, np.pi, num_lanes)
    unit = np.stack([np.cos(lane_yaw), np.sin(lane_yaw)], axis=-1)  # [M, 2]
    num_points = rng.integers(2, 6, num_lanes)  # [M]
    centerlines = [s + np.linspace(0.0, 25.0, k)[:, None] * u for s, u, k in zip(lane_start, unit, num_points)]
    normal = unit[:, ::-1] * np.array([-1.0, 1.0])
    boundaries = [c + side * 1.75 * nrm for c, nrm in zip(centerlines, normal) for side in (1.0, -1.0)]
    ring = np.arange(num_lanes, dtype=np.int64)
    successor = np.stack([ring, (ring + 1) % num_lanes]) if num_lanes > 1 else np.zeros((2, 0), dtype=np.int64)
    size_known = rng.random(n) < 0.8
    return RawScenario(
        dataset="av2",
        split="train",
        scenario_id=f"scene-{seed}-{n}-{num_lanes}",
        city="hypothesis",
        num_historical_steps=num_historical_steps,
        num_future_steps=f,
        timestamps=np.arange(t) * 0.1 + 7.0,
        agent_track_ids=[f"a{i}" for i in range(n)],
        agent_ids=np.arange(n, dtype=np.int64),
        agent_position=np.where(visible[..., None], position, NAN),
        agent_heading=heading,
        agent_velocity=velocity,
        agent_visible=visible.copy(),
        agent_type=rng.integers(0, len(AGENT_TYPES), n),
        agent_category=rng.integers(0, len(AGENT_CATEGORIES), n),
        agent_length=np.where(size_known, rng.uniform(0.5, 12.0, n), NAN),
        agent_width=np.where(size_known, rng.uniform(0.5, 3.0, n), NAN),
        focal_index=0 if focal else -1,
        av_index=n - 1 if n > 1 else -1,
        agent_scored=rng.random(n) < 0.7,
        lane_ids=ring + 500,
        lane_centerline_offsets=np.concatenate([[0], np.cumsum(num_points)]).astype(np.int64),
        lane_centerline_points=np.concatenate(centerlines).reshape(-1, 2) if num_lanes else np.zeros((0, 2)),
        lane_type=rng.integers(-1, 5, num_lanes),
        lane_is_intersection=rng.integers(-1, 2, num_lanes),
        lane_turn_direction=rng.integers(-1, 3, num_lanes),
        lane_traffic_control=rng.integers(-1, 2, num_lanes),
        polyline_offsets=np.concatenate([[0], np.cumsum(np.repeat(num_points, 2))]).astype(np.int64),
        polyline_points=np.concatenate(boundaries).reshape(-1, 2) if num_lanes else np.zeros((0, 2)),
        polyline_lane=np.repeat(ring, 2),
        polyline_side=np.tile(np.array([0, 2], dtype=np.int64), num_lanes),
        lane_left=successor[:, :1],
        lane_right=successor[::-1, :1],
        lane_predecessor=successor[::-1],
        lane_successor=successor,
        source_files=("hypothesis",),
    )


@st.composite
def visibilities(draw: st.DrawFn, num_agents: int, num_steps: int, num_historical_steps: int) -> np.ndarray:
    """``[N, T]`` bool; the first agent is seen at one historical step at least (so the scene has an agent)."""
    rows = draw(
        st.lists(
            st.lists(st.booleans(), min_size=num_steps, max_size=num_steps), min_size=num_agents, max_size=num_agents
        )
    )
    visible = np.array(rows, dtype=bool).reshape(num_agents, num_steps)
    if not visible[0, :num_historical_steps].any():
        visible[0, draw(st.integers(0, num_historical_steps - 1))] = True
    return visible


@st.composite
def raw_scenarios(
    draw: st.DrawFn,
    num_historical_steps: int,
    num_future_steps: int,
    *,
    min_agents: int = 1,
    max_agents: int = 6,
    max_lanes: int = 3,
) -> RawScenario:
    """One adversarial scene (see the module docstring)."""
    t = num_historical_steps + num_future_steps
    num_agents = draw(st.integers(min_agents, max_agents))
    return make_scenario(
        draw(visibilities(num_agents, t, num_historical_steps)),
        num_historical_steps,
        num_lanes=draw(st.integers(0, max_lanes)),
        centre=draw(st.sampled_from(sorted(CENTRES))),
        motion=draw(st.sampled_from(MOTIONS)),
        heading_known=draw(st.sampled_from(KNOWN)),
        velocity_known=draw(st.sampled_from(KNOWN)),
        far_agents=draw(st.booleans()),
        focal=draw(st.booleans()),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def every_visibility_pattern(num_historical_steps: int, num_future_steps: int, **options: object) -> RawScenario:
    """A scene with one agent per visibility pattern of the ``T`` steps (``2 ** T`` agents; those
    never seen in the history are dropped by the graph builder)."""
    t = num_historical_steps + num_future_steps
    visible = np.array(list(itertools.product([False, True], repeat=t)), dtype=bool)[::-1]  # [2**T, T]
    return make_scenario(visible, num_historical_steps, **options)  # type: ignore[arg-type]
