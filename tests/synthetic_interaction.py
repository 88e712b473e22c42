"""Small INTERACTION files in the real raw formats, for tests that must pass on a fresh machine.

* :func:`write_lanelet2_osm`: a lanelet2 ``.osm`` (lat/lon nodes, ways, lanelet relations) of a
  two-lane road in two sections plus a bidirectional lanelet and a crosswalk (see
  :data:`MAP_LAYOUT`).
* :func:`write_case_csv`: a v1.2 case csv (``case_id`` written as a float, empty ``psi_rad``,
  ``length``, ``width`` for pedestrians), optionally with the test columns.
* :func:`write_recording`: v1.0 ``vehicle_tracks_000.csv`` / ``pedestrian_tracks_000.csv``.

Tracks move at constant velocity from ``start``; positions are rounded to the millimetre as in the
real files.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

MAP_LAYOUT = """
      y=7   ====102==========|====112==========          (curbstone)
            lanelet 2  (+x)  |  lanelet 4  (+x)
      y=3.5 ----101 dashed---|----111 dashed_solid, stored from x=40 to x=20
            lanelet 1  (+x)  |  lanelet 3  (+x)  | lanelet 5 (one_way=no, custom centerline 122)
      y=0   ====100==========|====110============|====120====
            x=0             x=20               x=40       x=60
      lanelet 6: a crosswalk at x = 10..13 across the road (not passable for vehicles)
"""

# node coordinates in metres (x, y) -> written as lat/lon near (0.001, 0.001) degrees
_DEG_PER_M_LAT = 1.0 / 110574.0
_DEG_PER_M_LON = 1.0 / 111320.0


def _lat_lon(x: float, y: float) -> tuple[float, float]:
    return 0.001 + y * _DEG_PER_M_LAT, 0.001 + x * _DEG_PER_M_LON


def write_lanelet2_osm(path: Path) -> Path:
    """Write the map of :data:`MAP_LAYOUT` (lanelets 1-6) to ``path``."""
    ways: dict[int, tuple[list[tuple[float, float]], dict[str, str]]] = {
        100: ([(0, 0), (10, 0), (20, 0)], {"type": "curbstone", "subtype": "low"}),
        101: ([(0, 3.5), (10, 3.5), (20, 3.5)], {"type": "line_thin", "subtype": "dashed"}),
        102: ([(0, 7), (20, 7)], {"type": "curbstone", "subtype": "low"}),
        110: ([(20, 0), (30, 0), (40, 0)], {"type": "curbstone", "subtype": "low"}),
        111: ([(40, 3.5), (30, 3.5), (20, 3.5)], {"type": "line_thin", "subtype": "dashed_solid"}),
        112: ([(20, 7), (40, 7)], {"type": "curbstone", "subtype": "low"}),
        120: ([(40, 0), (60, 0)], {"type": "curbstone", "subtype": "low"}),
        121: ([(40, 3.5), (60, 3.5)], {"type": "virtual"}),
        122: ([(40, 1.75), (50, 2.0), (60, 1.75)], {"type": "virtual"}),
        130: ([(10, -1), (10, 8)], {"type": "pedestrian_marking"}),
        131: ([(13, -1), (13, 8)], {"type": "pedestrian_marking"}),
    }
    road = {"type": "lanelet", "subtype": "road", "location": "urban", "one_way": "yes", "region": "de"}
    lanelets: list[tuple[int, dict[str, int], dict[str, str]]] = [
        (1, {"left": 101, "right": 100}, road),
        (2, {"left": 102, "right": 101}, road),
        (3, {"left": 111, "right": 110}, road),
        (4, {"left": 112, "right": 111}, road),
        (5, {"left": 121, "right": 120, "centerline": 122}, {**road, "one_way": "no"}),
        (6, {"left": 130, "right": 131}, {"type": "lanelet", "subtype": "crosswalk", "location": "urban"}),
    ]
    node_ids: dict[tuple[float, float], int] = {}
    lines = ['<?xml version="1.0"?>', '<osm version="0.6" generator="lanelet2">']
    for points, _ in ways.values():
        for point in points:
            if point not in node_ids:
                node_ids[point] = 1000 + len(node_ids)
                lat, lon = _lat_lon(*point)
                lines.append(
                    f'  <node id="{node_ids[point]}" visible="true" version="1" lat="{lat:.11f}" lon="{lon:.11f}" />'
                )
    for way_id, (points, tags) in ways.items():
        lines.append(f'  <way id="{way_id}" visible="true" version="1">')
        lines += [f'    <nd ref="{node_ids[point]}" />' for point in points]
        lines += [f'    <tag k="{key}" v="{value}" />' for key, value in tags.items()]
        lines.append("  </way>")
    for lanelet_id, members, tags in lanelets:
        lines.append(f'  <relation id="{lanelet_id}" visible="true" version="1">')
        lines += [f'    <member type="way" ref="{ref}" role="{role}" />' for role, ref in members.items()]
        lines += [f'    <tag k="{key}" v="{value}" />' for key, value in tags.items()]
        lines.append("  </relation>")
    lines.append("</osm>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class SyntheticTrack:
    """A constant-velocity track over ``frames`` (1-based, inclusive ``first..last``)."""

    track_id: str
    agent_type: str  # "car" | "pedestrian/bicycle"
    first: int
    last: int
    start: tuple[float, float]
    velocity: tuple[float, float]
    length: float = 4.5
    width: float = 1.8
    track_to_predict: int = 0
    interesting_agent: int = 0

    def rows(self) -> list[dict[str, object]]:
        out = []
        for frame in range(self.first, self.last + 1):
            dt = (frame - self.first) * 0.1
            x = round(self.start[0] + self.velocity[0] * dt, 3)
            y = round(self.start[1] + self.velocity[1] * dt, 3)
            car = self.agent_type == "car"
            out.append(
                {
                    "track_id": self.track_id,
                    "frame_id": frame,
                    "timestamp_ms": frame * 100,
                    "agent_type": self.agent_type,
                    "x": x,
                    "y": y,
                    "vx": self.velocity[0],
                    "vy": self.velocity[1],
                    "psi_rad": round(math.atan2(self.velocity[1], self.velocity[0]), 3) if car else "",
                    "length": self.length if car else "",
                    "width": self.width if car else "",
                    "track_to_predict": self.track_to_predict,
                    "interesting_agent": self.interesting_agent,
                }
            )
        return out


CASE_HEADER = [
    "case_id",
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
]


def write_case_csv(path: Path, cases: dict[int, list[SyntheticTrack]], test_columns: bool = False) -> Path:
    """A v1.2 case csv holding ``cases`` (case id -> tracks); ``case_id`` is written as ``1.0``."""
    header = CASE_HEADER + (["track_to_predict", "interesting_agent"] if test_columns else [])
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header, extrasaction="ignore")
        writer.writeheader()
        for case_id, tracks in cases.items():
            for track in tracks:
                for row in track.rows():
                    writer.writerow({**row, "case_id": f"{float(case_id):.1f}"})
    return path


def write_recording(folder: Path, vehicles: list[SyntheticTrack], pedestrians: list[SyntheticTrack]) -> Path:
    """``vehicle_tracks_000.csv`` (and ``pedestrian_tracks_000.csv`` if any) in ``folder``; returns the first."""
    folder.mkdir(parents=True, exist_ok=True)
    vehicle_path = folder / "vehicle_tracks_000.csv"
    for path, tracks, header in (
        (vehicle_path, vehicles, CASE_HEADER[1:]),
        (folder / "pedestrian_tracks_000.csv", pedestrians, CASE_HEADER[1:9]),
    ):
        if not tracks and path != vehicle_path:
            continue
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=header, extrasaction="ignore")
            writer.writeheader()
            for track in tracks:
                writer.writerows(track.rows())
    return vehicle_path
