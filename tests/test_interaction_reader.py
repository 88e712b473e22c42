"""INTERACTION reader: v1.2 case csv files, test columns, recordings cut into windows, bad input, real samples."""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.readers.interaction import list_interaction_cases, location_of, read_interaction_cases
from datamodules.readers.interaction_recordings import cut_recording, recording_window_starts, split_windows_in_time
from datamodules.readers.lanelet2_osm import load_lanelet2_map
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, POLYLINE_SIDES, RawScenario
from tests.synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm, write_recording

CAR, PED = "car", "pedestrian/bicycle"


def _tracks() -> list[SyntheticTrack]:
    return [
        SyntheticTrack("1", CAR, 1, 40, (5.0, 1.7), (8.0, 0.1), length=4.7, width=1.9),
        SyntheticTrack("2", PED, 3, 25, (11.0, -0.5), (0.0, 1.2)),
        SyntheticTrack("3", CAR, 15, 40, (0.0, 5.2), (6.0, 0.0)),  # first seen after the observed frames
        SyntheticTrack("4", CAR, 10, 10, (30.0, 1.8), (5.0, 0.2)),  # one observed step
        SyntheticTrack("5", PED, 1, 40, (12.0, 8.0), (0.0, 0.0)),  # standing still
    ]


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    write_lanelet2_osm(tmp_path / "maps" / "SYN_Road.osm")
    return tmp_path


def _case_file(root: Path, tracks: list[SyntheticTrack] | None = None, **kwargs: object) -> Path:
    cases = {
        1: tracks if tracks is not None else _tracks(),
        2: [SyntheticTrack("1", CAR, 1, 40, (0.0, 1.0), (5.0, 0.0))],
    }
    return write_case_csv(root / "train" / "SYN_Road_train.csv", cases, **kwargs)


# --- v1.2 case files -------------------------------------------------------------------------------


def test_case_file_converts(root: Path) -> None:
    path = _case_file(root)
    assert list_interaction_cases(path) == [1, 2]
    assert location_of(path) == "SYN_Road"
    scenarios = read_interaction_cases(path)
    assert [s.case_id for s in scenarios] == [1, 2]
    s = scenarios[0]
    assert (s.dataset, s.split, s.scenario_id, s.city) == ("interaction", "train", "SYN_Road_1", "SYN_Road")
    assert (s.num_historical_steps, s.num_future_steps) == (10, 30)
    assert s.agent_track_ids == ["1", "2", "4", "5"]  # track 3 is first seen at frame 15
    assert s.agent_ids.dtype == np.int64 and s.agent_ids.tolist() == [1, 2, 4, 5]
    assert np.allclose(s.timestamps, np.arange(1, 41) * 0.1)
    car, ped, single, still = (_tracks()[i] for i in (0, 1, 3, 4))
    for row, track in ((0, car), (1, ped), (2, single), (3, still)):
        visible = np.flatnonzero(s.agent_visible[row]) + 1
        assert visible.tolist() == list(range(track.first, track.last + 1))
        raw = pd.DataFrame(track.rows())
        assert np.allclose(s.agent_position[row, visible - 1], raw[["x", "y"]].to_numpy(float))
        assert np.allclose(s.agent_velocity[row, visible - 1], raw[["vx", "vy"]].to_numpy(float))
        assert np.all(np.isnan(s.agent_position[row, ~s.agent_visible[row]]))
    assert np.allclose(s.agent_heading[0, :40], round(math.atan2(0.1, 8.0), 3))
    assert np.allclose(s.agent_heading[1, 2:25], math.pi / 2)  # from the velocity
    assert np.all(np.isnan(s.agent_heading[3]))  # zero velocity: unknown, not atan2(0, 0) = 0
    assert s.agent_heading[2, 9] == pytest.approx(round(math.atan2(0.2, 5.0), 3))  # single step: psi_rad
    assert np.allclose(s.agent_length[[0, 2]], [4.7, 4.5]) and np.all(np.isnan(s.agent_length[[1, 3]]))
    assert np.allclose(s.agent_width[[0, 2]], [1.9, 1.8]) and np.all(np.isnan(s.agent_width[[1, 3]]))
    names = [AGENT_TYPES[t] for t in s.agent_type]
    assert names == ["vehicle", "pedestrian_or_bicycle", "vehicle", "pedestrian_or_bicycle"]
    assert s.agent_scored.tolist() == [True, False, True, False]  # every car (HPNet train/val rule)
    assert [AGENT_CATEGORIES[c] for c in s.agent_category] == ["scored", "unscored", "scored", "unscored"]
    assert (s.focal_index, s.av_index) == (-1, -1)


def test_lanes_are_the_whole_map(root: Path) -> None:
    s = read_interaction_cases(_case_file(root), case_ids=[2])[0]
    m = load_lanelet2_map(root / "maps" / "SYN_Road.osm")
    assert s.lane_ids.tolist() == [1, 2, 3, 4, 5, 6]
    assert len(s.polyline_lane) == 3 * 6
    assert s.polyline_lane.tolist() == np.repeat(np.arange(6), 3).tolist()
    assert [POLYLINE_SIDES[i] for i in s.polyline_side[:3]] == ["left", "center", "right"]
    for row in range(6):
        pieces = [
            s.polyline_points[s.polyline_offsets[3 * row + k] : s.polyline_offsets[3 * row + k + 1]] for k in range(3)
        ]
        assert np.array_equal(pieces[0], m.left_bound(row)) and np.array_equal(pieces[2], m.right_bound(row))
        assert np.array_equal(pieces[1], m.centerline(row))
        centerline = s.lane_centerline_points[s.lane_centerline_offsets[row] : s.lane_centerline_offsets[row + 1]]
        assert np.array_equal(centerline, m.centerline(row))
    # lanelet 2 (row 1) is the left neighbour of lanelet 1 (row 0); lanelet 3 (row 2) succeeds lanelet 1
    assert s.lane_left.T.tolist() == [[1, 0], [3, 2]]
    assert s.lane_right.T.tolist() == [[0, 1]]  # lanelet 1 is the right neighbour of lanelet 2
    assert [2, 0] in s.lane_successor.T.tolist() and [0, 2] in s.lane_predecessor.T.tolist()
    assert s.lane_type.tolist() == [0, 0, 0, 0, 0, 3]  # road -> vehicle, crosswalk -> pedestrian
    s.lane_ids[0] = 99  # every scenario gets its own writable copy
    assert read_interaction_cases(_case_file(root), case_ids=[2])[0].lane_ids[0] == 1


def test_test_split_columns(root: Path) -> None:
    tracks = [
        SyntheticTrack("7", CAR, 1, 10, (5.0, 1.7), (8.0, 0.0), track_to_predict=1, interesting_agent=1),
        SyntheticTrack("8", CAR, 1, 10, (5.0, 5.2), (7.0, 0.0), track_to_predict=1),
        SyntheticTrack("9", CAR, 4, 10, (25.0, 5.2), (7.0, 0.0)),
        SyntheticTrack("10", PED, 1, 10, (11.0, -0.5), (0.0, 1.2)),
    ]
    path = write_case_csv(root / "test_multi-agent" / "SYN_Road_obs.csv", {3: tracks}, test_columns=True)
    s = read_interaction_cases(path, split="test")[0]
    assert s.agent_track_ids == ["7", "8", "9", "10"]
    assert s.agent_scored.tolist() == [True, True, False, False]
    assert s.av_index == 0
    assert not s.agent_visible[:, 10:].any() and np.all(np.isnan(s.timestamps[10:]))
    assert s.extras["frame_ids"] == list(range(1, 41))


def test_track_ids_above_255_are_exact(root: Path) -> None:
    tracks = [SyntheticTrack(str(i), CAR, 1, 40, (i / 100.0, 1.7), (5.0, 0.0)) for i in (255, 256, 300, 70000)]
    s = read_interaction_cases(_case_file(root, tracks), case_ids=[1])[0]
    assert s.agent_ids.tolist() == [255, 256, 300, 70000]
    assert s.agent_track_ids == ["255", "256", "300", "70000"]


def test_case_without_observed_agent_is_a_counted_skip(root: Path) -> None:
    path = _case_file(root, [SyntheticTrack("3", CAR, 15, 40, (0.0, 5.2), (6.0, 0.0))])
    with pytest.raises(ScenarioSkipped, match="case 1: no agent observed"):
        read_interaction_cases(path)
    skipped: list[tuple[int, str]] = []
    scenarios = read_interaction_cases(path, skipped=skipped)
    assert [s.case_id for s in scenarios] == [2] and skipped == [(1, "no agent observed")]


def _edit_csv(path: Path, edit: Callable[[pd.DataFrame], object]) -> Path:
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    edit(frame)
    frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f.pop("vy"), r"missing column\(s\) \['vy'\]"),
        (lambda f: f.loc.__setitem__((3, "x"), ""), "non-finite x/y for track 1 at frame 4"),
        (lambda f: f.loc.__setitem__((3, "y"), "nan"), "non-finite x/y"),
        (lambda f: f.loc.__setitem__((4, "frame_id"), "4"), "duplicate rows for track 1 at frame 4"),
        (
            lambda f: f.loc.__setitem__((4, ["frame_id", "track_id"]), ["4", "1.0"]),
            "duplicate rows for track 1.0 at frame 4",
        ),
        (lambda f: f.loc.__setitem__((0, "frame_id"), "41"), "frame_id 41 outside 1..40"),
        (lambda f: f.loc.__setitem__((0, "case_id"), "1.5"), "non-integer value '1.5'"),
        (lambda f: f.loc.__setitem__((0, "track_id"), "A7"), "column track_id has a non-integer"),
        (lambda f: f.loc.__setitem__((0, "agent_type"), "truck"), "unknown agent_type 'truck'"),
        (lambda f: f.loc.__setitem__((1, "agent_type"), PED), "agent_type changes within a track"),
        (lambda f: f.loc.__setitem__((1, "timestamp_ms"), "soon"), "non-numeric timestamp_ms for track 1 at frame 2"),
        (lambda f: f.loc.__setitem__((1, "timestamp_ms"), "250"), "frame 2 has several timestamp_ms values"),
    ],
)
def test_bad_case_file_names_the_file(root: Path, edit: Callable[[pd.DataFrame], object], message: str) -> None:
    path = _edit_csv(_case_file(root), edit)
    with pytest.raises(ScenarioReadError, match=message) as info:
        read_interaction_cases(path)
    assert info.value.path == str(path)


def test_bad_test_columns(root: Path) -> None:
    tracks = [
        SyntheticTrack("7", CAR, 1, 10, (5.0, 1.7), (8.0, 0.0), track_to_predict=1, interesting_agent=1),
        SyntheticTrack("8", CAR, 1, 10, (5.0, 5.2), (7.0, 0.0), track_to_predict=1, interesting_agent=1),
    ]
    path = write_case_csv(root / "test" / "SYN_Road_obs.csv", {1: tracks}, test_columns=True)
    with pytest.raises(ScenarioReadError, match="2 interesting_agent tracks"):
        read_interaction_cases(path, split="test")
    _edit_csv(path, lambda f: f.loc.__setitem__((2, "track_to_predict"), "0"))
    with pytest.raises(ScenarioReadError, match="track_to_predict changes within a track"):
        read_interaction_cases(path, split="test")


def test_missing_files_and_cases(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ScenarioReadError, match="not found") as info:
        read_interaction_cases(root / "train" / "Nowhere_train.csv")
    assert "Nowhere_train.csv" in str(info.value)
    with pytest.raises(ScenarioReadError, match="not found"):
        list_interaction_cases(root / "train" / "Nowhere_train.csv")
    path = _case_file(root)
    with pytest.raises(ScenarioReadError, match="case 9 is not in the file"):
        read_interaction_cases(path, case_ids=[9])
    with pytest.raises(ScenarioReadError, match="lanelet2 map file not found") as info:
        read_interaction_cases(path, map_path=tmp_path / "maps" / "Other.osm")
    assert "Other.osm" in str(info.value)
    empty = root / "maps" / "Empty.osm"
    empty.write_text('<?xml version="1.0"?>\n<osm version="0.6"><node id="1" lat="0" lon="0" /></osm>\n')
    with pytest.raises(ScenarioReadError, match="has no lanelet") as info:
        read_interaction_cases(path, map_path=empty)
    assert info.value.path == str(empty)
    broken = root / "maps" / "Broken.osm"
    broken.write_text("<osm><node id='1' lat='0' lon='0'></osm>")
    with pytest.raises(ScenarioReadError, match="malformed lanelet2 osm"):
        read_interaction_cases(path, map_path=broken)


# --- raw recordings --------------------------------------------------------------------------------


def _recording(root: Path) -> Path:
    vehicles = [
        SyntheticTrack("3", CAR, 1, 60, (0.0, 1.7), (6.0, 0.0)),
        SyntheticTrack("300", CAR, 25, 100, (0.0, 5.2), (5.0, 0.0)),
    ]
    pedestrians = [
        SyntheticTrack("P1", PED, 5, 30, (11.0, -0.5), (0.0, 0.5)),
        SyntheticTrack("P2", PED, 30, 45, (12.0, 9.0), (0.0, -0.5)),
    ]
    return write_recording(root / "recorded_trackfiles" / "SYN_Road", vehicles, pedestrians)


def test_recording_is_cut_into_renumbered_cases(root: Path) -> None:
    path = _recording(root)
    result = cut_recording(path, stride=10)
    assert result.start_frames == [1, 11, 21, 31, 41, 51, 61] == recording_window_starts(1, 100, 40, 10)
    assert result.skipped == []
    assert [s.case_id for s in result.scenarios] == [1, 2, 3, 4, 5, 6, 7]
    s = result.scenarios[2]  # frames 21..60
    assert (s.scenario_id, s.city, s.extras["start_frame"], s.extras["stride"]) == (
        "SYN_Road_vehicle_tracks_000_f21",
        "SYN_Road",
        21,
        10,
    )
    # renumbered in order of first appearance in the window: 3 (frame 21), P1 (21), 300 (25), P2 (30)
    assert s.agent_track_ids == ["3", "P1", "300", "P2"]
    assert s.agent_ids.tolist() == [1, 2, 3, 4]
    assert np.allclose(s.timestamps, np.arange(1, 41) * 0.1)
    vehicle_rows = pd.read_csv(path)
    raw = vehicle_rows[(vehicle_rows.track_id == 300) & vehicle_rows.frame_id.between(21, 60)]
    steps = raw.frame_id.to_numpy() - 21
    assert np.allclose(s.agent_position[2, steps], raw[["x", "y"]].to_numpy())
    assert np.flatnonzero(s.agent_visible[2]).tolist() == steps.tolist()
    assert s.agent_scored.tolist() == [True, False, True, False]
    assert np.all(np.isnan(s.agent_length[[1, 3]]))
    # a chosen window, and one that is not a window start
    assert [w.case_id for w in cut_recording(path, stride=10, start_frames=[41]).scenarios] == [5]
    with pytest.raises(ValueError, match="not a window start"):
        cut_recording(path, stride=10, start_frames=[42])


def test_windows_of_two_recordings_of_one_location_have_distinct_ids(root: Path) -> None:
    first = _recording(root)
    second = first.with_name("vehicle_tracks_001.csv")
    shutil.copy(first, second)
    ids = [{s.scenario_id for s in cut_recording(path, stride=10).scenarios} for path in (first, second)]
    assert len(ids[0]) == len(ids[1]) == 7 and not ids[0] & ids[1]
    assert "SYN_Road_vehicle_tracks_001_f21" in ids[1]


def test_recording_window_without_agents_is_skipped(root: Path) -> None:
    vehicles = [
        SyntheticTrack("1", CAR, 1, 20, (0.0, 1.7), (6.0, 0.0)),
        SyntheticTrack("2", CAR, 70, 100, (0.0, 5.2), (5.0, 0.0)),
    ]
    path = write_recording(root / "recorded_trackfiles" / "SYN_Road", vehicles, [])
    result = cut_recording(path, stride=10)
    # a window is kept when a track has a row in its first 10 frames: track 1 (frames 1-20) or 2 (70-100)
    observed_starts = [start for start in result.start_frames if start <= 20 or 70 - 9 <= start <= 100]
    assert observed_starts == [1, 11, 61]
    assert [s.extras["start_frame"] for s in result.scenarios] == observed_starts
    assert [start for start, _ in result.skipped] == [
        start for start in result.start_frames if start not in observed_starts
    ]
    assert {reason for _, reason in result.skipped} == {"no agent observed"}


def test_bad_recordings_name_the_file(root: Path) -> None:
    path = _recording(root)
    pedestrians = path.with_name("pedestrian_tracks_000.csv")
    _edit_csv(pedestrians, lambda f: f.loc.__setitem__((2, "x"), ""))
    with pytest.raises(ScenarioReadError, match="non-finite x/y for track P1") as info:
        cut_recording(path)
    assert info.value.path == str(pedestrians)
    _recording(root)
    _edit_csv(path, lambda f: f.loc.__setitem__((5, "frame_id"), "5"))
    with pytest.raises(ScenarioReadError, match="duplicate rows for track 3 at frame 5") as info:
        cut_recording(path)
    assert info.value.path == str(path)
    _recording(root)
    _edit_csv(path, lambda f: f.pop("psi_rad"))
    with pytest.raises(ScenarioReadError, match=r"missing column\(s\) \['psi_rad'\]"):
        cut_recording(path)
    _recording(root)
    with pytest.raises(ScenarioReadError, match="pedestrian track file not found"):
        cut_recording(path, pedestrian_csv=path.with_name("pedestrian_tracks_009.csv"))


@settings(max_examples=60, deadline=None)
@given(
    first=st.integers(1, 50),
    length=st.integers(40, 600),
    stride=st.integers(1, 50),
    fraction=st.floats(0.05, 0.95),
    gap=st.integers(0, 80),
)
def test_time_split_never_overlaps(first: int, length: int, stride: int, fraction: float, gap: int) -> None:
    starts = recording_window_starts(first, first + length - 1, 40, stride)
    assert all(start + 39 <= first + length - 1 for start in starts)
    assert len(starts) == (length - 40) // stride + 1
    train, val = split_windows_in_time(starts, 40, fraction, gap)
    assert set(train) | set(val) <= set(starts) and not set(train) & set(val)
    if train and val:
        assert max(train) + 39 + gap < min(val)  # no shared frame, and at least `gap` frames between


def test_time_split_arguments() -> None:
    train, val = split_windows_in_time(list(range(1, 1962, 10)), 40, 0.2, 40)
    assert train and val
    with pytest.raises(ValueError, match="val_fraction"):
        split_windows_in_time([1, 11], 40, 1.0)
    with pytest.raises(ValueError, match="gap_frames"):
        split_windows_in_time([1, 11], 40, 0.5, -1)


# --- the real samples ------------------------------------------------------------------------------


def _interaction(sample_data: Path) -> Path:
    folder = sample_data / "interaction"
    if not folder.is_dir():
        pytest.skip(f"no INTERACTION samples under {folder}")
    return folder


def _lanelet_count(osm: Path) -> int:
    root = ElementTree.parse(osm).getroot()
    return sum(
        any(tag.get("k") == "type" and tag.get("v") == "lanelet" for tag in relation.findall("tag"))
        for relation in root.iter("relation")
    )


def _inside_any(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Even-odd ray casting, per point, over several polygons."""
    inside_any = np.zeros(len(points), dtype=bool)
    for polygon in polygons:
        a, b = polygon, np.roll(polygon, -1, axis=0)  # [V, 2]
        px, py = points[:, None, 0], points[:, None, 1]  # [Q, 1]
        crosses = (a[:, 1] > py) != (b[:, 1] > py)
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])
        inside_any |= (np.count_nonzero(crosses & (px < x_cross), axis=1) % 2) == 1
    return inside_any


MAX_OFF_LANELET_M = 5.0
"""A real car position is at most this far from a lanelet (parked or waiting cars; 2.0 m at most in the
real samples, while a misaligned map puts cars tens or hundreds of metres away)."""


def _distance_to_polygons(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Distance ``[Q]`` of each point to the nearest polygon edge (the distance to the polygon for a
    point outside it)."""
    best = np.full(len(points), np.inf)
    for polygon in polygons:
        a, b = polygon, np.roll(polygon, -1, axis=0)  # [V, 2]
        ab = b - a  # [V, 2]
        ap = points[:, None, :] - a[None]  # [Q, V, 2]
        t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)  # [Q, V]
        best = np.minimum(best, np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1, initial=np.inf))
    return best


def test_distance_to_polygons_hand_computed() -> None:
    square = [np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])]
    points = np.array([[1.0, 1.0], [5.0, 1.0], [-3.0, -4.0], [1.0, 2.0]])
    assert np.allclose(_distance_to_polygons(points, square), [1.0, 3.0, 5.0, 0.0])
    assert np.array_equal(_inside_any(points, square), [True, False, False, False])


def _check_against_raw(scenario: RawScenario, table: pd.DataFrame, map_path: Path, num_historical: int = 10) -> None:
    observed = table[table.frame_id <= num_historical]
    assert scenario.num_agents == observed.track_id.nunique()
    assert sorted(scenario.agent_ids.tolist()) == sorted(observed.track_id.astype(int).unique().tolist())
    assert scenario.agent_position.shape == (scenario.num_agents, 40, 2)
    assert scenario.num_lanes == _lanelet_count(map_path)
    cars = observed[observed.agent_type == "car"].track_id.nunique()
    assert int(scenario.agent_scored.sum()) == (
        int(table[table.track_to_predict == 1].track_id.nunique()) if "track_to_predict" in table else cars
    )
    for track_id in observed.track_id.unique()[:3]:
        rows = table[table.track_id == track_id]
        row = scenario.agent_ids.tolist().index(int(track_id))
        assert np.array_equal(scenario.agent_position[row, rows.frame_id.to_numpy() - 1], rows[["x", "y"]].to_numpy())
        assert int(scenario.agent_visible[row].sum()) == len(rows)


@pytest.mark.slow
def test_every_real_train_case_converts(sample_data: Path) -> None:
    folder = _interaction(sample_data)
    files = sorted((folder / "train").glob("*_train.csv"))
    assert files, f"no train csv under {folder / 'train'}"
    for path in files:
        map_path = folder / "maps" / f"{location_of(path)}.osm"
        table = pd.read_csv(path)
        scenarios = read_interaction_cases(path, map_path)
        assert [s.case_id for s in scenarios] == sorted(table.case_id.astype(int).unique().tolist())
        lanelet_map = load_lanelet2_map(map_path)
        polygons = [
            np.concatenate([lanelet_map.left_bound(r), lanelet_map.right_bound(r)[::-1]])
            for r in range(lanelet_map.num_lanelets)
        ]
        inside_file = []
        for scenario in scenarios:
            _check_against_raw(scenario, table[table.case_id == scenario.case_id], map_path)
            # the csv coordinates are the map's: cars drive on lanelets. Real cars also park or wait
            # off the lanelets (up to ~9 % of one real case's positions at DR_USA_Intersection_GL), so a
            # case holds the properties real data keeps: most positions on a lanelet, none far from one.
            cars = scenario.agent_type == AGENT_TYPES.index("vehicle")
            points = scenario.agent_position[cars][scenario.agent_visible[cars]]
            inside = _inside_any(points, polygons)
            assert inside.mean() > 0.5, f"{path.name} case {scenario.case_id}: most car positions off the map"
            far = _distance_to_polygons(points[~inside], polygons)
            assert (far <= MAX_OFF_LANELET_M).all(), (
                f"{path.name} case {scenario.case_id}: a car {far.max():.1f} m from every lanelet"
            )
            inside_file.append(inside)
        assert np.concatenate(inside_file).mean() >= 0.95, f"{path.name}: under 95 % of car positions on lanelets"


def test_real_test_obs_file_converts(sample_data: Path) -> None:
    folder = _interaction(sample_data)
    files = sorted((folder / "test_multi-agent").glob("*_obs.csv"))
    assert files, "no test_multi-agent obs file"
    for path in files:
        map_path = folder / "maps" / f"{location_of(path)}.osm"
        table = pd.read_csv(path)
        for scenario in read_interaction_cases(path, map_path, split="test"):
            case = table[table.case_id == scenario.case_id]
            _check_against_raw(scenario, case, map_path)
            ego = case[case.interesting_agent == 1].track_id.unique()
            assert scenario.agent_ids[scenario.av_index] == ego[0]
            assert not scenario.agent_visible[:, 10:].any()


def test_real_recording_cut_into_windows(sample_data: Path) -> None:
    recordings = _interaction(sample_data) / "recorded_trackfiles"
    vehicle_csvs = sorted(recordings.glob("*/vehicle_tracks_*.csv"))
    if not vehicle_csvs:
        pytest.skip(f"no <location>/vehicle_tracks_*.csv recording under {recordings}")
    vehicle_csv = vehicle_csvs[0]
    folder = vehicle_csv.parent
    stride = 20
    pedestrian_csv = folder / vehicle_csv.name.replace("vehicle", "pedestrian")
    vehicles = pd.read_csv(vehicle_csv)
    pedestrians = pd.read_csv(pedestrian_csv) if pedestrian_csv.is_file() else vehicles.iloc[:0]
    frames = np.concatenate([vehicles.frame_id.to_numpy(), pedestrians.frame_id.to_numpy()])
    first, last = int(frames.min()), int(frames.max())
    expected_windows = (last - first + 1 - 40) // stride + 1
    observed = {start for start in range(first, last - 38, stride) if np.any((frames >= start) & (frames < start + 10))}
    result = cut_recording(vehicle_csv, stride=stride)
    assert len(result.start_frames) == expected_windows
    assert len(result.scenarios) == len(observed) and len(result.skipped) == expected_windows - len(observed)
    for s in result.scenarios[:: max(1, len(result.scenarios) // 5)]:
        start = s.extras["start_frame"]
        window = pd.concat([vehicles.assign(track_id=vehicles.track_id.astype(str)), pedestrians])
        window = window[window.frame_id.between(start, start + 39)]
        seen = window[window.frame_id < start + 10]
        assert sorted(s.agent_track_ids) == sorted(seen.track_id.unique().tolist())
        assert s.num_lanes == _lanelet_count(recordings.parent / "maps" / f"{folder.name}.osm")
        for track_id in seen.track_id.unique()[:3]:
            rows = window[window.track_id == track_id]
            row = s.agent_track_ids.index(track_id)
            assert np.array_equal(s.agent_position[row, rows.frame_id.to_numpy() - start], rows[["x", "y"]].to_numpy())
    train, val = split_windows_in_time(result.start_frames, 40, 0.2, 40)
    assert train and val and max(train) + 39 + 40 < min(val)


@settings(max_examples=60, deadline=None)
@given(length=st.integers(200, 900), stride=st.integers(1, 20), fraction=st.floats(0.05, 1.0))
def test_train_fraction_keeps_the_latest_training_windows(length: int, stride: int, fraction: float) -> None:
    """Less training data from the end of the training part; the validation part does not change."""
    starts = recording_window_starts(1, length, 40, stride)
    full_train, full_val = split_windows_in_time(starts, 40, 0.2, 40, span=(1, length))
    train, val = split_windows_in_time(starts, 40, 0.2, 40, span=(1, length), train_fraction=fraction)
    assert val == full_val
    assert train == full_train[len(full_train) - len(train) :]  # a suffix of the full training part
    training_frames = max(full_train) + 39 if full_train else 0  # >= the frames the full part covers
    cut = (1 - fraction) * training_frames  # kept windows start after about this frame
    assert all(start >= cut - 1 - 40 for start in train)
    assert all(start < cut + 40 + 1 for start in full_train if start not in train)
    if fraction == 1.0:
        assert train == full_train


def test_train_fraction_hand_case() -> None:
    """Frames 1-2000, stride 10: the cut is at 1601, training frames are 1-1560; half of them is
    781-1560, so the windows starting 781, 791, ..., 1521 (ending by frame 1560)."""
    starts = recording_window_starts(1, 2000, 40, 10)
    train, val = split_windows_in_time(starts, 40, 0.2, 40, span=(1, 2000), train_fraction=0.5)
    assert train == list(range(781, 1522, 10)) and val == list(range(1601, 1962, 10))
    with pytest.raises(ValueError, match="train_fraction"):
        split_windows_in_time(starts, 40, 0.2, 40, train_fraction=0.0)
