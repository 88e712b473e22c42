"""Argoverse 2 motion-forecasting reader: scenario parquet + ``log_map_archive`` json -> RawScenario.

Reads with the official ``av2`` API (an optional extra, imported lazily):
``load_argoverse_scenario_parquet`` for the tracks and ``ArgoverseStaticMap.from_json`` for the map.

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
  ``av2`` interpolates from the two boundaries (``get_lane_segment_centerline``, 10 points). Each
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

from datamodules.errors import ScenarioReadError
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, LANE_TYPES, POLYLINE_SIDES, UNKNOWN, RawScenario
from gamdtp._optional import require

REQUIRED_COLUMNS: tuple[str, ...] = (
    "observed",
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
"""The parquet columns the reader (and ``av2``'s loader) needs."""

AV_TRACK_ID = "AV"
AV_NUMERIC_ID = -1

_CATEGORY_NAMES = {
    "TRACK_FRAGMENT": "track_fragment",
    "UNSCORED_TRACK": "unscored",
    "SCORED_TRACK": "scored",
    "FOCAL_TRACK": "focal",
}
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


def _check_parquet(parquet: Path) -> None:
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


def _numeric_id(parquet: Path, track_id: str) -> int:
    if track_id == AV_TRACK_ID:
        return AV_NUMERIC_ID
    try:
        return int(track_id)
    except ValueError:
        raise ScenarioReadError(parquet, f"track id {track_id!r} is neither numeric nor {AV_TRACK_ID!r}") from None


def _read_agents(parquet: Path, scenario: Any, split: str, num_historical_steps: int, num_steps: int) -> dict[str, Any]:
    tracks = scenario.tracks
    n = len(tracks)
    num_timestamps = len(scenario.timestamps_ns)
    visible_steps = num_historical_steps if split == "test" else num_steps
    position = np.full((n, num_steps, 2), np.nan)
    heading = np.full((n, num_steps), np.nan)
    velocity = np.full((n, num_steps, 2), np.nan)
    visible = np.zeros((n, num_steps), dtype=bool)
    for row, track in enumerate(tracks):
        states = track.object_states
        steps = np.array([state.timestep for state in states], dtype=np.int64)  # [n_rows]
        values = np.array([(*state.position, state.heading, *state.velocity) for state in states], dtype=np.float64)
        values = values.reshape(-1, 5)  # [n_rows, 5]
        where = f"track {track.track_id!r}"
        unique, counts = np.unique(steps, return_counts=True)
        if np.any(counts > 1):
            raise ScenarioReadError(parquet, f"{where} has duplicate rows for timestep {int(unique[counts > 1][0])}")
        outside = (steps < 0) | (steps >= num_timestamps)
        if outside.any():
            raise ScenarioReadError(
                parquet, f"{where} has timestep {int(steps[outside][0])} outside the scenario's {num_timestamps} steps"
            )
        bad = ~np.isfinite(values)  # [n_rows, 5]
        if bad.any():
            bad_row, column = np.argwhere(bad)[0]
            name = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")[column]
            raise ScenarioReadError(parquet, f"{where} has a non-finite {name} at timestep {int(steps[bad_row])}")
        keep = steps < visible_steps
        steps, values = steps[keep], values[keep]
        position[row, steps] = values[:, 0:2]
        heading[row, steps] = values[:, 2]
        velocity[row, steps] = values[:, 3:5]
        visible[row, steps] = True
    track_ids = [str(track.track_id) for track in tracks]
    ids = np.array([_numeric_id(parquet, track_id) for track_id in track_ids], dtype=np.int64)
    categories = np.array([AGENT_CATEGORIES.index(_CATEGORY_NAMES[t.category.name]) for t in tracks], dtype=np.int64)
    focal_id = str(scenario.focal_track_id)
    if focal_id not in track_ids:
        raise ScenarioReadError(parquet, f"the focal track {focal_id!r} has no rows")
    focal_index = track_ids.index(focal_id)
    if not visible[focal_index, num_historical_steps - 1]:
        raise ScenarioReadError(
            parquet, f"the focal track {focal_id!r} is not observed at the current step {num_historical_steps - 1}"
        )
    scored = np.isin(categories, [AGENT_CATEGORIES.index("scored"), AGENT_CATEGORIES.index("focal")])
    return {
        "agent_track_ids": track_ids,
        "agent_ids": ids,
        "agent_position": position,
        "agent_heading": heading,
        "agent_velocity": velocity,
        "agent_visible": visible,
        "agent_type": np.array([AGENT_TYPES.index(track.object_type.value) for track in tracks], dtype=np.int64),
        "agent_category": categories,
        "agent_length": np.full(n, np.nan),
        "agent_width": np.full(n, np.nan),
        "focal_index": focal_index,
        "av_index": track_ids.index(AV_TRACK_ID) if AV_TRACK_ID in track_ids else -1,
        "agent_scored": scored,
    }


def _flat(polylines: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(polylines) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(polyline) for polyline in polylines])
    points = np.concatenate(polylines).astype(np.float64) if polylines else np.zeros((0, 2))
    return offsets, points.reshape(-1, 2)


def _relation(pairs: list[tuple[int, int]]) -> np.ndarray:
    return np.array(pairs, dtype=np.int64).reshape(-1, 2).T.copy()  # [2, E]


def _read_lanes(archive: Path, static_map: Any) -> dict[str, Any]:
    segments = static_map.vector_lane_segments
    lane_ids = sorted(int(lane_id) for lane_id in segments)
    row_of = {lane_id: row for row, lane_id in enumerate(lane_ids)}
    centerlines, polylines, lane_types, intersections = [], [], [], []
    relations: dict[str, list[tuple[int, int]]] = {"left": [], "right": [], "predecessor": [], "successor": []}
    for row, lane_id in enumerate(lane_ids):
        segment = segments[lane_id]
        left = np.asarray(segment.left_lane_boundary.xyz, dtype=np.float64)[:, :2]
        right = np.asarray(segment.right_lane_boundary.xyz, dtype=np.float64)[:, :2]
        centerline = np.asarray(static_map.get_lane_segment_centerline(lane_id), dtype=np.float64)[:, :2]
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
        raise ScenarioReadError(archive, f"av2 cannot parse the map archive ({type(error).__name__}: {error})") from error


def _load_scenario(parquet: Path) -> Any:
    serialization = require("av2.datasets.motion_forecasting.scenario_serialization", _PURPOSE)
    try:
        return serialization.load_argoverse_scenario_parquet(parquet)
    except (ValueError, KeyError, TypeError) as error:
        raise ScenarioReadError(parquet, f"av2 cannot load the scenario ({type(error).__name__}: {error})") from error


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
        gamdtp._optional.MissingExtraError: the ``av2`` extra is not installed.
    """
    parquet, archive = _scenario_files(Path(directory_or_parquet))
    _check_parquet(parquet)
    scenario = _load_scenario(parquet)
    num_steps = num_historical_steps + num_future_steps
    agents = _read_agents(parquet, scenario, split, num_historical_steps, num_steps)
    lanes = _read_lanes(archive, _load_map(archive))
    seconds = np.asarray(scenario.timestamps_ns, dtype=np.float64)[:num_steps] * 1e-9
    timestamps = np.full(num_steps, np.nan)
    timestamps[: len(seconds)] = seconds
    raw = RawScenario(
        dataset="av2",
        split=split,
        scenario_id=str(scenario.scenario_id),
        city=str(scenario.city_name),
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        timestamps=timestamps,
        source_files=(str(parquet), str(archive)),
        **agents,
        **lanes,
    )
    raw.validate()
    return raw
