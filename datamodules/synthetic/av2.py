"""The synthetic scenes written as Argoverse 2 raw files: ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json``.

:func:`write_synthetic_av2_split` writes ``<root>/<split>/<scenario_id>/`` folders like the real
dataset (see :mod:`datamodules.synthetic`); :func:`map_archive` and :func:`scenario_table` give the
two files' contents of one scene in a world frame.
"""

from __future__ import annotations

import json
import uuid
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules.synthetic.road import RoadNetwork, simplify
from datamodules.synthetic.traffic import DT, NUM_HISTORICAL_STEPS, NUM_STEPS, Scene, generate_scene

CITIES = ("austin", "dearborn", "miami", "pittsburgh", "palo-alto", "washington-dc")

SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
    ]
)
"""The columns and types of the official scenario parquet files."""


@dataclass(frozen=True)
class WorldFrame:
    """Local -> world: rotate by ``rotation`` radians, then move by ``translation``."""

    rotation: float
    translation: np.ndarray  # [2]

    def points(self, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return xy @ np.array([[c, s], [-s, c]]) + self.translation

    def vectors(self, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return xy @ np.array([[c, s], [-s, c]])

    def headings(self, heading: np.ndarray) -> np.ndarray:
        turned = heading + self.rotation
        return np.arctan2(np.sin(turned), np.cos(turned))


def _json_points(xy: np.ndarray, z: float) -> list[dict[str, float]]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": z} for x, y in xy]


def map_archive(network: RoadNetwork, frame: WorldFrame, elevation: float = 0.0) -> dict:
    """The ``log_map_archive`` json content of ``network`` in the world ``frame``.

    Polylines are simplified (:func:`simplify`): straight boundaries keep their two end points, as
    in the real archives; centerlines are written with ``z = 0`` like the real ones.
    """
    lanes = {}
    for lane in network.lanes.values():
        lanes[str(lane.id)] = {
            "centerline": _json_points(frame.points(simplify(lane.centerline)), 0.0),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": "VEHICLE",
            "left_lane_boundary": _json_points(frame.points(simplify(lane.left)), elevation),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _json_points(frame.points(simplify(lane.right)), elevation),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    first_id = min(network.lanes) - 10_000
    areas = {
        str(first_id + k): {"area_boundary": _json_points(frame.points(area[::4]), elevation), "id": first_id + k}
        for k, area in enumerate(network.drivable_areas)
    }
    crossings = {
        str(first_id + 100 + k): {
            "edge1": _json_points(frame.points(edge1), elevation),
            "edge2": _json_points(frame.points(edge2), elevation),
            "id": first_id + 100 + k,
        }
        for k, (edge1, edge2) in enumerate(network.crossings)
    }
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def scenario_table(
    scene: Scene, frame: WorldFrame, scenario_id: str, city: str, start_ns: int, *, test: bool = False
) -> pa.Table:
    """The scenario parquet table (official columns and types) of ``scene`` in the world ``frame``.

    With ``test``, only the ``NUM_HISTORICAL_STEPS`` observed steps are written (like the official
    test split; ``num_timestamps`` and ``end_timestamp`` still describe the whole scenario).
    """
    last = NUM_HISTORICAL_STEPS if test else NUM_STEPS
    columns: dict[str, list[np.ndarray]] = {name: [] for name in SCHEMA.names[:10]}
    for track in sorted(scene.tracks, key=lambda t: t.track_id):
        steps = np.flatnonzero(track.visible[:last])
        position, velocity = frame.points(track.position[steps]), frame.vectors(track.velocity[steps])
        columns["observed"].append(steps < NUM_HISTORICAL_STEPS)
        columns["track_id"].append(np.full(len(steps), track.track_id, dtype=object))
        columns["object_type"].append(np.full(len(steps), track.object_type, dtype=object))
        columns["object_category"].append(np.full(len(steps), track.category, dtype=np.int64))
        columns["timestep"].append(steps.astype(np.int64))
        columns["position_x"].append(position[:, 0])
        columns["position_y"].append(position[:, 1])
        columns["heading"].append(frame.headings(track.heading[steps]))
        columns["velocity_x"].append(velocity[:, 0])
        columns["velocity_y"].append(velocity[:, 1])
    table = pd.DataFrame({name: np.concatenate(parts) for name, parts in columns.items()})
    table["scenario_id"] = scenario_id
    table["start_timestamp"] = float(start_ns)
    table["end_timestamp"] = float(start_ns + int((NUM_STEPS - 1) * DT * 1e9))
    table["num_timestamps"] = np.int64(NUM_STEPS)
    table["focal_track_id"] = scene.tracks[scene.focal_index].track_id
    table["city"] = city
    return pa.Table.from_pandas(table, schema=SCHEMA, preserve_index=False)


def write_synthetic_av2_scenario(
    directory: str | Path,
    seed: int | np.random.SeedSequence,
    *,
    test: bool = False,
    scenario_id: str | None = None,
    traffic: float = 1.0,
) -> Path:
    """Generate one scene from ``seed`` and write its scenario folder under ``directory``.

    Returns:
        ``directory / scenario_id`` holding ``scenario_<id>.parquet`` and
        ``log_map_archive_<id>.json``. Files are written under temporary names and renamed, so an
        interrupted run never leaves a half-written file.
    """
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    layout_rng, scene_seed = np.random.default_rng(sequence.spawn(1)[0]), sequence.spawn(1)[0]
    generated_id = uuid.UUID(bytes=layout_rng.bytes(16), version=4)
    if traffic != 1.0:  # other agents, so another id (caches are keyed by scenario id)
        generated_id = uuid.uuid5(generated_id, f"traffic={traffic!r}")
    scenario_id = scenario_id or str(generated_id)
    frame = WorldFrame(float(layout_rng.uniform(-np.pi, np.pi)), layout_rng.uniform(-3000.0, 5000.0, size=2))
    city = str(layout_rng.choice(CITIES))
    start_ns = int(315_964_000_000_000_000 + layout_rng.integers(0, 10**15))
    elevation = round(float(layout_rng.uniform(0.0, 250.0)), 2)
    scene = generate_scene(scene_seed, traffic)
    folder = Path(directory) / scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    parquet = folder / f"scenario_{scenario_id}.parquet"
    archive = folder / f"log_map_archive_{scenario_id}.json"
    pq.write_table(scenario_table(scene, frame, scenario_id, city, start_ns, test=test), parquet.with_suffix(".tmp"))
    archive.with_suffix(".tmp").write_text(json.dumps(map_archive(scene.network, frame, elevation)))
    parquet.with_suffix(".tmp").replace(parquet)
    archive.with_suffix(".tmp").replace(archive)
    return folder


def scenario_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed of scenario ``index`` of ``split``: splits with different names never share a scene."""
    return np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)])


def write_synthetic_av2_split(
    root: str | Path, split: str, num_scenarios: int, seed: int = 0, *, traffic: float = 1.0
) -> list[Path]:
    """Write ``num_scenarios`` scenario folders to ``<root>/<split>/``, like the real dataset layout.

    The ``test`` split holds only the observed steps. The same ``(seed, split, index, traffic)``
    always gives the same scenario, so a partially written split is completed by running again.
    ``traffic`` scales the numbers of agents (1: about 10-25 per scene; the demo uses fewer to train faster).

    Returns:
        The scenario folders, in generation order.
    """
    if num_scenarios < 0:
        raise ValueError(f"num_scenarios must be >= 0, got {num_scenarios}")
    split_dir = Path(root) / split
    split_dir.mkdir(parents=True, exist_ok=True)
    return [
        write_synthetic_av2_scenario(
            split_dir, scenario_seed(seed, split, index), test=split == "test", traffic=traffic
        )
        for index in range(num_scenarios)
    ]
