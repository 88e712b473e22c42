"""Argoverse 2 motion-forecasting reader: scenario parquet + ``log_map_archive`` json -> RawScenario.

Uses the official ``av2`` package (an optional extra, imported lazily): ``ArgoverseStaticMap.from_json``
reads the map, ``compute_midpoint_line`` interpolates the centerlines, and av2's ``ObjectType`` /
``TrackCategory`` enums define the valid object types and categories. The tracks are read from the
parquet with pyarrow in one vectorised pass that reproduces ``load_argoverse_scenario_parquet``
(tracks sorted by track id, timestamps interpolated between the start and end timestamps); the
tests check it against that function. av2's loader builds one Python object per row and is about
ten times slower (~90 ms against ~8 ms for a 2,400-row scenario), which alone would use a third of
the preprocessing budget (a 200k-scenario train split in under an hour on 16 cores).

What is read
------------
* **Agents**: every track of the parquet, of every object type, in the order ``av2`` returns them
  (sorted by track id). ``agent_type`` is the av2 object type (the names of
  :data:`~datamodules.scenario.AGENT_TYPES`); ``agent_category`` the av2 track category
  (``TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK`` -> ``track_fragment, unscored,
  scored, focal``); ``agent_scored`` is True for scored and focal tracks. Positions, headings and
  velocities are the recorded ones (nothing is derived). Length and width are not in the dataset
  (``nan``).
* **Numeric ids**: ``int(track_id)``; the ego vehicle's ``"AV"`` becomes ``-1`` (and sets
  ``av_index``). Any other non-numeric track id is an error.
* **Steps**: row ``timestep`` is the step index; ``timestamps`` are the scenario's timestamps in
  seconds (``av2`` interpolates them between the start and end timestamps), ``nan`` past the end.
  With ``split="test"`` only the first ``num_historical_steps`` steps are visible, whatever the file
  holds; rows past ``num_historical_steps + num_future_steps`` are left out (a shorter horizon).
* **Lanes**: every lane segment of the map archive, sorted by lane id. The centerline is the one
  ``av2`` interpolates from the two boundaries (as ``get_lane_segment_centerline``: 10 points). Each
  lane has three polylines (pieces): left boundary (side ``left``), centerline (``center``) and
  right boundary (``right``). ``lane_type`` is ``VEHICLE / BIKE / BUS``, ``lane_is_intersection``
  the archive's flag; Argoverse 2 has no turn direction or traffic control (``-1``, unknown).
  Left / right neighbours, predecessors and successors are kept only where the other lane is in
  the archive (real archives refer to lanes outside the scenario's map crop).

Decisions on unusual input (documented, tested)
-----------------------------------------------
* A map archive with **no lane segments** is allowed: the scenario has zero lanes (the graph
  builder and batching support it). An archive without the ``lane_segments`` key is an error.
* A track with **one observed step** is valid Argoverse 2 data (short track fragments exist, and
  each row carries its own heading and velocity): it is read as it is.
* The **focal track** must exist and be observed at the current step (``num_historical_steps - 1``);
  otherwise the scenario cannot be predicted and reading fails.

Errors
------
Every problem raises :class:`~datamodules.errors.ScenarioReadError` naming the file and the
problem: a missing or unreadable parquet / json, a missing column, no rows, an unknown object type
or category, a duplicate ``(track_id, timestep)`` row, a timestep outside the scenario, a
non-finite position / heading / velocity, a non-numeric track id other than ``"AV"``, a missing
or unobserved focal track, a non-finite lane coordinate, or an archive entry ``av2`` cannot parse.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from datamodules._optional import require
from datamodules.errors import ScenarioReadError
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, LANE_TYPES, POLYLINE_SIDES, UNKNOWN, RawScenario

REQUIRED_COLUMNS: tuple[str, ...] = (
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
)
"""The parquet columns the reader needs (``observed`` is redundant with ``timestep`` and not read)."""

AV_TRACK_ID = "AV"
AV_NUMERIC_ID = -1

_CATEGORY_NAMES = {
    "TRACK_FRAGMENT": "track_fragment",
    "UNSCORED_TRACK": "unscored",
    "SCORED_TRACK": "scored",
    "FOCAL_TRACK": "focal",
}
_STATE_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
_PURPOSE = "Reading Argoverse 2 scenarios"


def _scenario_files(path: Path) -> tuple[Path, Path]:
    """The ``(parquet, json)`` pair for a scenario folder or a scenario parquet path."""
    if path.is_dir():
        folder = path
        candidates = sorted(folder.glob("scenario_*.parquet"))
        if len(candidates) != 1:
            found = ", ".join(p.name for p in candidates) or "none"
            raise ScenarioReadError(folder, f"expected exactly one scenario_*.parquet file, found {found}")
        parquet = candidates[0]
    else:
        if not path.exists():
            raise ScenarioReadError(path, "the scenario parquet file does not exist")
        folder, parquet = path.parent, path
    log_id = parquet.stem.removeprefix("scenario_")
    archive = folder / f"log_map_archive_{log_id}.json"
    if not archive.exists():
        candidates = sorted(folder.glob("log_map_archive_*.json"))
        if len(candidates) != 1:
            raise ScenarioReadError(archive, "the map archive (log_map_archive_*.json) is missing")
        archive = candidates[0]
    return parquet, archive


def _read_table(parquet: Path) -> Any:
    """The parquet's required columns as a DataFrame, after checking the file and its schema."""
    pq = require("pyarrow.parquet", _PURPOSE)
    try:
        metadata = pq.read_metadata(parquet)
    except Exception as error:  # pyarrow raises ArrowInvalid / OSError for damaged files
        raise ScenarioReadError(parquet, f"not a readable parquet file ({error})") from error
    missing = [name for name in REQUIRED_COLUMNS if name not in metadata.schema.names]
    if missing:
        raise ScenarioReadError(parquet, f"missing column(s) {', '.join(missing)}")
    if metadata.num_rows == 0:
        raise ScenarioReadError(parquet, "the scenario has no rows")
    try:
        return pq.read_table(parquet, columns=list(REQUIRED_COLUMNS)).to_pandas()
    except Exception as error:  # damaged column chunks surface only when the data is read
        raise ScenarioReadError(parquet, f"not a readable parquet file ({error})") from error


def _numeric_id(parquet: Path, track_id: str) -> int:
    if track_id == AV_TRACK_ID:
        return AV_NUMERIC_ID
    try:
        return int(track_id)
    except ValueError:
        raise ScenarioReadError(parquet, f"track id {track_id!r} is neither numeric nor {AV_TRACK_ID!r}") from None


def _scenario_value(parquet: Path, table: Any, column: str) -> Any:
    """A per-scenario column's value; it must be the same on every row."""
    values = table[column].unique()
    if len(values) != 1:
        raise ScenarioReadError(parquet, f"column {column} should hold one value per scenario, found {len(values)}")
    return values[0]


def _track_attribute(parquet: Path, table: Any, codes: np.ndarray, track_ids: list[str], column: str) -> np.ndarray:
    """A per-track column's value for each track; it must be the same on all rows of a track."""
    values = table[column].to_numpy()  # [R]
    first_row = np.zeros(len(track_ids), dtype=np.int64)
    first_row[codes[::-1]] = np.arange(len(codes) - 1, -1, -1)  # the earliest row of each track wins
    per_track = values[first_row]  # [n]
    varying = np.flatnonzero(values != per_track[codes])
    if len(varying):
        raise ScenarioReadError(
            parquet, f"track {track_ids[codes[varying[0]]]!r} has several values in column {column}"
        )
    return per_track


def _read_agents(parquet: Path, split: str, num_historical_steps: int, num_steps: int) -> dict[str, Any]:
    """Agent arrays from the scenario table, vectorised over rows (same result as av2's loader)."""
    schema = require("av2.datasets.motion_forecasting.data_schema", _PURPOSE)
    table = _read_table(parquet)
    missing = [column for column in REQUIRED_COLUMNS if column not in _STATE_COLUMNS and table[column].isna().any()]
    if missing:
        raise ScenarioReadError(parquet, f"column {missing[0]} has missing values")
    unique_ids, codes = np.unique(table["track_id"].astype(str).to_numpy(dtype=object), return_inverse=True)  # [n], [R]
    track_ids = [str(track_id) for track_id in unique_ids]  # sorted, as av2 orders them
    n = len(track_ids)
    steps = table["timestep"].to_numpy(dtype=np.int64)  # [R]
    values = table[list(_STATE_COLUMNS)].to_numpy(dtype=np.float64)  # [R, 5]
    num_timestamps = int(_scenario_value(parquet, table, "num_timestamps"))
    outside = np.flatnonzero((steps < 0) | (steps >= num_timestamps))
    if len(outside):
        row = outside[0]
        raise ScenarioReadError(
            parquet,
            f"track {track_ids[codes[row]]!r} has timestep {steps[row]} outside the scenario's {num_timestamps} steps",
        )
    cell = codes * num_timestamps + steps  # [R]
    _, first_row, counts = np.unique(cell, return_index=True, return_counts=True)
    if np.any(counts > 1):
        row = first_row[np.argmax(counts > 1)]
        raise ScenarioReadError(
            parquet, f"track {track_ids[codes[row]]!r} has duplicate rows for timestep {steps[row]}"
        )
    bad = np.argwhere(~np.isfinite(values))  # [B, 2]
    if len(bad):
        row, column = bad[0]
        raise ScenarioReadError(
            parquet,
            f"track {track_ids[codes[row]]!r} has a non-finite {_STATE_COLUMNS[column]} at timestep {steps[row]}",
        )
    agent_type = _agent_types(
        parquet, schema, track_ids, _track_attribute(parquet, table, codes, track_ids, "object_type")
    )
    category = _categories(
        parquet, schema, track_ids, _track_attribute(parquet, table, codes, track_ids, "object_category")
    )
    keep = steps < (num_historical_steps if split == "test" else num_steps)  # [R]
    agent, step = codes[keep], steps[keep]
    position = np.full((n, num_steps, 2), np.nan)
    heading = np.full((n, num_steps), np.nan)
    velocity = np.full((n, num_steps, 2), np.nan)
    visible = np.zeros((n, num_steps), dtype=bool)
    position[agent, step] = values[keep, 0:2]
    heading[agent, step] = values[keep, 2]
    velocity[agent, step] = values[keep, 3:5]
    visible[agent, step] = True
    focal_id = str(_scenario_value(parquet, table, "focal_track_id"))
    if focal_id not in track_ids:
        raise ScenarioReadError(parquet, f"the focal track {focal_id!r} has no rows")
    focal_index = track_ids.index(focal_id)
    if not visible[focal_index, num_historical_steps - 1]:
        raise ScenarioReadError(
            parquet, f"the focal track {focal_id!r} is not observed at the current step {num_historical_steps - 1}"
        )
    start_ns = float(_scenario_value(parquet, table, "start_timestamp"))
    end_ns = float(_scenario_value(parquet, table, "end_timestamp"))
    seconds = np.linspace(start_ns, end_ns, num=num_timestamps)[:num_steps] * 1e-9  # as av2 interpolates them
    timestamps = np.full(num_steps, np.nan)
    timestamps[: len(seconds)] = seconds
    scored = np.isin(category, [AGENT_CATEGORIES.index("scored"), AGENT_CATEGORIES.index("focal")])
    return {
        "scenario_id": str(_scenario_value(parquet, table, "scenario_id")),
        "city": str(_scenario_value(parquet, table, "city")),
        "timestamps": timestamps,
        "agent_track_ids": track_ids,
        "agent_ids": np.array([_numeric_id(parquet, track_id) for track_id in track_ids], dtype=np.int64),
        "agent_position": position,
        "agent_heading": heading,
        "agent_velocity": velocity,
        "agent_visible": visible,
        "agent_type": agent_type,
        "agent_category": category,
        "agent_length": np.full(n, np.nan),
        "agent_width": np.full(n, np.nan),
        "focal_index": focal_index,
        "av_index": track_ids.index(AV_TRACK_ID) if AV_TRACK_ID in track_ids else -1,
        "agent_scored": scored,
    }


def _agent_types(parquet: Path, schema: Any, track_ids: list[str], names: np.ndarray) -> np.ndarray:
    """av2 object type names -> indices into AGENT_TYPES; an unknown name is an error."""
    known = {member.value for member in schema.ObjectType}
    for track_id, name in zip(track_ids, names):
        if name not in known:
            raise ScenarioReadError(parquet, f"track {track_id!r} has the unknown object type {name!r}")
    return np.array([AGENT_TYPES.index(str(name)) for name in names], dtype=np.int64)


def _categories(parquet: Path, schema: Any, track_ids: list[str], codes: np.ndarray) -> np.ndarray:
    """av2 track category codes -> indices into AGENT_CATEGORIES; an unknown code is an error."""
    known = {member.value: _CATEGORY_NAMES[member.name] for member in schema.TrackCategory}
    for track_id, code in zip(track_ids, codes):
        if int(code) not in known:
            raise ScenarioReadError(parquet, f"track {track_id!r} has the unknown object category {int(code)}")
    return np.array([AGENT_CATEGORIES.index(known[int(code)]) for code in codes], dtype=np.int64)


def _flat(polylines: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(polylines) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(polyline) for polyline in polylines])
    points = np.concatenate(polylines).astype(np.float64) if polylines else np.zeros((0, 2))
    return offsets, points.reshape(-1, 2)


def _relation(pairs: list[tuple[int, int]]) -> np.ndarray:
    return np.array(pairs, dtype=np.int64).reshape(-1, 2).T.copy()  # [2, E]


def _read_lanes(archive: Path, static_map: Any) -> dict[str, Any]:
    interpolate = require("av2.geometry.interpolate", _PURPOSE)
    segments = static_map.vector_lane_segments
    lane_ids = sorted(int(lane_id) for lane_id in segments)
    row_of = {lane_id: row for row, lane_id in enumerate(lane_ids)}
    centerlines, polylines, lane_types, intersections = [], [], [], []
    relations: dict[str, list[tuple[int, int]]] = {"left": [], "right": [], "predecessor": [], "successor": []}
    for row, lane_id in enumerate(lane_ids):
        segment = segments[lane_id]
        left_xyz = np.asarray(segment.left_lane_boundary.xyz, dtype=np.float64)  # [L, 3]
        right_xyz = np.asarray(segment.right_lane_boundary.xyz, dtype=np.float64)  # [R, 3]
        centerline_xyz, _ = interpolate.compute_midpoint_line(
            left_ln_boundary=left_xyz, right_ln_boundary=right_xyz, num_interp_pts=interpolate.NUM_CENTERLINE_INTERP_PTS
        )  # [10, 3]
        left, right, centerline = left_xyz[:, :2], right_xyz[:, :2], np.asarray(centerline_xyz, dtype=np.float64)[:, :2]
        for name, points in (("left boundary", left), ("right boundary", right), ("centerline", centerline)):
            if not np.all(np.isfinite(points)):
                raise ScenarioReadError(archive, f"lane segment {lane_id} has a non-finite {name} coordinate")
        centerlines.append(centerline)
        polylines.extend([left, centerline, right])
        lane_types.append(LANE_TYPES.index(segment.lane_type.value.lower()))
        intersections.append(int(bool(segment.is_intersection)))
        neighbours = (("left", [segment.left_neighbor_id]), ("right", [segment.right_neighbor_id]))
        for relation, others in neighbours + (("predecessor", segment.predecessors), ("successor", segment.successors)):
            relations[relation].extend((row_of[other], row) for other in others or () if other in row_of)
    m = len(lane_ids)
    centerline_offsets, centerline_points = _flat(centerlines)
    polyline_offsets, polyline_points = _flat(polylines)
    sides = [POLYLINE_SIDES.index(side) for side in ("left", "center", "right")]
    return {
        "lane_ids": np.array(lane_ids, dtype=np.int64),
        "lane_centerline_offsets": centerline_offsets,
        "lane_centerline_points": centerline_points,
        "lane_type": np.array(lane_types, dtype=np.int64),
        "lane_is_intersection": np.array(intersections, dtype=np.int64),
        "lane_turn_direction": np.full(m, UNKNOWN, dtype=np.int64),
        "lane_traffic_control": np.full(m, UNKNOWN, dtype=np.int64),
        "polyline_offsets": polyline_offsets,
        "polyline_points": polyline_points,
        "polyline_lane": np.repeat(np.arange(m, dtype=np.int64), 3),
        "polyline_side": np.tile(np.array(sides, dtype=np.int64), m),
        **{f"lane_{relation}": _relation(pairs) for relation, pairs in relations.items()},
    }


def _load_map(archive: Path) -> Any:
    map_api = require("av2.map.map_api", _PURPOSE)
    try:
        return map_api.ArgoverseStaticMap.from_json(archive)
    except json.JSONDecodeError as error:
        raise ScenarioReadError(archive, f"not valid JSON ({error})") from error
    except KeyError as error:
        raise ScenarioReadError(archive, f"missing key {error} in the map archive") from error
    except (ValueError, TypeError, AttributeError, IndexError) as error:
        raise ScenarioReadError(
            archive, f"av2 cannot parse the map archive ({type(error).__name__}: {error})"
        ) from error


def read_av2_scenario(
    directory_or_parquet: str | Path,
    *,
    split: str,
    num_historical_steps: int = 50,
    num_future_steps: int = 60,
) -> RawScenario:
    """Read one Argoverse 2 scenario (see the module docstring for what is read and decided).

    Args:
        directory_or_parquet: the scenario folder (holding ``scenario_<id>.parquet`` and
            ``log_map_archive_<id>.json``) or the parquet file itself (the json next to it).
        split: ``"train"``, ``"val"``, ``"test"`` or a user-defined name; ``"test"`` hides every
            step from ``num_historical_steps`` on.
        num_historical_steps: observed steps ``H`` (50 in Argoverse 2).
        num_future_steps: predicted steps ``F`` (60 in Argoverse 2).

    Raises:
        ScenarioReadError: the files are missing, unreadable or inconsistent (names file and problem).
        datamodules._optional.MissingExtraError: the ``av2`` extra is not installed.
    """
    parquet, archive = _scenario_files(Path(directory_or_parquet))
    agents = _read_agents(parquet, split, num_historical_steps, num_historical_steps + num_future_steps)
    lanes = _read_lanes(archive, _load_map(archive))
    raw = RawScenario(
        dataset="av2",
        split=split,
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        source_files=(str(parquet), str(archive)),
        **agents,
        **lanes,
    )
    raw.validate()
    return raw
