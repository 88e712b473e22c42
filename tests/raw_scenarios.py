"""Small :class:`RawScenario` records for the graph and transform tests.

``hand_made_raw`` has geometry simple enough to check every value of the built graph by hand;
``random_raw`` gives varied sizes (agents, lanes, pieces, edges) for batching and property tests.
"""

from __future__ import annotations

import numpy as np

from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, RawScenario

NAN = float("nan")


def _flat(polylines: list[list[tuple[float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    lengths = [len(polyline) for polyline in polylines]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    points = np.array([point for polyline in polylines for point in polyline], dtype=np.float64).reshape(-1, 2)
    return offsets, points


def hand_made_raw() -> RawScenario:
    """3 historical + 2 future steps, 4 agents (one only in the future), 3 lanes, 5 polylines.

    Agents: 0 focal vehicle at (10 + t, 20), heading 0, velocity (10, 0), 4.5 x 2 m;
    1 the AV at (0, 5 + t) for t >= 1, heading pi/2, velocity (0, 10), size unknown;
    2 visible at step 4 only (dropped: never visible in the history);
    3 a pedestrian visible at step 0 only, heading and velocity unknown.
    The origin is therefore the focal agent at step 2: (12, 20).
    """
    h, f = 3, 2
    t = h + f
    steps = np.arange(t, dtype=np.float64)
    position = np.full((4, t, 2), NAN)
    heading = np.full((4, t), NAN)
    velocity = np.full((4, t, 2), NAN)
    visible = np.zeros((4, t), dtype=bool)
    position[0] = np.stack([10 + steps, np.full(t, 20.0)], axis=-1)
    heading[0] = 0.0
    velocity[0] = (10.0, 0.0)
    visible[0] = True
    position[1, 1:] = np.stack([np.zeros(t - 1), 5 + steps[1:]], axis=-1)
    heading[1, 1:] = np.pi / 2
    velocity[1, 1:] = (0.0, 10.0)
    visible[1, 1:] = True
    position[2, 4] = (50.0, 50.0)
    heading[2, 4] = 1.0
    velocity[2, 4] = (1.0, 1.0)
    visible[2, 4] = True
    position[3, 0] = (30.0, 25.0)
    visible[3, 0] = True
    centerlines = [
        [(0.0, 0.0), (3.0, 4.0), (3.0, 10.0)],
        [(10.0, 0.0), (12.0, 0.0)],
        [(12.0, 0.0), (12.0, -3.0), (15.0, -3.0), (15.0, -7.0)],
    ]
    polylines = [
        [(-1.0, 0.0), (2.0, 4.0)],
        [(0.0, 0.0), (3.0, 4.0), (3.0, 10.0)],
        [(10.0, -1.0), (11.0, -1.0), (12.0, -1.0)],
        [(20.0, 20.0)],
        [(12.0, 0.0), (12.0, -3.0)],
    ]
    centerline_offsets, centerline_points = _flat(centerlines)
    polyline_offsets, polyline_points = _flat(polylines)
    return RawScenario(
        dataset="av2",
        split="val",
        scenario_id="hand-made",
        city="nowhere",
        num_historical_steps=h,
        num_future_steps=f,
        timestamps=np.array([1.0, 1.1, 1.25, NAN, NAN]),
        agent_track_ids=["7", "AV", "9", "11"],
        agent_ids=np.array([7, -1, 9, 11], dtype=np.int64),
        agent_position=position,
        agent_heading=heading,
        agent_velocity=velocity,
        agent_visible=visible,
        agent_type=np.array([AGENT_TYPES.index(name) for name in ("vehicle", "vehicle", "bus", "pedestrian")]),
        agent_category=np.array(
            [AGENT_CATEGORIES.index(name) for name in ("focal", "unscored", "scored", "track_fragment")]
        ),
        agent_length=np.array([4.5, NAN, 10.0, NAN]),
        agent_width=np.array([2.0, NAN, 3.0, 0.5]),
        focal_index=0,
        av_index=1,
        agent_scored=np.array([True, False, True, False]),
        lane_ids=np.array([100, 101, 102], dtype=np.int64),
        lane_centerline_offsets=centerline_offsets,
        lane_centerline_points=centerline_points,
        lane_type=np.array([0, 1, -1], dtype=np.int64),
        lane_is_intersection=np.array([1, 0, -1], dtype=np.int64),
        lane_turn_direction=np.array([1, 2, 0], dtype=np.int64),
        lane_traffic_control=np.array([0, 1, -1], dtype=np.int64),
        polyline_offsets=polyline_offsets,
        polyline_points=polyline_points,
        polyline_lane=np.array([0, 0, 1, 2, 2], dtype=np.int64),
        polyline_side=np.array([0, 1, 2, 0, 1], dtype=np.int64),
        lane_left=np.array([[1], [0]], dtype=np.int64),
        lane_right=np.array([[0], [1]], dtype=np.int64),
        lane_predecessor=np.array([[1], [2]], dtype=np.int64),
        lane_successor=np.array([[2, 0], [1, 1]], dtype=np.int64),
        source_files=("hand-made",),
    )


def random_raw(seed: int, num_historical_steps: int = 5, num_future_steps: int = 4) -> RawScenario:
    """A random, valid scenario; sizes vary with ``seed`` (also zero lanes for some seeds)."""
    rng = np.random.default_rng(seed)
    t = num_historical_steps + num_future_steps
    n = int(rng.integers(2, 7))
    m = int(rng.integers(0, 6))
    visible = rng.random((n, t)) < 0.7
    visible[0, num_historical_steps - 1] = True
    position = np.where(visible[..., None], rng.normal(0.0, 30.0, (n, t, 2)) + 1000.0, NAN)
    heading = np.where(visible, rng.uniform(-np.pi, np.pi, (n, t)), NAN)
    velocity = np.where(visible[..., None], rng.normal(0.0, 5.0, (n, t, 2)), NAN)
    centerlines = [[tuple(p) for p in rng.normal(1000.0, 30.0, (int(rng.integers(2, 6)), 2))] for _ in range(m)]
    polylines = [[tuple(p) for p in rng.normal(1000.0, 30.0, (int(rng.integers(1, 5)), 2))] for _ in range(2 * m)]
    centerline_offsets, centerline_points = _flat(centerlines)
    polyline_offsets, polyline_points = _flat(polylines)

    def relation() -> np.ndarray:
        return rng.integers(0, m, (2, int(rng.integers(0, 2 * m + 1)))) if m else np.zeros((2, 0), dtype=np.int64)

    return RawScenario(
        dataset="av2",
        split="train",
        scenario_id=f"random-{seed}",
        city="random",
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        timestamps=np.arange(t) * 0.1 + 100.0,
        agent_track_ids=[str(1000 * seed + i) for i in range(n)],
        agent_ids=np.arange(n, dtype=np.int64) + 1000 * seed,
        agent_position=position,
        agent_heading=heading,
        agent_velocity=velocity,
        agent_visible=visible,
        agent_type=rng.integers(0, len(AGENT_TYPES), n),
        agent_category=rng.integers(0, len(AGENT_CATEGORIES), n),
        agent_length=rng.uniform(1.0, 5.0, n),
        agent_width=rng.uniform(0.5, 2.5, n),
        focal_index=0,
        av_index=n - 1,
        agent_scored=rng.random(n) < 0.5,
        lane_ids=np.arange(m, dtype=np.int64) + 10 * seed,
        lane_centerline_offsets=centerline_offsets,
        lane_centerline_points=centerline_points,
        lane_type=rng.integers(-1, 5, m),
        lane_is_intersection=rng.integers(-1, 2, m),
        lane_turn_direction=rng.integers(-1, 3, m),
        lane_traffic_control=rng.integers(-1, 2, m),
        polyline_offsets=polyline_offsets,
        polyline_points=polyline_points,
        polyline_lane=np.repeat(np.arange(m, dtype=np.int64), 2),
        polyline_side=rng.integers(0, 3, 2 * m),
        lane_left=relation(),
        lane_right=relation(),
        lane_predecessor=relation(),
        lane_successor=relation(),
        source_files=(f"random-{seed}",),
    )
