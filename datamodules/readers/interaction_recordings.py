"""INTERACTION raw recordings (v1.0) cut into windows read like cases, and the time split of the windows.

A recording is ``recorded_trackfiles/<location>/vehicle_tracks_<n>.csv`` with ``track_id, frame_id,
timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length, width``, and the sibling
``pedestrian_tracks_<n>.csv`` with ``track_id`` like ``P4`` and no ``psi_rad/length/width``. It is cut
into windows of ``num_historical_steps + num_future_steps`` frames every ``stride`` frames
(:func:`cut_recording`, :func:`recording_window_starts`); a window is renumbered like a v1.2 case
(frames ``1..40``, timestamps ``frame * 100`` ms, track ids ``1..N`` in order of first appearance in
the window, vehicles before pedestrians on ties, then by raw id) and read as a case by
:mod:`datamodules.readers.interaction` (agents, lanes, errors and skips as documented there).
:func:`split_windows_in_time` splits windows so that no training window shares, or comes within
``gap_frames`` of, a frame of a validation window. :func:`window_starts` is what
:class:`~datamodules.sources.InteractionSource` lists for a recording: its windows' start frames,
read from the frame columns alone.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.readers.interaction import (
    NUM_FUTURE_STEPS,
    NUM_HISTORICAL_STEPS,
    PEDESTRIAN_TRACK_COLUMNS,
    VEHICLE_TRACK_COLUMNS,
    TrackRows,
    build_scenario,
    default_map_path,
    integer_column,
    map_lanes,
    read_csv_columns,
    rows_from_frame,
)
from datamodules.scenario import RawScenario


def pedestrian_file_of(vehicle_csv: str | os.PathLike[str]) -> Path:
    """``pedestrian_tracks_<n>.csv`` next to ``vehicle_tracks_<n>.csv``."""
    path = Path(vehicle_csv)
    return path.with_name(path.name.replace("vehicle_tracks", "pedestrian_tracks"))


def read_recording(
    vehicle_csv: str | os.PathLike[str], pedestrian_csv: str | os.PathLike[str] | None = None
) -> pd.DataFrame:
    """The rows of a raw recording (vehicles, and pedestrians when the file exists) in one table.

    ``pedestrian_csv`` defaults to the sibling ``pedestrian_tracks_<n>.csv``; a missing default
    file means "no pedestrians", a missing explicit one is an error. Each file is validated (errors
    name it). Columns: the v1.0 vehicle columns plus ``source`` (0 vehicle, 1 pedestrian) and
    ``file``; rows sorted by frame (stable).
    """
    vehicle_path = Path(vehicle_csv)
    tables = [
        read_csv_columns(vehicle_path, VEHICLE_TRACK_COLUMNS, "vehicle track").assign(source=0, file=str(vehicle_path))
    ]
    pedestrian_path = Path(pedestrian_csv) if pedestrian_csv is not None else pedestrian_file_of(vehicle_path)
    if pedestrian_csv is not None or pedestrian_path.is_file():
        pedestrians = read_csv_columns(pedestrian_path, PEDESTRIAN_TRACK_COLUMNS, "pedestrian track")
        tables.append(
            pedestrians.assign(psi_rad=np.nan, length=np.nan, width=np.nan, source=1, file=str(pedestrian_path))
        )
    for table, path in zip(tables, (vehicle_path, pedestrian_path)):
        rows_from_frame(path, table, integer_ids=False)
    recording = pd.concat(tables, ignore_index=True)
    recording["frame_id"] = integer_column(vehicle_path, recording["frame_id"], "frame_id")
    return recording.iloc[np.argsort(recording["frame_id"].to_numpy(), kind="stable")].reset_index(drop=True)


def _recording_rows(recording: pd.DataFrame) -> tuple[TrackRows, np.ndarray]:
    """Rows of a (frame-sorted) recording with ``agent_ids`` = a track code, and each code's rank.

    The rank orders tracks: vehicles before pedestrians, then by the number in the id, then the id.
    """
    rows = rows_from_frame(Path(recording["file"].iloc[0]), recording, integer_ids=False)
    rows.step = rows.step + 1  # absolute frames
    codes, uniques = pd.factorize(pd.MultiIndex.from_arrays([recording["source"].to_numpy(), rows.track_ids]))
    rows.agent_ids = codes.astype(np.int64)

    def key(track: tuple[int, str]) -> tuple[int, float, str]:
        number = pd.to_numeric(track[1].lstrip("P"), errors="coerce")
        return track[0], float(number) if np.isfinite(number) else math.inf, track[1]

    ranked = sorted(range(len(uniques)), key=lambda code: key(uniques[code]))
    rank = np.empty(len(uniques), dtype=np.int64)
    rank[ranked] = np.arange(len(uniques))
    return rows, rank


def recording_window_starts(first_frame: int, last_frame: int, window_frames: int, stride: int) -> list[int]:
    """Start frames ``first_frame + k * stride`` of every window that ends by ``last_frame``."""
    if stride < 1 or window_frames < 1:
        raise ValueError(f"stride ({stride}) and window_frames ({window_frames}) must be >= 1")
    return list(range(first_frame, last_frame - window_frames + 2, stride))


@dataclass
class RecordingWindows:
    """The result of :func:`cut_recording`: the windows, and those left out with the reason."""

    scenarios: list[RawScenario]
    skipped: list[tuple[int, str]]  # (start frame, reason)
    start_frames: list[int]  # every candidate start frame, in order (case_id = index + 1)


def cut_recording(
    vehicle_csv: str | os.PathLike[str],
    map_path: str | os.PathLike[str] | None = None,
    stride: int = 10,
    split: str = "train",
    start_frames: Sequence[int] | None = None,
    pedestrian_csv: str | os.PathLike[str] | None = None,
    num_historical_steps: int = NUM_HISTORICAL_STEPS,
    num_future_steps: int = NUM_FUTURE_STEPS,
) -> RecordingWindows:
    """Cut a raw recording into cases of ``num_historical_steps + num_future_steps`` frames.

    Windows start every ``stride`` frames from the recording's first frame (over both files) and
    must end by its last frame. ``start_frames`` restricts the result to those windows (each must
    be one of the candidate starts). The location is the recording's folder name; ``map_path``
    defaults to ``<root>/maps/<location>.osm``.
    """
    vehicle_path = Path(vehicle_csv)
    location = vehicle_path.parent.name
    osm = Path(map_path) if map_path is not None else default_map_path(vehicle_path, location)
    lanes = map_lanes(osm)
    recording = read_recording(vehicle_path, pedestrian_csv)
    window = num_historical_steps + num_future_steps
    frames = recording["frame_id"].to_numpy()
    candidates = recording_window_starts(int(frames[0]), int(frames[-1]), window, stride) if len(frames) else []
    index_of = {start: index for index, start in enumerate(candidates)}
    wanted = candidates if start_frames is None else [int(start) for start in start_frames]
    files = (*sorted(set(recording["file"])), str(osm))
    all_rows, rank = _recording_rows(recording) if len(frames) else (None, None)
    scenarios: list[RawScenario] = []
    skipped: list[tuple[int, str]] = []
    for start in wanted:
        if start not in index_of:
            raise ValueError(f"{vehicle_path}: {start} is not a window start (stride {stride}, first {candidates[:1]})")
        lo, hi = np.searchsorted(frames, [start, start + window])
        rows = all_rows.take(slice(lo, hi))
        codes, first = np.unique(rows.agent_ids, return_index=True)
        renumber = np.empty(len(codes), dtype=np.int64)
        renumber[np.lexsort((rank[codes], rows.step[first]))] = np.arange(1, len(codes) + 1)
        rows.agent_ids = renumber[np.searchsorted(codes, rows.agent_ids)]
        rows.step = rows.step - start
        rows.timestamp = (rows.step + 1) * 0.1
        try:
            scenario = build_scenario(
                vehicle_path,
                rows,
                case_id=index_of[start] + 1,
                scenario_id=f"{location}_{vehicle_path.stem}_f{start}",
                location=location,
                split=split,
                lanes=lanes,
                num_historical_steps=num_historical_steps,
                num_future_steps=num_future_steps,
                source_files=files,
            )
        except ScenarioSkipped as skip:
            skipped.append((start, skip.reason))
            continue
        scenario.extras.update({"start_frame": start, "stride": stride, "recording": vehicle_path.stem})
        scenarios.append(scenario)
    return RecordingWindows(scenarios=scenarios, skipped=skipped, start_frames=candidates)


def split_windows_in_time(
    start_frames: Sequence[int],
    window_frames: int = NUM_HISTORICAL_STEPS + NUM_FUTURE_STEPS,
    val_fraction: float = 0.2,
    gap_frames: int = NUM_HISTORICAL_STEPS + NUM_FUTURE_STEPS,
    span: tuple[int, int] | None = None,
    train_fraction: float = 1.0,
) -> tuple[list[int], list[int]]:
    """Split window start frames into (train, val) by time, the validation windows last.

    The recording span ``[first, last]`` (``span``, the recording's first and last frame; default
    ``[first start, last start + window_frames - 1]``) is cut at frame
    ``B = first + round((1 - val_fraction) * span length)``: validation windows start at ``B`` or
    later, training windows end before ``B - gap_frames``. So a training window and a validation
    window never share a frame, and at least ``gap_frames`` frames (default one window, 4 s at
    10 Hz) separate them; the windows in between are in neither split. With ``span`` given the cut
    does not depend on the stride, so the two parts may be cut with different strides.

    ``train_fraction < 1`` keeps only the training windows inside the last ``train_fraction`` of the
    training frames ``[first, B - gap_frames)``, the ones nearest the validation part (for learning
    curves: less training data, the same validation windows and the same gap).
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if not 0.0 < train_fraction <= 1.0:
        raise ValueError(f"train_fraction must be in (0, 1], got {train_fraction}")
    if gap_frames < 0:
        raise ValueError(f"gap_frames must be >= 0, got {gap_frames}")
    starts = sorted(int(start) for start in start_frames)
    if not starts:
        return [], []
    first, last = span if span is not None else (starts[0], starts[-1] + window_frames - 1)
    boundary = first + math.floor((1.0 - val_fraction) * (last - first + 1) + 0.5)
    val = [start for start in starts if start >= boundary]
    train_end = boundary - gap_frames  # the first frame after the training part
    train_first = train_end - math.floor(train_fraction * (train_end - first) + 0.5)
    train = [start for start in starts if train_first <= start and start + window_frames - 1 < train_end]
    return train, val


def frame_column(path: Path) -> np.ndarray:
    """The ``frame_id`` column of a track file (nothing else is parsed)."""
    try:
        return pd.read_csv(path, usecols=["frame_id"])["frame_id"].to_numpy()
    except (OSError, ValueError) as error:
        raise ScenarioReadError(path, f"cannot read the frame_id column ({error})") from error


def window_starts(
    vehicle_csv: Path,
    window_frames: int,
    stride: int,
    windows: str = "all",
    val_fraction: float = 0.2,
    gap_frames: int = NUM_HISTORICAL_STEPS + NUM_FUTURE_STEPS,
    train_fraction: float = 1.0,
) -> list[int]:
    """The start frames of one recording's windows: all of them (``windows="all"``), or the ``"train"`` /
    ``"val"`` part of :func:`split_windows_in_time` cut at the recording's frame span (vehicle and
    pedestrian files), read from the frame columns alone."""
    first, last = None, None
    for path in (vehicle_csv, pedestrian_file_of(vehicle_csv)):
        if path.is_file():
            frames = frame_column(path)
            if len(frames):
                first = min(int(frames.min()), first if first is not None else int(frames.min()))
                last = max(int(frames.max()), last if last is not None else int(frames.max()))
    if first is None or last is None:
        return []
    starts = recording_window_starts(first, last, window_frames, stride)
    if windows == "all":
        return starts
    train, val = split_windows_in_time(
        starts, window_frames, val_fraction, gap_frames, span=(first, last), train_fraction=train_fraction
    )
    return train if windows == "train" else val
