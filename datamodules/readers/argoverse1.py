"""Argoverse 1.1 motion forecasting: one sequence csv + the city map -> :class:`RawScenario`.

Input: a csv with the columns ``TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y, CITY_NAME`` (any further
columns are ignored) and the city's map (:mod:`datamodules.readers.argoverse1_map`: the official
XML + bbox table + table json, or the derived centerline npz).

Steps
    Steps are the file's **sorted unique timestamps**; the first ``num_historical_steps`` are
    observed (the last of them is the current step). Real files can have irregular, longer spacing:
    ``timestamps`` keeps the real values (seconds) and every derivative uses the real differences.
    A split whose name starts with ``test`` (``test``, ``test_obs``) holds the observed steps only:
    it needs exactly ``num_historical_steps`` timestamps, and its future steps are invisible with
    ``nan`` timestamps. Any other split needs exactly ``num_historical_steps + num_future_steps``.

Agents
    Every track with a row at one or more observed steps, in order of first appearance in the file.
    ``focal_index`` is the ``AGENT`` track (exactly one is required, and it must be observed),
    ``av_index`` the ``AV`` track (-1 if absent); only the ``AGENT`` is scored.

    ``OBJECT_TYPE`` -> (``agent_type``, ``agent_category``):

    * ``AGENT`` -> (vehicle, focal): the forecasting target of a sequence is a vehicle;
    * ``AV`` -> (vehicle, unscored);
    * ``OTHERS`` -> (unknown, unscored) if visible at the current step, else
      (unknown, track_fragment): the csv does not say what the object is.

    Length and width are unknown (``nan``): the csv has none.

    ``agent_ids`` (int64): a ``TRACK_ID`` that is a UUID whose 128-bit value is below 2**63 (the
    forecasting ids look like ``00000000-0000-0000-0000-000000070303``, the AV's is all zeros) maps
    to that value, its hex digits read as one number (``0x70303`` = 459523). Any other track id maps
    to a negative number, ``-1 - h`` with ``h`` the first 63 bits of the BLAKE2b-64 digest of its
    UTF-8 text; the two ranges cannot collide, and ids are checked to be unique per scenario.

Velocity and heading (from positions only; the csv has neither)
    * ``velocity[t] = (p[t] - p[s]) / (timestamp[t] - timestamp[s])`` with ``s`` the agent's previous
      visible step (across a gap too: the real time difference makes it the mean velocity). At an
      agent's first visible step there is no earlier position: the velocity is unknown (``nan``).
      Only earlier steps are used, so no feature leaks information from later steps.
    * ``heading[t]`` is the direction of ``p[t] - p[a]`` with ``a`` the latest earlier visible step at
      least ``min_heading_displacement`` metres away from ``p[t]`` (default 1 m, above the tracker's
      jitter: on the real samples a stationary track moves a median 0.05 m per step at 10 Hz, with
      a 99th percentile of ~0.75 m). A step with no such earlier step keeps the agent's last
      heading from an earlier step, or is ``nan`` (unknown) if it never had one.

    So an agent seen at a single step has unknown velocity and heading there; an agent that never
    moves 1 m has no heading at any step (its velocity is the honest, noisy difference); no heading
    is made from a zero displacement, nor from jitter below the threshold (on the real samples,
    31 of 156 stationary tracks jitter past 1 m at some step and get a heading). On the samples
    the HPNet rule (heading of each one-step displacement) turns by more than 90 degrees between
    consecutive steps in 34% of the pairs, this rule in 2.3%, and leaves 56% of the visible steps
    with a known heading.

Lanes
    As HPNet: the square centred on the bounding box of all visible observed agent positions, of
    half-size ``max(width, height) / 2 + map_radius``, queried against the halluc lane bboxes
    (touching counts). Lanes are sorted by id; each lane's centerline is both its
    ``lane_centerline`` and its single ``center`` polyline. Left/right/predecessor/successor
    relations are kept where both lanes are inside the crop. ``lane_type`` is ``UNKNOWN``: the
    Argoverse 1 map has no lane types. Intersection / turn / traffic-control codes are the map's
    (``UNKNOWN`` with the derived map). A crop with no lane gives a scenario with zero lanes (as every
    reader does: skipping it would leave a hole in a test-split submission; the model handles scenes
    without lanes).

``extras``: ``map_source`` (``"official"`` | ``"derived"``), ``lane_neighbors_known`` (False with the
derived map: there are no left/right relations to give, which is not the same as "none"), and
``map_crop`` ``[xmin, ymin, xmax, ymax]`` (float list).

Bad input raises :class:`~datamodules.errors.ScenarioReadError` naming the csv and the problem: a
missing or unreadable file, a missing column, missing / non-numeric / non-finite values, an
``OBJECT_TYPE`` other than AGENT / AV / OTHERS or one that changes within a track, a ``CITY_NAME``
other than MIA / PIT (or several), duplicate (TRACK_ID, TIMESTAMP) rows, no or several AGENT tracks,
several AV tracks, an AGENT not observed, and a number of timestamps other than the split needs.
"""

from __future__ import annotations

import hashlib
import uuid
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from datamodules.errors import ScenarioReadError
from datamodules.readers.argoverse1_map import CITY_IDS, ArgoverseMap, load_argoverse_map
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, POLYLINE_SIDES, UNKNOWN, RawScenario

COLUMNS: tuple[str, ...] = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES: tuple[str, ...] = ("AGENT", "AV", "OTHERS")
DEFAULT_MAP_DIRS: tuple[str, ...] = ("map_files", "map_derived")
"""Folders, under the dataset root, searched for the map when none is given (in this order)."""

_TYPE_OF = {"AGENT": "vehicle", "AV": "vehicle", "OTHERS": "unknown"}


def read_argoverse1_scenario(
    csv_path: str | Path,
    map_source: ArgoverseMap | str | Path | None = None,
    *,
    split: str = "train",
    num_historical_steps: int = 20,
    num_future_steps: int = 30,
    map_radius: float = 50.0,
    min_heading_displacement: float = 1.0,
    map_dir: str | Path | None = None,
) -> RawScenario:
    """Read one Argoverse 1 sequence csv (see the module docstring for every rule).

    Args:
        csv_path: the sequence file; its stem is the scenario id.
        map_source: a loaded :class:`ArgoverseMap` of the csv's city, or a folder holding the map
            files. ``None``: ``map_dir``, else the first of ``<root>/map_files``, ``<root>/map_derived``
            that holds the city's map, ``<root>`` being the folder above the split folder.
        split: the split name (``test*`` means observed steps only).
        num_historical_steps: observed steps (20 in Argoverse 1).
        num_future_steps: steps to predict (30 in Argoverse 1).
        map_radius: margin (m) added around the agents' bounding box for the lane crop.
        min_heading_displacement: displacement (m) that makes a heading reliable.
        map_dir: the same as ``map_source`` given as a folder (the name the scenario sources use).

    Raises:
        ScenarioReadError: the csv or the map is missing or inconsistent (message names the file).
    """
    csv_path = Path(csv_path)
    if map_source is not None and map_dir is not None:
        raise TypeError("give the map as map_source or map_dir, not both")
    frame = _read_csv(csv_path)
    city = _city(csv_path, frame)
    timestamps = _step_timestamps(csv_path, frame, split, num_historical_steps, num_future_steps)  # [T]
    tracks = _observed_tracks(csv_path, frame, timestamps, num_historical_steps)
    position, visible = tracks.position, tracks.visible  # [N, T, 2], [N, T]
    argoverse_map = _resolve_map(csv_path, map_source if map_source is not None else map_dir, city)
    observed = position[:, :num_historical_steps][visible[:, :num_historical_steps]]  # [V, 2]
    num_agents = len(tracks.track_ids)
    av = np.flatnonzero(tracks.object_type == "AV")
    scenario = RawScenario(
        dataset="argoverse1",
        split=split,
        scenario_id=csv_path.stem,
        city=city,
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        timestamps=timestamps,
        agent_track_ids=tracks.track_ids,
        agent_ids=numeric_track_ids(csv_path, tracks.track_ids),
        agent_position=position,
        agent_heading=derive_heading(position, visible, min_heading_displacement),
        agent_velocity=derive_velocity(position, visible, timestamps),
        agent_visible=visible,
        agent_type=np.array([AGENT_TYPES.index(_TYPE_OF[kind]) for kind in tracks.object_type], dtype=np.int64),
        agent_category=_categories(tracks.object_type, visible[:, num_historical_steps - 1]),
        agent_length=np.full(num_agents, np.nan),
        agent_width=np.full(num_agents, np.nan),
        focal_index=int(np.flatnonzero(tracks.object_type == "AGENT")[0]),
        av_index=int(av[0]) if len(av) else -1,
        agent_scored=tracks.object_type == "AGENT",
        source_files=(str(csv_path), *argoverse_map.files),
        **_crop_lanes(csv_path, argoverse_map, observed, map_radius),
    )
    scenario.validate()
    return scenario


class _Tracks(NamedTuple):
    track_ids: list[str]  # [N]
    object_type: np.ndarray  # [N] str
    position: np.ndarray  # [N, T, 2] float64, nan where invisible
    visible: np.ndarray  # [N, T] bool


def _step_timestamps(
    csv_path: Path, frame: pd.DataFrame, split: str, num_historical: int, num_future: int
) -> np.ndarray:
    """``[T]`` sorted unique timestamps, ``nan`` for the future of an observed-only split."""
    observed_only = split.startswith("test")
    needed = num_historical if observed_only else num_historical + num_future
    unique = np.sort(frame["TIMESTAMP"].unique())  # [T_file]
    if len(unique) != needed:
        raise ScenarioReadError(
            csv_path,
            f"{len(unique)} distinct timestamps, but split {split!r} needs {needed} "
            f"({num_historical} observed" + ("" if observed_only else f" + {num_future} future") + ")",
        )
    timestamps = np.full(num_historical + num_future, np.nan)
    timestamps[:needed] = unique
    return timestamps


def _observed_tracks(csv_path: Path, frame: pd.DataFrame, timestamps: np.ndarray, num_historical: int) -> _Tracks:
    """The tracks with a row at an observed step, in order of first appearance."""
    num_file_steps = int(np.isfinite(timestamps).sum())
    track_code, track_ids = pd.factorize(frame["TRACK_ID"], sort=False)  # [R], [K]
    step = np.searchsorted(timestamps[:num_file_steps], frame["TIMESTAMP"].to_numpy())  # [R]
    _check_unique_rows(csv_path, frame, track_code * num_file_steps + step, len(track_ids) * num_file_steps)
    position = np.full((len(track_ids), len(timestamps), 2), np.nan)  # [K, T, 2]
    position[track_code, step] = frame[["X", "Y"]].to_numpy(dtype=np.float64)
    visible = np.zeros((len(track_ids), len(timestamps)), dtype=bool)  # [K, T]
    visible[track_code, step] = True
    object_type = _track_object_types(csv_path, frame, track_code, len(track_ids))  # [K]
    kept = visible[:, :num_historical].any(axis=1)  # [K]
    if not kept[np.flatnonzero(object_type == "AGENT")[0]]:
        raise ScenarioReadError(csv_path, "the AGENT track has no row at the observed steps")
    return _Tracks(
        [str(track_id) for track_id in np.asarray(track_ids)[kept]], object_type[kept], position[kept], visible[kept]
    )


# --- agents ----------------------------------------------------------------------------------------


def derive_velocity(position: np.ndarray, visible: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """Backward-difference velocities ``[N, T, 2]`` over each agent's previous visible step.

    ``position`` [N, T, 2], ``visible`` [N, T], ``timestamps`` [T] seconds. ``nan`` where the step is
    invisible or is the agent's first visible step.
    """
    num_steps = visible.shape[1]
    last_visible = np.maximum.accumulate(np.where(visible, np.arange(num_steps), -1), axis=1)  # [N, T]
    previous = np.concatenate([np.full((len(visible), 1), -1), last_visible[:, :-1]], axis=1)  # [N, T]
    known = visible & (previous >= 0)  # [N, T]
    safe_previous = np.maximum(previous, 0)  # [N, T]
    displacement = position - np.take_along_axis(position, safe_previous[..., None], axis=1)  # [N, T, 2]
    elapsed = timestamps[None, :] - timestamps[safe_previous]  # [N, T]
    with np.errstate(invalid="ignore", divide="ignore"):
        velocity = displacement / elapsed[..., None]  # [N, T, 2]
    return np.where(known[..., None], velocity, np.nan)


def derive_heading(position: np.ndarray, visible: np.ndarray, min_displacement: float) -> np.ndarray:
    """Headings ``[N, T]`` from the latest earlier position at least ``min_displacement`` away.

    Steps with no such earlier position keep the agent's last heading (from an earlier step);
    ``nan`` where the step is invisible or no heading was ever reliable.
    """
    num_steps = visible.shape[1]
    x, y = position[..., 0], position[..., 1]  # [N, T], [N, T]
    with np.errstate(invalid="ignore"):
        squared = np.square(x[:, :, None] - x[:, None, :]) + np.square(y[:, :, None] - y[:, None, :])  # [N, T(t), T(a)]
        far = squared >= min_displacement**2  # [N, T, T] (False where either step is invisible: nan)
    earlier = np.tril(np.ones((num_steps, num_steps), dtype=bool), k=-1)  # [T, T]: a < t
    anchor = np.where(far & earlier, np.arange(num_steps), -1).max(axis=2)  # [N, T]
    reliable = visible & (anchor >= 0)  # [N, T]
    chord = position - np.take_along_axis(position, np.maximum(anchor, 0)[..., None], axis=1)  # [N, T, 2]
    raw = np.where(reliable, np.arctan2(chord[..., 1], chord[..., 0]), np.nan)  # [N, T]
    last_reliable = np.maximum.accumulate(np.where(reliable, np.arange(num_steps), -1), axis=1)  # [N, T]
    carried = np.take_along_axis(raw, np.maximum(last_reliable, 0), axis=1)  # [N, T]
    return np.where(visible & (last_reliable >= 0), carried, np.nan)


def numeric_track_ids(csv_path: Path, track_ids: list[str]) -> np.ndarray:
    """int64 ids for the track ids (mapping in the module docstring); raises on a collision."""
    ids = np.array([_numeric_track_id(track_id) for track_id in track_ids], dtype=np.int64)
    unique, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        clashing = [track_ids[i] for i in np.flatnonzero(ids == unique[counts > 1][0])]
        raise ScenarioReadError(csv_path, f"track ids {clashing} map to the same numeric id")
    return ids


def _numeric_track_id(track_id: str) -> int:
    try:
        value = uuid.UUID(track_id).int
    except ValueError:
        value = 1 << 63
    if value < 1 << 63:
        return value
    digest = int.from_bytes(hashlib.blake2b(track_id.encode("utf-8"), digest_size=8).digest(), "big")
    return -1 - (digest >> 1)


def _categories(object_type: np.ndarray, visible_now: np.ndarray) -> np.ndarray:
    categories = np.where(visible_now, AGENT_CATEGORIES.index("unscored"), AGENT_CATEGORIES.index("track_fragment"))
    categories[object_type == "AV"] = AGENT_CATEGORIES.index("unscored")
    categories[object_type == "AGENT"] = AGENT_CATEGORIES.index("focal")
    return categories.astype(np.int64)


# --- csv checks ------------------------------------------------------------------------------------


def _read_csv(csv_path: Path) -> pd.DataFrame:
    if not csv_path.is_file():
        raise ScenarioReadError(csv_path, "file not found")
    try:
        frame = pd.read_csv(
            csv_path,
            dtype={"TRACK_ID": str, "OBJECT_TYPE": str, "CITY_NAME": str},
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as error:
        raise ScenarioReadError(csv_path, f"not a readable csv ({error})") from error
    missing = [column for column in COLUMNS if column not in frame.columns]
    if missing:
        raise ScenarioReadError(csv_path, f"missing column(s) {', '.join(missing)} (expected {', '.join(COLUMNS)})")
    if frame.empty:
        raise ScenarioReadError(csv_path, "has a header but no rows")
    for column in ("TIMESTAMP", "X", "Y"):
        values = frame[column].to_numpy()
        if values.dtype != np.float64:
            values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=np.float64)
        _reject_rows(csv_path, column, ~np.isfinite(values), "missing, non-numeric or non-finite")
        frame[column] = values
    for column in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME"):
        _reject_rows(csv_path, column, frame[column].isna().to_numpy(), "empty")
    return frame


def _reject_rows(csv_path: Path, column: str, bad: np.ndarray, what: str) -> None:
    """Raise naming the column, the count and the first csv line (header = line 1) of the bad rows."""
    if bad.any():
        first_line = int(np.flatnonzero(bad)[0]) + 2
        raise ScenarioReadError(
            csv_path, f"column {column} has {int(bad.sum())} {what} value(s) (first at line {first_line})"
        )


def _check_unique_rows(csv_path: Path, frame: pd.DataFrame, row_key: np.ndarray, num_keys: int) -> None:
    """Raise if two rows share a (track, step) key, i.e. repeat a (TRACK_ID, TIMESTAMP) pair."""
    counts = np.bincount(row_key, minlength=num_keys)  # [K * T]
    if np.any(counts > 1):
        repeated = counts[row_key] > 1  # [R]
        first = frame.iloc[int(np.flatnonzero(repeated)[0])]
        raise ScenarioReadError(
            csv_path,
            f"{int(repeated.sum())} rows repeat a (TRACK_ID, TIMESTAMP) pair, e.g. track {first['TRACK_ID']} "
            f"at {first['TIMESTAMP']!r}",
        )


def _city(csv_path: Path, frame: pd.DataFrame) -> str:
    cities = sorted(frame["CITY_NAME"].unique())
    if len(cities) != 1 or cities[0] not in CITY_IDS:
        raise ScenarioReadError(csv_path, f"CITY_NAME must be one of {sorted(CITY_IDS)} for all rows, found {cities}")
    return str(cities[0])


def _track_object_types(csv_path: Path, frame: pd.DataFrame, track_code: np.ndarray, num_tracks: int) -> np.ndarray:
    kinds = frame["OBJECT_TYPE"].to_numpy(dtype=str)  # [R]
    unknown = sorted(str(kind) for kind in set(kinds) - set(OBJECT_TYPES))
    if unknown:
        raise ScenarioReadError(csv_path, f"OBJECT_TYPE values {unknown} are not one of {list(OBJECT_TYPES)}")
    kind_code = np.searchsorted(np.array(OBJECT_TYPES), kinds)  # [R] (OBJECT_TYPES is sorted)
    per_track = np.full(num_tracks, -1)
    per_track[track_code] = kind_code
    changing = per_track[track_code] != kind_code
    if changing.any():
        track = frame["TRACK_ID"].iloc[int(np.flatnonzero(changing)[0])]
        raise ScenarioReadError(csv_path, f"track {track} changes OBJECT_TYPE between rows")
    object_type = np.array(OBJECT_TYPES)[per_track]  # [K]
    num_agent, num_av = int((object_type == "AGENT").sum()), int((object_type == "AV").sum())
    if num_agent != 1:
        raise ScenarioReadError(csv_path, f"{num_agent} tracks have OBJECT_TYPE AGENT; exactly one is required")
    if num_av > 1:
        raise ScenarioReadError(csv_path, f"{num_av} tracks have OBJECT_TYPE AV; at most one is allowed")
    return object_type


# --- map -------------------------------------------------------------------------------------------


def _resolve_map(csv_path: Path, map_source: ArgoverseMap | str | Path | None, city: str) -> ArgoverseMap:
    if isinstance(map_source, ArgoverseMap):
        if map_source.city != city:
            raise ScenarioReadError(csv_path, f"CITY_NAME is {city} but the given map is of {map_source.city}")
        return map_source
    if map_source is not None:
        return load_argoverse_map(map_source, city)
    split_dir = csv_path.parent.parent if csv_path.parent.name == "data" else csv_path.parent
    candidates = [split_dir.parent / name for name in DEFAULT_MAP_DIRS]
    for candidate in candidates:
        if candidate.is_dir():
            try:
                return load_argoverse_map(candidate, city)
            except ScenarioReadError as error:
                if Path(error.path) != candidate:
                    raise
    raise ScenarioReadError(
        csv_path, f"no {city} map in {' or '.join(str(c) for c in candidates)}; pass the map folder (map_dir)"
    )


def _crop_lanes(csv_path: Path, argoverse_map: ArgoverseMap, observed: np.ndarray, margin: float) -> dict[str, object]:
    """The RawScenario lane fields for the lanes around the observed positions ``[K, 2]``."""
    low, high = observed.min(axis=0), observed.max(axis=0)  # [2], [2]
    centre = (low + high) / 2.0
    half_size = float((high - low).max() / 2.0 + margin)
    lane_ids = np.sort(argoverse_map.lane_ids_in_xy_bbox(float(centre[0]), float(centre[1]), half_size))  # [M]
    rows = argoverse_map.rows(lane_ids)
    offsets, points = argoverse_map.centerlines(lane_ids)
    edges = argoverse_map.relation_edges(lane_ids)
    num_lanes = len(lane_ids)
    return {
        "lane_ids": lane_ids,
        "lane_centerline_offsets": offsets,
        "lane_centerline_points": points,
        "lane_type": np.full(num_lanes, UNKNOWN, dtype=np.int64),
        "lane_is_intersection": argoverse_map.is_intersection_codes[rows],
        "lane_turn_direction": argoverse_map.turn_direction_codes[rows],
        "lane_traffic_control": argoverse_map.traffic_control_codes[rows],
        "polyline_offsets": offsets.copy(),
        "polyline_points": points.copy(),
        "polyline_lane": np.arange(num_lanes, dtype=np.int64),
        "polyline_side": np.full(num_lanes, POLYLINE_SIDES.index("center"), dtype=np.int64),
        "lane_left": edges["left"],
        "lane_right": edges["right"],
        "lane_predecessor": edges["predecessor"],
        "lane_successor": edges["successor"],
        "extras": {
            "map_source": argoverse_map.source,
            "lane_neighbors_known": argoverse_map.neighbors_known,
            "map_crop": [
                float(centre[0] - half_size),
                float(centre[1] - half_size),
                float(centre[0] + half_size),
                float(centre[1] + half_size),
            ],
        },
    }
