"""Small Argoverse 1 files in the real raw formats, written by tests that run on a fresh machine.

* :func:`write_official_map`: ``pruned_argoverse_{CITY}_{ID}_vector_map.xml`` (nodes, then ways with
  their tags in the official order), ``{CITY}_{ID}_halluc_bbox_table.npy`` and
  ``{CITY}_{ID}_tableidx_to_laneid_map.json``.
* :func:`write_derived_map`: ``{CITY}_lane_centerlines_derived.npz``.
* :func:`write_sequence_csv`: a forecasting sequence csv (``TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y,
  CITY_NAME``) from per-track rows; :func:`sequence_rows` makes a plausible sequence on the
  :func:`demo_lanes` road.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CITY_IDS = {"MIA": 10316, "PIT": 10314}
CSV_HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"


@dataclass
class SyntheticLane:
    """One lane as the XML describes it."""

    lane_id: int
    points: np.ndarray  # [n, 2] centerline in driving direction
    turn_direction: str = "NONE"
    is_intersection: bool = False
    traffic_control: bool = False
    left: int | None = None
    right: int | None = None
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    bbox: tuple[float, float, float, float] | None = None  # written to the table; default: points ± 1.9 m


def _line(start: tuple[float, float], end: tuple[float, float], count: int = 10) -> np.ndarray:
    return np.linspace(start, end, count)


def demo_lanes() -> list[SyntheticLane]:
    """A small road: two eastbound lanes side by side (ids 1xx right, 2xx left) in three pieces of
    30 m each, a left turn (300) out of lane 201, a westbound lane (400) across, a lane far away
    (500), and a successor (999999) that is pruned from the file."""
    lanes = [
        SyntheticLane(100, _line((0.0, 0.0), (30.0, 0.0)), left=200, successors=[101]),
        SyntheticLane(101, _line((30.0, 0.0), (60.0, 0.0)), left=201, predecessors=[100], successors=[102]),
        SyntheticLane(102, _line((60.0, 0.0), (90.0, 0.0)), left=202, predecessors=[101], successors=[999999]),
        SyntheticLane(200, _line((0.0, 3.5), (30.0, 3.5)), right=100, successors=[201]),
        SyntheticLane(201, _line((30.0, 3.5), (60.0, 3.5)), right=101, predecessors=[200], successors=[202, 300]),
        SyntheticLane(202, _line((60.0, 3.5), (90.0, 3.5)), right=102, predecessors=[201]),
    ]
    angle = np.linspace(-np.pi / 2, 0.0, 10)
    turn = np.stack([60.0 + 10.0 * np.cos(angle), 13.5 + 10.0 * np.sin(angle)], axis=1)  # from (60, 3.5) to (70, 13.5)
    lanes.append(
        SyntheticLane(300, turn, turn_direction="LEFT", is_intersection=True, traffic_control=True, predecessors=[201])
    )
    lanes.append(SyntheticLane(400, _line((90.0, 8.0), (0.0, 8.0)), turn_direction="NONE"))
    lanes.append(
        SyntheticLane(
            500, _line((1000.0, 1000.0), (1030.0, 1000.0)), turn_direction="RIGHT", bbox=(998.0, 998.0, 1032.0, 1002.0)
        )
    )
    return lanes


def write_official_map(
    map_dir: Path, city: str, lanes: list[SyntheticLane], with_height: bool = False
) -> tuple[Path, Path, Path]:
    """Write the three official files of ``city``; returns (xml, bbox npy, table json)."""
    map_dir.mkdir(parents=True, exist_ok=True)
    city_id = CITY_IDS[city]
    lines = ['<?xml version="1.0" ?>', "<ArgoverseVectorMap>"]
    node_ids: list[list[int]] = []
    next_node = 0
    for lane in lanes:
        ids = []
        for x, y in lane.points:
            height = ' height="-21.5"' if with_height else ""
            lines.append(f'  <node id="{next_node}" x="{float(x)!r}" y="{float(y)!r}"{height} />')
            ids.append(next_node)
            next_node += 1
        node_ids.append(ids)
    for lane, ids in zip(lanes, node_ids):
        lines.append(f'  <way lane_id="{lane.lane_id}">')
        lines.append(f'    <tag k="has_traffic_control" v="{lane.traffic_control}" />')
        lines.append(f'    <tag k="turn_direction" v="{lane.turn_direction}" />')
        lines.append(f'    <tag k="is_intersection" v="{lane.is_intersection}" />')
        lines.append(f'    <tag k="l_neighbor_id" v="{lane.left}" />')
        lines.append(f'    <tag k="r_neighbor_id" v="{lane.right}" />')
        lines.extend(f'    <nd ref="{node}" />' for node in ids)
        lines.extend(f'    <tag k="predecessor" v="{other}" />' for other in lane.predecessors)
        lines.extend(f'    <tag k="successor" v="{other}" />' for other in lane.successors)
        lines.append("  </way>")
    lines.append("</ArgoverseVectorMap>")
    xml_path = map_dir / f"pruned_argoverse_{city}_{city_id}_vector_map.xml"
    xml_path.write_text("\n".join(lines) + "\n")
    boxes = [
        lane.bbox if lane.bbox is not None else (*(lane.points.min(axis=0) - 1.9), *(lane.points.max(axis=0) + 1.9))
        for lane in lanes
    ]
    bbox_path = map_dir / f"{city}_{city_id}_halluc_bbox_table.npy"
    np.save(bbox_path, np.asarray(boxes, dtype=np.float64))
    table_path = map_dir / f"{city}_{city_id}_tableidx_to_laneid_map.json"
    table_path.write_text(json.dumps({str(index): lane.lane_id for index, lane in enumerate(lanes)}))
    return xml_path, bbox_path, table_path


def write_derived_map(map_dir: Path, city: str, lanes: list[SyntheticLane]) -> Path:
    """Write ``{city}_lane_centerlines_derived.npz`` with the lanes' centerlines only."""
    map_dir.mkdir(parents=True, exist_ok=True)
    counts = [len(lane.points) for lane in lanes]
    path = map_dir / f"{city}_lane_centerlines_derived.npz"
    np.savez(
        path,
        lane_ids=np.array([lane.lane_id for lane in lanes], dtype=np.int64),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        points=np.concatenate([lane.points for lane in lanes]).astype(np.float64),
    )
    return path


@dataclass
class TrackRows:
    """The rows of one track: a position per timestamp index."""

    track_id: str
    object_type: str
    steps: list[int]
    positions: np.ndarray  # [len(steps), 2]


def track_id(number: int) -> str:
    """An Argoverse 1 style track id, ``00000000-0000-0000-0000-<12 digits>``."""
    return f"00000000-0000-0000-0000-{number:012d}"


def sequence_rows(num_steps: int = 50, seed: int = 0) -> list[TrackRows]:
    """A plausible sequence on the :func:`demo_lanes` road: the AV and the AGENT drive east, one
    OTHERS track is parked, one appears late (observed at a single step, the current one), one only
    appears in the future (it is not an agent)."""
    rng = np.random.default_rng(seed)
    steps = list(range(num_steps))
    t = np.arange(num_steps) * 0.1
    av = np.stack([5.0 + 8.0 * t, np.zeros(num_steps)], axis=1)
    agent = np.stack([10.0 + 10.0 * t, np.full(num_steps, 3.5)], axis=1)
    parked = np.array([40.0, -2.0]) + rng.normal(0.0, 0.03, size=(num_steps, 2))
    tracks = [
        TrackRows(track_id(0), "AV", steps, av),
        TrackRows(track_id(70324), "AGENT", steps, agent),
        TrackRows(track_id(70303), "OTHERS", steps, parked),
    ]
    late_steps = list(range(19, num_steps))
    tracks.append(
        TrackRows(
            track_id(70377),
            "OTHERS",
            late_steps,
            np.stack([80.0 - 5.0 * t[late_steps], np.full(len(late_steps), 8.0)], axis=1),
        )
    )
    if num_steps > 20:
        future_steps = list(range(25, num_steps))
        tracks.append(
            TrackRows(track_id(70400), "OTHERS", future_steps, np.array([[20.0 + s, 0.0] for s in future_steps]))
        )
    return tracks


def write_sequence_csv(
    path: Path,
    tracks: list[TrackRows],
    timestamps: np.ndarray,
    city: str = "PIT",
    *,
    header: str = CSV_HEADER,
) -> Path:
    """Write a sequence csv (rows grouped by timestamp, like the real files)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[int, str]] = []
    for track in tracks:
        for step, (x, y) in zip(track.steps, track.positions):
            fields = (float(timestamps[step]), track.track_id, track.object_type, float(x), float(y), city)
            rows.append((step, ",".join(repr(f) if isinstance(f, float) else f for f in fields)))
    rows.sort(key=lambda row: row[0])
    path.write_text(header + "\n" + "\n".join(line for _, line in rows) + "\n")
    return path


def regular_timestamps(num_steps: int, start: float = 315971499.0250085, spacing: float = 0.1) -> np.ndarray:
    """Timestamps in seconds like the real files (about 3.16e8 s)."""
    return start + spacing * np.arange(num_steps)
