"""Small Argoverse 2 motion-forecasting scenarios written in the real raw format.

:func:`write_av2_scenario` writes ``<directory>/<scenario_id>/scenario_<scenario_id>.parquet`` (the
16 columns and dtypes of the official files) and ``log_map_archive_<scenario_id>.json`` (drivable
areas, lane segments with left/right boundaries, centerline, neighbours, predecessors and
successors, pedestrian crossings), so that tests and demos run on a fresh machine without the
dataset. Only numpy, pandas and pyarrow are needed; the ``av2`` package is not.

The scene is a straight road of ``num_lanes_across`` parallel lanes, each cut into
``num_segments_along`` consecutive lane segments, rotated by ``rotation`` radians about
``map_origin``. Agents drive along the lanes at constant speed (pedestrians cross the road). The
cast: the ``"AV"`` (unscored vehicle), the focal vehicle, then ``num_other_agents`` agents cycling
through several object types and categories, plus (outside the test split) one track that
appears only in the future and one short track fragment.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules.synthetic import SCHEMA

NUM_HISTORICAL_STEPS = 50
NUM_STEPS = 110
STEP_NS = 100_000_000
LANE_WIDTH = 3.5
SEGMENT_LENGTH = 30.0

_SCHEMA = SCHEMA  # the official columns and types, shared with the demo's generator

_OTHER_TYPES = ("vehicle", "pedestrian", "cyclist", "bus", "static", "motorcyclist", "riderless_bicycle")
_OTHER_CATEGORIES = (2, 1, 0, 2, 1)


@dataclass
class _Track:
    track_id: str
    object_type: str
    category: int
    steps: np.ndarray  # [n] int64
    position: np.ndarray  # [n, 2]
    heading: np.ndarray  # [n]
    velocity: np.ndarray  # [n, 2]


def _rotate(points: np.ndarray, rotation: float, origin: np.ndarray) -> np.ndarray:
    c, s = np.cos(rotation), np.sin(rotation)
    return points @ np.array([[c, s], [-s, c]]) + origin


def _lane_id(across: int, along: int) -> int:
    return 200_000_000 + 1000 * across + along


def _points(xy: np.ndarray, z: float) -> list[dict[str, float]]:
    return [{"x": round(float(x), 4), "y": round(float(y), 4), "z": z} for x, y in xy]


def _map(num_lanes_across: int, num_segments_along: int, rotation: float, origin: np.ndarray) -> dict:
    lanes: dict[str, dict] = {}
    for across in range(num_lanes_across):
        for along in range(num_segments_along):
            x0, x1 = along * SEGMENT_LENGTH, (along + 1) * SEGMENT_LENGTH
            y = across * LANE_WIDTH
            left = np.array(
                [[x0, y + LANE_WIDTH / 2], [(x0 + x1) / 2, y + LANE_WIDTH / 2 + 0.1], [x1, y + LANE_WIDTH / 2]]
            )
            right = np.array([[x0, y - LANE_WIDTH / 2], [x1, y - LANE_WIDTH / 2]])
            centre = np.stack([np.linspace(x0, x1, 10), np.full(10, y)], axis=-1)
            lane_id = _lane_id(across, along)
            last = along == num_segments_along - 1
            lanes[str(lane_id)] = {
                "centerline": _points(_rotate(centre, rotation, origin), 0.0),
                "id": lane_id,
                "is_intersection": last,
                "lane_type": "BIKE" if across == num_lanes_across - 1 and num_lanes_across > 1 else "VEHICLE",
                "left_lane_boundary": _points(_rotate(left, rotation, origin), 1.5),
                "left_lane_mark_type": "DASHED_WHITE" if across < num_lanes_across - 1 else "SOLID_YELLOW",
                "left_neighbor_id": _lane_id(across + 1, along) if across < num_lanes_across - 1 else None,
                "predecessors": [_lane_id(across, along - 1)] if along else [],
                "right_lane_boundary": _points(_rotate(right, rotation, origin), 1.5),
                "right_lane_mark_type": "DASHED_WHITE" if across else "SOLID_WHITE",
                "right_neighbor_id": _lane_id(across - 1, along) if across else None,
                # the last segment leads to a lane outside this scenario's map, as real archives do
                "successors": [_lane_id(across, along + 1)],
            }
    length = num_segments_along * SEGMENT_LENGTH
    half = LANE_WIDTH / 2
    area = np.array(
        [
            [0, -half],
            [length, -half],
            [length, num_lanes_across * LANE_WIDTH - half],
            [0, num_lanes_across * LANE_WIDTH - half],
        ]
    )
    crossing_x = SEGMENT_LENGTH / 2
    edge1 = np.array([[crossing_x, -half], [crossing_x, num_lanes_across * LANE_WIDTH - half]])
    return {
        "drivable_areas": {"1": {"area_boundary": _points(_rotate(area, rotation, origin), 1.5), "id": 1}},
        "lane_segments": lanes,
        "pedestrian_crossings": {
            "2": {
                "edge1": _points(_rotate(edge1, rotation, origin), 1.5),
                "edge2": _points(_rotate(edge1 + (3.0, 0.0), rotation, origin), 1.5),
                "id": 2,
            }
        },
    }


def _tracks(
    rng: np.random.Generator, num_other_agents: int, num_lanes_across: int, road_length: float, test: bool
) -> list[_Track]:
    last_step = NUM_HISTORICAL_STEPS if test else NUM_STEPS
    specs: list[tuple[str, str, int, int, int]] = [
        ("AV", "vehicle", 1, 0, last_step),
        ("focal", "vehicle", 3, 0, last_step),
    ]
    for number in range(num_other_agents):
        kind = _OTHER_TYPES[number % len(_OTHER_TYPES)]
        specs.append((f"other{number}", kind, _OTHER_CATEGORIES[number % len(_OTHER_CATEGORIES)], 0, last_step))
    if not test:
        specs.append(("future", "vehicle", 0, NUM_HISTORICAL_STEPS + 5, NUM_STEPS))
    specs.append(("fragment", "pedestrian", 0, 10, 15))
    tracks = []
    for number, (name, kind, category, first, last) in enumerate(specs):
        steps = np.arange(first, last, dtype=np.int64)
        seconds = steps * (STEP_NS * 1e-9)
        if kind == "pedestrian":
            start = np.array([rng.uniform(0.0, road_length), -3.0])
            velocity = np.array([0.0, rng.uniform(0.8, 1.6)])
        elif kind in ("static", "riderless_bicycle"):
            start = np.array([rng.uniform(0.0, road_length), -LANE_WIDTH])
            velocity = np.zeros(2)
        else:
            start = np.array([rng.uniform(0.0, road_length / 3), LANE_WIDTH * rng.integers(0, num_lanes_across)])
            velocity = np.array([rng.uniform(3.0, 12.0), 0.0])
        position = start + seconds[:, None] * velocity
        heading = np.full(
            len(steps), np.arctan2(velocity[1], velocity[0]) if velocity.any() else rng.uniform(-np.pi, np.pi)
        )
        track_id = name if name == "AV" else str(10_000 + 37 * number)
        tracks.append(_Track(track_id, kind, category, steps, position, heading, np.tile(velocity, (len(steps), 1))))
    return tracks


def write_av2_scenario(
    directory: str | Path,
    *,
    scenario_id: str | None = None,
    split: str = "train",
    seed: int = 0,
    num_other_agents: int = 5,
    num_lanes_across: int = 2,
    num_segments_along: int = 2,
    rotation: float = 0.6,
    map_origin: tuple[float, float] = (2500.0, -1200.0),
    city: str = "pittsburgh",
) -> Path:
    """Write one Argoverse 2 scenario folder and return it.

    Args:
        directory: parent folder; the scenario goes to ``directory / scenario_id``.
        scenario_id: defaults to a UUID derived from ``seed`` (deterministic).
        split: ``"test"`` writes only the 50 observed steps, like the official test split.
        seed: seeds every random choice (start positions, speeds).
        num_other_agents: agents besides the AV and the focal agent (and, outside the test split,
            the future-only track and the track fragment).
        num_lanes_across: parallel lanes of the road.
        num_segments_along: consecutive lane segments per lane.
        rotation: road direction in radians (world frame).
        map_origin: world position of the road's start.
        city: the ``city`` column.

    Returns:
        The scenario folder holding ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json``.
    """
    rng = np.random.default_rng(seed)
    scenario_id = scenario_id or str(uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | seed))
    origin = np.asarray(map_origin, dtype=np.float64)
    folder = Path(directory) / scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    road_length = num_segments_along * SEGMENT_LENGTH
    tracks = _tracks(rng, num_other_agents, num_lanes_across, road_length, split == "test")
    c, s = np.cos(rotation), np.sin(rotation)
    velocity_rotation = np.array([[c, s], [-s, c]])
    frames = []
    for track in tracks:
        position = _rotate(track.position, rotation, origin)
        velocity = track.velocity @ velocity_rotation
        frames.append(
            pd.DataFrame(
                {
                    "observed": track.steps < NUM_HISTORICAL_STEPS,
                    "track_id": track.track_id,
                    "object_type": track.object_type,
                    "object_category": np.int64(track.category),
                    "timestep": track.steps,
                    "position_x": position[:, 0],
                    "position_y": position[:, 1],
                    "heading": np.arctan2(np.sin(track.heading + rotation), np.cos(track.heading + rotation)),
                    "velocity_x": velocity[:, 0],
                    "velocity_y": velocity[:, 1],
                }
            )
        )
    table = pd.concat(frames, ignore_index=True)
    start_ns = 315_968_000_000_000_000 + int(seed) * 10**12
    table["scenario_id"] = scenario_id
    table["start_timestamp"] = float(start_ns)
    table["end_timestamp"] = float(start_ns + (NUM_STEPS - 1) * STEP_NS)
    table["num_timestamps"] = np.int64(NUM_STEPS)
    table["focal_track_id"] = tracks[1].track_id
    table["city"] = city
    pq.write_table(
        pa.Table.from_pandas(table, schema=_SCHEMA, preserve_index=False), folder / f"scenario_{scenario_id}.parquet"
    )
    archive = _map(num_lanes_across, num_segments_along, rotation, origin)
    (folder / f"log_map_archive_{scenario_id}.json").write_text(json.dumps(archive))
    return folder
