"""INTERACTION: v1.2 case csv files and raw recordings (cut into cases) + lanelet2 maps -> :class:`RawScenario`.

Inputs
    * **Case files** (v1.2 multi-agent, ``<location>_{train,val}.csv`` / ``<location>_obs.csv``):
      columns ``case_id, track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad,
      length, width`` (``case_id`` may be written as a float, ``1.0``), plus ``track_to_predict`` and
      ``interesting_agent`` in the test files, which hold the 10 observed frames only. Each case
      is one scenario (:func:`read_interaction_cases`; :func:`list_interaction_cases` lists the case
      ids from the ``case_id`` column alone).
    * **Raw recordings** (v1.0, ``recorded_trackfiles/<location>/vehicle_tracks_<n>.csv``): cut into
      windows read like cases, in :mod:`datamodules.readers.interaction_recordings`.
    * The map: the location's lanelet2 ``.osm`` (:mod:`datamodules.readers.lanelet2_osm`).

Steps
    Step ``frame_id - 1``; frames must lie in ``1..T`` (``T = 10 + 30`` by default). ``timestamps``
    are ``timestamp_ms / 1000`` where some row has the frame, ``nan`` elsewhere (the test future).
    ``extras["frame_ids"]`` is the list ``1..T`` (so a submission knows each step's frame).

Agents
    Every track with a row at one or more observed steps (``frame_id <= num_historical_steps``),
    sorted by ``agent_ids``.

    =================== ====================== ===================================================
    agent_type          RawScenario type       heading / velocity / size
    =================== ====================== ===================================================
    ``car``             ``vehicle``            ``psi_rad`` / ``(vx, vy)`` / ``length``, ``width`` of
                                               the track's first row (``nan`` if empty)
    ``pedestrian/       ``pedestrian_or_       ``atan2(vy, vx)`` where the velocity is non-zero,
    bicycle``           bicycle``              ``nan`` (unknown) where it is exactly zero /
                                               ``(vx, vy)`` / ``nan`` (the files leave it empty)
    =================== ====================== ===================================================

    Nothing is differenced, so an agent seen at a single step keeps that row's velocity and heading.
    Empty ``vx``/``vy``/``psi_rad`` stay ``nan`` (unknown); empty ``x``/``y`` are an error.

    * ``agent_ids`` (int64): the ``track_id`` (for windows: the renumbered id ``1..N``, the raw
      recording ids being in ``agent_track_ids``). Ids above 255 are kept exactly (HPNet stores them
      as ``uint8`` and wraps them).
    * Scored agents (``agent_scored``, category ``scored``; others ``unscored``): where the file has a
      ``track_to_predict`` column (the test split) the tracks with ``track_to_predict == 1``;
      otherwise every car (the HPNet convention for train/val, where INTERACTION gives no targets).
    * ``av_index``: the track with ``interesting_agent == 1`` (at most one per case), else ``-1``.
      ``focal_index`` is ``-1``: the multi-agent benchmark has no single focal agent.

Lanes
    The whole lanelet map, no crop (as HPNet): one lane per lanelet, in file order, with the lanelet2
    centerline. Each lane has three polylines: left bound (side ``left``), centerline (``center``),
    right bound (``right``). Relations are lanelet2's routing relations for a vehicle under German
    rules (left/right = lane-changeable neighbours, predecessor/successor). ``lane_type``:
    ``road``/``highway``/``play_street``/``exit`` -> vehicle, ``bicycle_lane`` -> bike,
    ``bus_lane`` -> bus, ``walkway``/``crosswalk``/``stairs``/``shared_walkway`` -> pedestrian, else
    unknown. ``lane_is_intersection`` is ``UNKNOWN`` (lanelet2 has no such tag);
    ``lane_turn_direction`` comes from a ``turn_direction`` tag when present (``straight`` -> none),
    else ``UNKNOWN``; ``lane_traffic_control`` is 1 for a lanelet that yields in a ``right_of_way``
    element or refers to a ``traffic_light`` / ``traffic_sign`` / ``all_way_stop`` element, else 0.

``city`` is the location (the case file's stem without its split suffix, or the recording's folder
name; the default map is ``<root>/maps/<location>.osm``), ``scenario_id`` is ``<location>_<case_id>`` for cases
and ``<location>_<recording>_f<start frame>`` for recording windows (``recording``: the track file's
stem, e.g. ``vehicle_tracks_000``, so windows of a location's several recordings never share an id),
whose ``case_id`` is ``1 + `` the window's
index among all windows of that stride. ``extras``: ``frame_ids``, and for windows ``start_frame``,
``stride`` and ``recording`` (the track file's stem).

Bad input raises :class:`~datamodules.errors.ScenarioReadError` naming the file: missing file,
unreadable csv, missing column, non-integer ``case_id``/``track_id``/``frame_id``, a frame outside
``1..T``, non-finite ``x``/``y``, duplicate ``(case_id, track_id, frame_id)`` rows, an unknown
``agent_type`` or one that changes within a track, test columns that change within a track, several
``interesting_agent`` tracks in a case, a non-numeric ``timestamp_ms`` or a frame with several,
a map without lanelets, and every map error of :func:`load_lanelet2_map`. A case or
window with no agent at an observed step is a skip (reason ``"no agent observed"``):
:func:`read_interaction_cases` raises :class:`~datamodules.errors.ScenarioSkipped` or, given a
``skipped`` list, reports it there; :func:`cut_recording` leaves such windows out and reports them
in its ``skipped`` list.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.readers.lanelet2_osm import LaneletMap, load_lanelet2_map
from datamodules.scenario import (
    AGENT_CATEGORIES,
    AGENT_TYPES,
    LANE_TYPES,
    POLYLINE_SIDES,
    TURN_DIRECTIONS,
    UNKNOWN,
    RawScenario,
)

NUM_HISTORICAL_STEPS = 10
NUM_FUTURE_STEPS = 30
CASE_COLUMNS: tuple[str, ...] = (
    "case_id", "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width",
)  # fmt: skip
TEST_COLUMNS: tuple[str, ...] = ("track_to_predict", "interesting_agent")
VEHICLE_TRACK_COLUMNS: tuple[str, ...] = CASE_COLUMNS[1:]
PEDESTRIAN_TRACK_COLUMNS: tuple[str, ...] = CASE_COLUMNS[1:9]
_AGENT_TYPE = {"car": AGENT_TYPES.index("vehicle"), "pedestrian/bicycle": AGENT_TYPES.index("pedestrian_or_bicycle")}
_CAR = _AGENT_TYPE["car"]
_LANE_TYPE = {
    **dict.fromkeys(("road", "highway", "play_street", "exit"), "vehicle"),
    "bicycle_lane": "bike",
    "bus_lane": "bus",
    **dict.fromkeys(("walkway", "crosswalk", "stairs", "shared_walkway"), "pedestrian"),
}
_TURN = {"straight": "none", "left": "left", "right": "right"}
_CONTROL_ELEMENTS = frozenset({"traffic_light", "traffic_sign", "all_way_stop"})
_SPLIT_SUFFIX = re.compile(r"_(train|val|obs|test)$")


# --- csv reading ---------------------------------------------------------------------------------


def read_csv_columns(path: Path, required: Sequence[str], what: str) -> pd.DataFrame:
    if not path.is_file():
        raise ScenarioReadError(path, f"INTERACTION {what} file not found")
    try:
        frame = pd.read_csv(path, dtype={"track_id": str, "agent_type": str}, keep_default_na=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as error:
        raise ScenarioReadError(path, f"unreadable INTERACTION {what} csv ({error})") from error
    missing = [column for column in required if column not in frame.columns]
    if missing:
        raise ScenarioReadError(path, f"missing column(s) {missing} (INTERACTION {what} needs {list(required)})")
    return frame


def integer_column(path: Path, values: pd.Series, column: str) -> np.ndarray:
    """A column of integers (possibly written as floats, ``1.0``) as int64, or an error."""
    numbers = pd.to_numeric(values, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(numbers) | (numbers != np.round(numbers))
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise ScenarioReadError(path, f"column {column} has a non-integer value '{values.iloc[row]}' (row {row + 2})")
    return numbers.astype(np.int64)


def _floats(values: pd.Series) -> np.ndarray:
    return pd.to_numeric(values, errors="coerce").to_numpy(dtype=np.float64)


def list_interaction_cases(csv_path: str | os.PathLike[str]) -> list[int]:
    """The sorted case ids of a v1.2 case csv, read from its ``case_id`` column only."""
    path = Path(csv_path)
    if not path.is_file():
        raise ScenarioReadError(path, "INTERACTION case file not found")
    try:
        column = pd.read_csv(path, usecols=["case_id"])["case_id"]
    except ValueError as error:
        raise ScenarioReadError(path, f"missing column(s) ['case_id'] or unreadable csv ({error})") from error
    return sorted(set(integer_column(path, column, "case_id").tolist()))


def location_of(csv_path: str | os.PathLike[str]) -> str:
    """The location of a case file: its stem without the ``_train``/``_val``/``_obs``/``_test`` suffix."""
    return _SPLIT_SUFFIX.sub("", Path(csv_path).stem)


def default_map_path(csv_path: str | os.PathLike[str], location: str) -> Path:
    """``<root>/maps/<location>.osm`` for a file in ``<root>/<split>/`` (``<root>/recorded_trackfiles/<location>/``)."""
    path = Path(csv_path)
    root = path.parent.parent.parent if path.parent.parent.name == "recorded_trackfiles" else path.parent.parent
    return root / "maps" / f"{location}.osm"


# --- lanes ---------------------------------------------------------------------------------------


def map_lanes(osm: Path) -> dict[str, np.ndarray]:
    """The lane fields of the map at ``osm``; a map without lanelets is an error."""
    lanelet_map = load_lanelet2_map(osm)
    if lanelet_map.num_lanelets == 0:
        raise ScenarioReadError(osm, "the lanelet2 map has no lanelet (no lanes for any scenario)")
    return _lane_fields_cached(lanelet_map)


@functools.lru_cache(maxsize=64)
def _lane_fields_cached(lanelet_map: LaneletMap) -> dict[str, np.ndarray]:
    """The RawScenario lane fields of a whole map (shared: callers copy them)."""
    m = lanelet_map.num_lanelets
    lane_type = np.full(m, UNKNOWN, dtype=np.int64)
    turn = np.full(m, UNKNOWN, dtype=np.int64)
    control = np.zeros(m, dtype=np.int64)
    for row, tags in enumerate(lanelet_map.lanelet_tags):
        if tags.get("subtype", "") in _LANE_TYPE:
            lane_type[row] = LANE_TYPES.index(_LANE_TYPE[tags["subtype"]])
        if tags.get("turn_direction") in _TURN:
            turn[row] = TURN_DIRECTIONS.index(_TURN[tags["turn_direction"]])
        controlled = lanelet_map.yield_lanelet[row] or bool(
            _CONTROL_ELEMENTS & set(lanelet_map.regulatory_subtypes[row])
        )
        control[row] = int(controlled)
    pieces: list[np.ndarray] = []
    piece_lane: list[int] = []
    piece_side: list[int] = []
    for row in range(m):
        for side, polyline in (
            ("left", lanelet_map.left_bound(row)),
            ("center", lanelet_map.centerline(row)),
            ("right", lanelet_map.right_bound(row)),
        ):
            pieces.append(polyline)
            piece_lane.append(row)
            piece_side.append(POLYLINE_SIDES.index(side))
    offsets = np.zeros(len(pieces) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(piece) for piece in pieces])
    return {
        "lane_ids": np.asarray(lanelet_map.lanelet_ids, dtype=np.int64),
        "lane_centerline_offsets": np.asarray(lanelet_map.centerline_offsets, dtype=np.int64),
        "lane_centerline_points": np.asarray(lanelet_map.centerline_points, dtype=np.float64),
        "lane_type": lane_type,
        "lane_is_intersection": np.full(m, UNKNOWN, dtype=np.int64),
        "lane_turn_direction": turn,
        "lane_traffic_control": control,
        "polyline_offsets": offsets,
        "polyline_points": np.concatenate(pieces) if pieces else np.zeros((0, 2)),
        "polyline_lane": np.asarray(piece_lane, dtype=np.int64),
        "polyline_side": np.asarray(piece_side, dtype=np.int64),
        "lane_left": np.asarray(lanelet_map.left, dtype=np.int64),
        "lane_right": np.asarray(lanelet_map.right, dtype=np.int64),
        "lane_predecessor": np.asarray(lanelet_map.predecessor, dtype=np.int64),
        "lane_successor": np.asarray(lanelet_map.successor, dtype=np.int64),
    }


# --- one case ------------------------------------------------------------------------------------


@dataclass
class TrackRows:
    """Rows of a case file or recording as arrays (one entry per row)."""

    track_ids: np.ndarray  # [R] object: raw ids as written
    agent_ids: np.ndarray  # [R] int64
    step: np.ndarray  # [R] int64: frame_id - 1 (recordings: the absolute frame until a window is cut)
    timestamp: np.ndarray  # [R] float64 seconds
    agent_type: np.ndarray  # [R] int64 index into AGENT_TYPES
    xy: np.ndarray  # [R, 2]
    velocity: np.ndarray  # [R, 2]
    psi: np.ndarray  # [R]
    length: np.ndarray  # [R]
    width: np.ndarray  # [R]
    to_predict: np.ndarray | None = None  # [R] int64 0/1
    interesting: np.ndarray | None = None  # [R] int64 0/1

    def take(self, index: np.ndarray | slice) -> TrackRows:
        return TrackRows(**{name: None if value is None else value[index] for name, value in vars(self).items()})


def _agent_types(path: Path, values: pd.Series) -> np.ndarray:
    unknown = sorted(set(values.dropna().unique()) - set(_AGENT_TYPE)) + (["<empty>"] if values.isna().any() else [])
    if unknown:
        raise ScenarioReadError(path, f"unknown agent_type {unknown[0]!r} (expected 'car' or 'pedestrian/bicycle')")
    return values.map(_AGENT_TYPE).to_numpy(dtype=np.int64)


def _first_duplicate(keys: Sequence[np.ndarray]) -> int:
    """The first row whose ``keys`` repeat an earlier row's, or -1."""
    duplicated = pd.DataFrame({str(i): key for i, key in enumerate(keys)}).duplicated().to_numpy()
    return int(np.flatnonzero(duplicated)[0]) if np.any(duplicated) else -1


def rows_from_frame(path: Path, frame: pd.DataFrame, integer_ids: bool = True) -> TrackRows:
    """Validate and convert a whole table with the v1.2 columns (``case_id`` optional)."""
    where = (lambda i: f" (case {frame['case_id'].iloc[i]})") if "case_id" in frame.columns else (lambda i: "")
    if frame["track_id"].isna().any():
        row = int(np.flatnonzero(frame["track_id"].isna().to_numpy())[0])
        raise ScenarioReadError(path, f"empty track_id (row {row + 2})")
    frames = integer_column(path, frame["frame_id"], "frame_id")
    track_ids = frame["track_id"].astype(str).to_numpy(dtype=object)
    xy = np.stack([_floats(frame["x"]), _floats(frame["y"])], axis=-1)  # [R, 2]
    bad = ~np.all(np.isfinite(xy), axis=-1)
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise ScenarioReadError(path, f"non-finite x/y for track {track_ids[row]} at frame {frames[row]}{where(row)}")
    timestamp = _floats(frame["timestamp_ms"]) / 1000.0
    if not np.all(np.isfinite(timestamp)):
        row = int(np.flatnonzero(~np.isfinite(timestamp))[0])
        raise ScenarioReadError(
            path, f"non-numeric timestamp_ms for track {track_ids[row]} at frame {frames[row]}{where(row)}"
        )
    keys = [frame["case_id"].to_numpy()] if "case_id" in frame.columns else []
    row = _first_duplicate([*keys, track_ids, frames])
    if row >= 0:
        raise ScenarioReadError(path, f"duplicate rows for track {track_ids[row]} at frame {frames[row]}{where(row)}")
    rows = TrackRows(
        track_ids=track_ids,
        agent_ids=integer_column(path, frame["track_id"], "track_id")
        if integer_ids
        else np.zeros(len(frame), np.int64),
        step=frames - 1,
        timestamp=timestamp,
        agent_type=_agent_types(path, frame["agent_type"]),
        xy=xy,
        velocity=np.stack([_floats(frame["vx"]), _floats(frame["vy"])], axis=-1),
        psi=_floats(frame["psi_rad"]),
        length=_floats(frame["length"]),
        width=_floats(frame["width"]),
    )
    if all(column in frame.columns for column in TEST_COLUMNS):
        rows.to_predict = integer_column(path, frame["track_to_predict"].fillna(0), "track_to_predict")
        rows.interesting = integer_column(path, frame["interesting_agent"].fillna(0), "interesting_agent")
    return rows


def _per_track_constant(
    path: Path, case_id: int, name: str, values: np.ndarray, first_row: np.ndarray, inverse: np.ndarray
) -> np.ndarray:
    """``values`` per track (from each track's first row); an error if a track has two values."""
    first = values[first_row]
    if np.any(first[inverse] != values):
        raise ScenarioReadError(path, f"{name} changes within a track (case {case_id})")
    return first


def build_scenario(
    path: Path,
    rows: TrackRows,
    *,
    case_id: int,
    scenario_id: str,
    location: str,
    split: str,
    lanes: dict[str, np.ndarray],
    num_historical_steps: int,
    num_future_steps: int,
    source_files: tuple[str, ...],
) -> RawScenario:
    """One scenario from the rows of one case or window (``lanes`` are copied)."""
    t = num_historical_steps + num_future_steps
    unique_ids, first_row, inverse = np.unique(rows.agent_ids, return_index=True, return_inverse=True)
    observed = np.zeros(len(unique_ids), dtype=bool)
    observed[inverse[rows.step < num_historical_steps]] = True
    if not np.any(observed):
        raise ScenarioSkipped(path, "no agent observed")
    keep = np.flatnonzero(observed)  # tracks -> agents, sorted by id
    agent_of_track = np.full(len(unique_ids), -1, dtype=np.int64)
    agent_of_track[keep] = np.arange(len(keep))
    agent = agent_of_track[inverse]  # [R], -1 for tracks not observed
    use = agent >= 0
    n = len(keep)
    flat = agent[use] * t + rows.step[use]
    if len(np.unique(flat)) != len(flat):
        duplicated = pd.Series(flat).duplicated().to_numpy()
        row = int(np.flatnonzero(use)[np.flatnonzero(duplicated)[0]])
        raise ScenarioReadError(
            path, f"duplicate rows for track {rows.track_ids[row]} at frame {rows.step[row] + 1} (case {case_id})"
        )
    # (the files are checked for duplicates as written; this catches ids that differ only in spelling, 1 / 1.0)
    types = _per_track_constant(path, case_id, "agent_type", rows.agent_type, first_row, inverse)[keep]
    position = np.full((n, t, 2), np.nan)
    velocity = np.full((n, t, 2), np.nan)
    heading = np.full((n, t), np.nan)
    visible = np.zeros((n, t), dtype=bool)
    a, s = agent[use], rows.step[use]
    position[a, s] = rows.xy[use]
    velocity[a, s] = rows.velocity[use]
    visible[a, s] = True
    is_car = types[a] == _CAR
    speed_known = np.any(rows.velocity[use] != 0.0, axis=-1) & np.all(np.isfinite(rows.velocity[use]), axis=-1)
    from_velocity = np.where(speed_known, np.arctan2(rows.velocity[use][:, 1], rows.velocity[use][:, 0]), np.nan)
    heading[a, s] = np.where(is_car, rows.psi[use], from_velocity)
    timestamps = np.full(t, np.nan)
    timestamps[rows.step] = rows.timestamp
    if np.any(timestamps[rows.step] != rows.timestamp):
        step = int(rows.step[np.flatnonzero(timestamps[rows.step] != rows.timestamp)[0]])
        raise ScenarioReadError(path, f"frame {step + 1} has several timestamp_ms values (case {case_id})")
    first = first_row[keep]
    length = np.where(types == _CAR, rows.length[first], np.nan)
    width = np.where(types == _CAR, rows.width[first], np.nan)

    av_index = -1
    if rows.to_predict is not None and rows.interesting is not None:
        to_predict = _per_track_constant(path, case_id, "track_to_predict", rows.to_predict, first_row, inverse)
        interesting = _per_track_constant(path, case_id, "interesting_agent", rows.interesting, first_row, inverse)
        scored = to_predict[keep] == 1
        ego = np.flatnonzero(interesting[keep] == 1)
        if np.count_nonzero(interesting == 1) > 1:
            raise ScenarioReadError(
                path, f"case {case_id} has {np.count_nonzero(interesting == 1)} interesting_agent tracks"
            )
        av_index = int(ego[0]) if len(ego) else -1
    else:
        scored = types == _CAR
    category = np.where(scored, AGENT_CATEGORIES.index("scored"), AGENT_CATEGORIES.index("unscored")).astype(np.int64)
    scenario = RawScenario(
        dataset="interaction",
        split=split,
        scenario_id=scenario_id,
        city=location,
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        timestamps=timestamps,
        agent_track_ids=[rows.track_ids[row] for row in first],
        agent_ids=unique_ids[keep].astype(np.int64),
        agent_position=position,
        agent_heading=heading,
        agent_velocity=velocity,
        agent_visible=visible,
        agent_type=types.astype(np.int64),
        agent_category=category,
        agent_length=length,
        agent_width=width,
        focal_index=-1,
        av_index=av_index,
        agent_scored=scored,
        case_id=case_id,
        source_files=source_files,
        extras={"frame_ids": list(range(1, t + 1))},
        **{name: value.copy() for name, value in lanes.items()},
    )
    scenario.validate()
    return scenario


def read_interaction_cases(
    csv_path: str | os.PathLike[str],
    map_path: str | os.PathLike[str] | None = None,
    split: str = "train",
    case_ids: Sequence[int] | None = None,
    num_historical_steps: int = NUM_HISTORICAL_STEPS,
    num_future_steps: int = NUM_FUTURE_STEPS,
    skipped: list[tuple[int, str]] | None = None,
) -> list[RawScenario]:
    """One :class:`RawScenario` per case of a v1.2 case csv (all cases, or ``case_ids`` in that order).

    ``map_path`` defaults to ``<root>/maps/<location>.osm``. A requested case that is not in the
    file is an error. A case with no observed agent raises :class:`ScenarioSkipped`, unless a
    ``skipped`` list is given: then the case is left out and ``(case_id, reason)`` appended to it.
    """
    path = Path(csv_path)
    location = location_of(path)
    osm = Path(map_path) if map_path is not None else default_map_path(path, location)
    frame = read_csv_columns(path, CASE_COLUMNS, "case")
    lanes = map_lanes(osm)
    cases = integer_column(path, frame["case_id"], "case_id")
    all_rows = rows_from_frame(path, frame)
    num_steps = num_historical_steps + num_future_steps
    outside = (all_rows.step < 0) | (all_rows.step >= num_steps)
    if np.any(outside):
        row = int(np.flatnonzero(outside)[0])
        raise ScenarioReadError(path, f"frame_id {all_rows.step[row] + 1} outside 1..{num_steps} (case {cases[row]})")
    order = np.argsort(cases, kind="stable")
    present, starts = np.unique(cases[order], return_index=True)
    bounds = {int(case): (start, end) for case, start, end in zip(present, starts, [*starts[1:], len(order)])}
    wanted = present.tolist() if case_ids is None else [int(case) for case in case_ids]
    scenarios = []
    for case_id in wanted:
        if case_id not in bounds:
            raise ScenarioReadError(path, f"case {case_id} is not in the file")
        rows = all_rows.take(order[bounds[case_id][0] : bounds[case_id][1]])
        try:
            scenarios.append(
                build_scenario(
                    path,
                    rows,
                    case_id=case_id,
                    scenario_id=f"{location}_{case_id}",
                    location=location,
                    split=split,
                    lanes=lanes,
                    num_historical_steps=num_historical_steps,
                    num_future_steps=num_future_steps,
                    source_files=(str(path), str(osm)),
                )
            )
        except ScenarioSkipped as skip:
            if skipped is None:
                raise ScenarioSkipped(path, f"case {case_id}: {skip.reason}") from skip
            skipped.append((case_id, skip.reason))
    return scenarios
