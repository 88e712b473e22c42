"""The Argoverse 1 csv reader: synthetic sequences on a written official-format map, and the real samples."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from datamodules.errors import ScenarioReadError
from datamodules.graph import build_graph
from datamodules.readers.argoverse1 import derive_heading, read_argoverse1_scenario
from datamodules.readers.argoverse1_map import load_argoverse_map
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, POLYLINE_SIDES, UNKNOWN
from tests.synthetic_argoverse1 import (
    CSV_HEADER,
    TrackRows,
    demo_lanes,
    regular_timestamps,
    sequence_rows,
    track_id,
    write_derived_map,
    write_official_map,
    write_sequence_csv,
)

H, F = 20, 30


def naive_velocity(positions: np.ndarray, visible: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """Per agent, per step: difference to the previous visible step over the real time difference."""
    velocity = np.full(positions.shape, np.nan)
    for n in range(len(positions)):
        previous = None
        for t in range(positions.shape[1]):
            if not visible[n, t]:
                continue
            if previous is not None:
                velocity[n, t] = (positions[n, t] - positions[n, previous]) / (timestamps[t] - timestamps[previous])
            previous = t
    return velocity


def naive_heading(positions: np.ndarray, visible: np.ndarray, min_displacement: float) -> np.ndarray:
    """Per step: scan back for the latest visible step far enough away; else keep the last heading."""
    heading = np.full(visible.shape, np.nan)
    for n in range(len(positions)):
        last = np.nan
        for t in range(positions.shape[1]):
            if not visible[n, t]:
                continue
            for a in range(t - 1, -1, -1):
                if visible[n, a] and np.linalg.norm(positions[n, t] - positions[n, a]) >= min_displacement:
                    delta = positions[n, t] - positions[n, a]
                    last = np.arctan2(delta[1], delta[0])
                    break
            heading[n, t] = last
    return heading


def raw_tracks(csv_path: Path, num_historical_steps: int) -> tuple[pd.DataFrame, np.ndarray, list[str]]:
    """The raw rows, the sorted unique timestamps and the ids of the tracks seen in the history."""
    frame = pd.read_csv(csv_path)
    timestamps = np.sort(frame["TIMESTAMP"].unique())
    observed = frame[frame["TIMESTAMP"] <= timestamps[num_historical_steps - 1]]
    return frame, timestamps, list(dict.fromkeys(observed["TRACK_ID"]))


@pytest.fixture
def map_dir(tmp_path: Path) -> Path:
    write_official_map(tmp_path / "map_files", "PIT", demo_lanes())
    return tmp_path / "map_files"


def write_demo(
    tmp_path: Path, name: str = "7.csv", num_steps: int = H + F, timestamps: np.ndarray | None = None, **kwargs: object
) -> Path:
    timestamps = regular_timestamps(num_steps) if timestamps is None else timestamps
    return write_sequence_csv(tmp_path / "train" / "data" / name, sequence_rows(num_steps), timestamps, **kwargs)


# --- synthetic sequences on the official-format map ----------------------------------------------------


def test_synthetic_sequence_agents_and_steps(tmp_path: Path, map_dir: Path) -> None:
    csv_path = write_demo(tmp_path)
    scenario = read_argoverse1_scenario(csv_path, map_dir, split="train")
    tracks = sequence_rows(H + F)
    observed = [track for track in tracks if min(track.steps) < H]
    assert scenario.dataset == "argoverse1" and scenario.scenario_id == "7" and scenario.city == "PIT"
    assert scenario.agent_track_ids == [track.track_id for track in observed]
    assert scenario.num_steps == H + F
    np.testing.assert_array_equal(scenario.timestamps, regular_timestamps(H + F))
    for n, track in enumerate(observed):
        np.testing.assert_array_equal(scenario.agent_visible[n], np.isin(np.arange(H + F), track.steps))
        np.testing.assert_array_equal(scenario.agent_position[n, track.steps], track.positions)
        assert np.isnan(scenario.agent_position[n, ~scenario.agent_visible[n]]).all()
    kinds = [track.object_type for track in observed]
    assert scenario.focal_index == kinds.index("AGENT") and scenario.av_index == kinds.index("AV")
    np.testing.assert_array_equal(scenario.agent_scored, [kind == "AGENT" for kind in kinds])
    expected_type = {"AGENT": "vehicle", "AV": "vehicle", "OTHERS": "unknown"}
    assert [AGENT_TYPES[i] for i in scenario.agent_type] == [expected_type[kind] for kind in kinds]
    # the late OTHERS track is visible at the current step (19): unscored
    assert [AGENT_CATEGORIES[i] for i in scenario.agent_category] == ["unscored", "focal", "unscored", "unscored"]
    assert scenario.agent_ids.tolist() == [uuid.UUID(track.track_id).int for track in observed]
    assert scenario.agent_ids.dtype == np.int64
    assert np.isnan(scenario.agent_length).all() and np.isnan(scenario.agent_width).all()
    assert scenario.source_files[0] == str(csv_path) and scenario.extras["map_source"] == "official"


def test_track_fragment_category_and_unobserved_tracks(tmp_path: Path, map_dir: Path) -> None:
    tracks = sequence_rows(H + F)
    tracks.append(TrackRows(track_id(5), "OTHERS", [0, 1, 2], np.array([[30.0, 0.0], [31.0, 0.0], [32.0, 0.0]])))
    csv_path = write_sequence_csv(tmp_path / "a.csv", tracks, regular_timestamps(H + F))
    scenario = read_argoverse1_scenario(csv_path, map_dir)
    fragment = scenario.agent_track_ids.index(track_id(5))
    assert AGENT_CATEGORIES[scenario.agent_category[fragment]] == "track_fragment"
    assert track_id(70400) not in scenario.agent_track_ids  # only in the future: not an agent


@pytest.mark.parametrize("irregular", [False, True])
def test_velocity_and_heading_against_naive_loops(tmp_path: Path, map_dir: Path, irregular: bool) -> None:
    rng = np.random.default_rng(3)
    spacing = rng.uniform(0.05, 0.5, H + F) if irregular else np.full(H + F, 0.1)
    timestamps = 315971499.0 + np.cumsum(spacing)
    tracks = sequence_rows(H + F)
    gappy_steps = [0, 1, 2, 6, 7, 15, 19, 30, 31]
    curve = np.stack([np.linspace(0, 40, len(gappy_steps)), np.sin(np.arange(len(gappy_steps)))], axis=1)
    tracks.append(TrackRows(track_id(9), "OTHERS", gappy_steps, curve))
    csv_path = write_sequence_csv(tmp_path / "v.csv", tracks, timestamps)
    scenario = read_argoverse1_scenario(csv_path, map_dir)
    np.testing.assert_array_equal(scenario.timestamps, timestamps)
    expected_velocity = naive_velocity(scenario.agent_position, scenario.agent_visible, timestamps)
    np.testing.assert_allclose(scenario.agent_velocity, expected_velocity, rtol=1e-9, atol=1e-9)
    expected_heading = naive_heading(scenario.agent_position, scenario.agent_visible, 1.0)
    np.testing.assert_allclose(scenario.agent_heading, expected_heading, rtol=0, atol=1e-12)
    # the AGENT drives east at 1 m per step whatever the spacing: speed is 1 m over the real time step
    focal = scenario.focal_index
    np.testing.assert_allclose(scenario.agent_velocity[focal, 1:, 0], 1.0 / np.diff(timestamps), rtol=1e-6)
    np.testing.assert_allclose(scenario.agent_heading[focal, 1:], 0.0, atol=1e-9)


def test_first_step_single_step_and_stationary_agents(tmp_path: Path, map_dir: Path) -> None:
    scenario = read_argoverse1_scenario(write_demo(tmp_path), map_dir)
    ids = scenario.agent_track_ids
    focal, parked, late = scenario.focal_index, ids.index(track_id(70303)), ids.index(track_id(70377))
    # first visible step: no earlier position, so velocity and heading are unknown
    assert np.isnan(scenario.agent_velocity[focal, 0]).all() and np.isnan(scenario.agent_heading[focal, 0])
    # the late track is seen at a single observed step (19): nan velocity and heading there
    assert scenario.agent_visible[late, :H].sum() == 1 and scenario.agent_visible[late, H - 1]
    assert np.isnan(scenario.agent_velocity[late, H - 1]).all() and np.isnan(scenario.agent_heading[late, H - 1])
    # it moves west at 0.5 m per step: its heading becomes known once it is 1 m away from a visible step
    np.testing.assert_allclose(scenario.agent_heading[late, H + 1 :], np.pi)
    assert np.isnan(scenario.agent_heading[late, H])
    # the parked car's 3 cm jitter never makes a heading; its velocity is the honest (noisy) difference
    assert np.isnan(scenario.agent_heading[parked]).all()
    assert np.isfinite(scenario.agent_velocity[parked, 1:]).all()
    # a car that stops keeps its last heading
    positions = np.array([[[0.0, 0.0], [0.0, 2.0], [0.0, 4.0], [0.0, 4.01], [0.0, 4.0]]])
    heading = derive_heading(positions, np.ones((1, 5), dtype=bool), 1.0)
    np.testing.assert_allclose(heading[0, 1:], np.pi / 2)


def test_lanes_cropped_around_observed_agents(tmp_path: Path, map_dir: Path) -> None:
    csv_path = write_demo(tmp_path)
    argoverse_map = load_argoverse_map(map_dir, "PIT")
    crops = {}
    for margin in (50.0, 1000.0):
        scenario = read_argoverse1_scenario(csv_path, argoverse_map, map_radius=margin)
        observed = scenario.agent_position[:, :H][scenario.agent_visible[:, :H]]
        low, high = observed.min(axis=0), observed.max(axis=0)
        centre, half = (low + high) / 2, (high - low).max() / 2 + margin
        expected = sorted(
            lane.lane_id
            for lane, box in zip(demo_lanes(), argoverse_map.halluc_bboxes)
            if box[0] <= centre[0] + half
            and box[2] >= centre[0] - half
            and box[1] <= centre[1] + half
            and box[3] >= centre[1] - half
        )
        assert scenario.lane_ids.tolist() == expected
        crops[margin] = expected
        by_id = {lane.lane_id: lane for lane in demo_lanes()}
        lane_ids = scenario.lane_ids.tolist()
        for m, lane_id in enumerate(lane_ids):
            lane = by_id[lane_id]
            centerline = scenario.lane_centerline_points[
                scenario.lane_centerline_offsets[m] : scenario.lane_centerline_offsets[m + 1]
            ]
            np.testing.assert_array_equal(centerline, lane.points)
            assert scenario.lane_is_intersection[m] == int(lane.is_intersection)
            assert scenario.lane_traffic_control[m] == int(lane.traffic_control)
            assert scenario.lane_turn_direction[m] == ["NONE", "LEFT", "RIGHT"].index(lane.turn_direction)
        assert (scenario.lane_type == UNKNOWN).all()
        np.testing.assert_array_equal(scenario.polyline_points, scenario.lane_centerline_points)
        np.testing.assert_array_equal(scenario.polyline_lane, np.arange(len(lane_ids)))
        assert (scenario.polyline_side == POLYLINE_SIDES.index("center")).all()
        expected_edges = {
            "lane_successor": {
                (lane_ids.index(s), j) for j, i in enumerate(lane_ids) for s in by_id[i].successors if s in lane_ids
            },
            "lane_predecessor": {
                (lane_ids.index(p), j) for j, i in enumerate(lane_ids) for p in by_id[i].predecessors if p in lane_ids
            },
            "lane_left": {
                (lane_ids.index(by_id[i].left), j) for j, i in enumerate(lane_ids) if by_id[i].left in lane_ids
            },
            "lane_right": {
                (lane_ids.index(by_id[i].right), j) for j, i in enumerate(lane_ids) if by_id[i].right in lane_ids
            },
        }
        for name, edges in expected_edges.items():
            assert {tuple(edge) for edge in getattr(scenario, name).T.tolist()} == edges, name
    assert 500 not in crops[50.0] and 500 in crops[1000.0]  # the far lane only comes with a wide margin


def test_derived_map_source_and_default_map_folder(tmp_path: Path) -> None:
    write_derived_map(tmp_path / "map_derived", "PIT", demo_lanes())
    csv_path = write_demo(tmp_path)  # tmp_path/train/data/7.csv: the map is found under tmp_path
    scenario = read_argoverse1_scenario(csv_path)
    assert scenario.extras["map_source"] == "derived" and scenario.extras["lane_neighbors_known"] is False
    assert (scenario.lane_is_intersection == UNKNOWN).all() and (scenario.lane_turn_direction == UNKNOWN).all()
    assert scenario.lane_left.shape == (2, 0) and scenario.lane_right.shape == (2, 0)
    lane_ids = scenario.lane_ids.tolist()
    successors = {(lane_ids[i], lane_ids[j]) for i, j in scenario.lane_successor.T.tolist()}
    assert (300, 201) in successors and (202, 201) in successors and (101, 100) in successors
    write_official_map(tmp_path / "map_files", "PIT", demo_lanes())
    assert read_argoverse1_scenario(csv_path).extras["map_source"] == "official"  # map_files comes first
    assert read_argoverse1_scenario(csv_path, map_dir=tmp_path / "map_derived").extras["map_source"] == "derived"


def test_test_split_has_observed_steps_only(tmp_path: Path, map_dir: Path) -> None:
    tracks = [track for track in sequence_rows(H) if min(track.steps) < H]
    csv_path = write_sequence_csv(tmp_path / "test_obs" / "data" / "3.csv", tracks, regular_timestamps(H))
    scenario = read_argoverse1_scenario(csv_path, map_dir, split="test_obs")
    assert scenario.num_steps == H + F and scenario.split == "test_obs"
    np.testing.assert_array_equal(scenario.timestamps[:H], regular_timestamps(H))
    assert np.isnan(scenario.timestamps[H:]).all()
    assert not scenario.agent_visible[:, H:].any()
    assert scenario.num_agents == len(tracks)
    with pytest.raises(ScenarioReadError, match="20 distinct timestamps, but split 'train' needs 50"):
        read_argoverse1_scenario(csv_path, map_dir, split="train")
    with pytest.raises(ScenarioReadError, match="50 distinct timestamps, but split 'test' needs 20"):
        read_argoverse1_scenario(write_demo(tmp_path), map_dir, split="test")


def test_numeric_ids_for_ids_that_are_not_small_uuids(tmp_path: Path, map_dir: Path) -> None:
    tracks = sequence_rows(H + F)
    tracks[2].track_id = "ffffffff-ffff-ffff-ffff-ffffffffffff"
    tracks[3].track_id = "car-17"
    scenario = read_argoverse1_scenario(
        write_sequence_csv(tmp_path / "x.csv", tracks, regular_timestamps(H + F)), map_dir
    )
    assert scenario.agent_ids[0] == 0 and scenario.agent_ids[1] == 0x70324
    assert scenario.agent_ids[2] < 0 and scenario.agent_ids[3] < 0 and scenario.agent_ids[2] != scenario.agent_ids[3]
    assert scenario.agent_track_ids[3] == "car-17"


# --- bad input -------------------------------------------------------------------------------------


def _edit_rows(tracks: list[TrackRows], case: str) -> list[TrackRows]:
    if case == "two_agents":
        tracks[2].object_type = "AGENT"
    elif case == "no_agent":
        tracks[1].object_type = "OTHERS"
    elif case == "two_avs":
        tracks[2].object_type = "AV"
    elif case == "agent_only_in_future":
        tracks[1] = TrackRows(tracks[1].track_id, "AGENT", list(range(H, H + F)), tracks[1].positions[H:])
    elif case == "far_from_lanes":
        for track in tracks:
            track.positions = track.positions + 5000.0
    elif case == "duplicate_row":
        tracks[2].steps = tracks[2].steps[:5] + [4] + tracks[2].steps[6:]
    return tracks


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("two_agents", "2 tracks have OBJECT_TYPE AGENT; exactly one is required"),
        ("no_agent", "0 tracks have OBJECT_TYPE AGENT"),
        ("two_avs", "2 tracks have OBJECT_TYPE AV"),
        ("agent_only_in_future", "the AGENT track has no row at the observed steps"),
        (
            "duplicate_row",
            r"2 rows repeat a \(TRACK_ID, TIMESTAMP\) pair, e.g. track 00000000-0000-0000-0000-000000070303",
        ),
    ],
)
def test_bad_tracks(tmp_path: Path, map_dir: Path, case: str, match: str) -> None:
    csv_path = write_sequence_csv(
        tmp_path / "bad.csv", _edit_rows(sequence_rows(H + F), case), regular_timestamps(H + F)
    )
    with pytest.raises(ScenarioReadError, match=match) as error:
        read_argoverse1_scenario(csv_path, map_dir)
    assert error.value.path == str(csv_path) and str(csv_path) in str(error.value)


def test_no_lanes_around_the_agents_gives_a_scenario_without_lanes(tmp_path: Path, map_dir: Path) -> None:
    csv_path = write_sequence_csv(
        tmp_path / "far.csv", _edit_rows(sequence_rows(H + F), "far_from_lanes"), regular_timestamps(H + F)
    )
    raw = read_argoverse1_scenario(csv_path, map_dir)
    raw.validate()
    assert raw.num_lanes == 0 and len(raw.polyline_offsets) == 1 and raw.lane_successor.shape == (2, 0)
    assert build_graph(raw)["lane"].num_nodes == 0


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            lambda text: text.replace(",PIT\n", ",NYC\n"),
            r"CITY_NAME must be one of \['MIA', 'PIT'\] for all rows, found \['NYC'\]",
        ),
        (lambda text: text.replace(",PIT\n", ",MIA\n", 3), r"found \['MIA', 'PIT'\]"),
        (lambda text: text.replace(CSV_HEADER, "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME"), "missing column"),
        (
            lambda text: text.replace(CSV_HEADER, "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y_,CITY_NAME"),
            r"missing column\(s\) Y ",
        ),
        (
            lambda text: _replace_field(text, line=5, column=3, value=""),
            "column X has 1 missing, non-numeric or non-finite value.*line 5",
        ),
        (lambda text: _replace_field(text, line=9, column=4, value="nan"), "column Y has 1 missing.*line 9"),
        (lambda text: _replace_field(text, line=7, column=4, value="inf"), "column Y has 1 missing.*line 7"),
        (lambda text: _replace_field(text, line=3, column=0, value="abc"), "column TIMESTAMP has 1 missing"),
        (lambda text: _replace_field(text, line=4, column=2, value="BUS"), r"OBJECT_TYPE values \['BUS'\]"),
        (lambda text: _replace_field(text, line=6, column=1, value=""), "column TRACK_ID has 1 empty value.*line 6"),
        (lambda text: CSV_HEADER + "\n", "has a header but no rows"),
        (lambda text: "", "not a readable csv"),
        (lambda text: text + "1,2,3,4,5,6,7,8\n", "not a readable csv"),
        (lambda text: "\x00\xff garbage", "not a readable csv|missing column"),
        (lambda text: "\n".join(text.splitlines()[:120]) + "\n", "distinct timestamps, but split 'train' needs 50"),
    ],
)
def test_bad_csv_content(tmp_path: Path, map_dir: Path, edit: object, match: str) -> None:
    csv_path = write_demo(tmp_path)
    csv_path.write_text(edit(csv_path.read_text()))  # type: ignore[operator]
    with pytest.raises(ScenarioReadError, match=match) as error:
        read_argoverse1_scenario(csv_path, map_dir)
    assert error.value.path == str(csv_path)


def _replace_field(text: str, line: int, column: int, value: str) -> str:
    lines = text.splitlines()
    fields = lines[line - 1].split(",")
    fields[column] = value
    lines[line - 1] = ",".join(fields)
    return "\n".join(lines) + "\n"


def test_extra_columns_are_ignored(tmp_path: Path, map_dir: Path) -> None:
    csv_path = write_demo(tmp_path)
    reference = read_argoverse1_scenario(csv_path, map_dir)
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join([lines[0] + ",EXTRA"] + [line + ",1" for line in lines[1:]]) + "\n")
    scenario = read_argoverse1_scenario(csv_path, map_dir)
    np.testing.assert_array_equal(scenario.agent_position, reference.agent_position)


def test_object_type_changing_within_a_track(tmp_path: Path, map_dir: Path) -> None:
    csv_path = write_demo(tmp_path)
    lines = csv_path.read_text().splitlines()
    index = next(i for i, line in enumerate(lines) if ",OTHERS," in line and track_id(70303) in line and i > 20)
    lines[index] = lines[index].replace(",OTHERS,", ",AV,")
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ScenarioReadError, match=f"track {track_id(70303)} changes OBJECT_TYPE"):
        read_argoverse1_scenario(csv_path, map_dir)


def test_missing_files_and_wrong_map(tmp_path: Path, map_dir: Path) -> None:
    with pytest.raises(ScenarioReadError, match="nope.csv: file not found"):
        read_argoverse1_scenario(tmp_path / "nope.csv", map_dir)
    csv_path = write_demo(tmp_path)
    with pytest.raises(ScenarioReadError, match="no PIT map"):
        read_argoverse1_scenario(csv_path, tmp_path / "empty")
    elsewhere = write_sequence_csv(
        tmp_path / "elsewhere" / "val" / "data" / "1.csv", sequence_rows(H + F), regular_timestamps(H + F)
    )
    with pytest.raises(ScenarioReadError, match=r"no PIT map in .*map_files or .*map_derived; pass the map folder"):
        read_argoverse1_scenario(elsewhere)
    write_official_map(tmp_path / "mia", "MIA", demo_lanes())
    with pytest.raises(ScenarioReadError, match="CITY_NAME is PIT but the given map is of MIA"):
        read_argoverse1_scenario(csv_path, load_argoverse_map(tmp_path / "mia", "MIA"))


# --- the real samples --------------------------------------------------------------------------------


def _real_csvs(sample_data: Path) -> list[tuple[str, Path]]:
    root = sample_data / "argoverse1"
    return [
        (split, path)
        for split in ("train", "val", "test_obs")
        for path in sorted((root / split / "data").glob("*.csv"))
    ]


def test_every_real_sample_converts_and_matches_the_raw_rows(sample_data: Path) -> None:
    files = _real_csvs(sample_data)
    assert files, "no Argoverse 1 csv in the samples"
    map_dir = sample_data / "argoverse1" / "map_derived"
    for split, csv_path in files:
        scenario = read_argoverse1_scenario(csv_path, map_dir, split=split)
        frame, timestamps, observed_ids = raw_tracks(csv_path, H)
        assert scenario.agent_track_ids == observed_ids, csv_path
        assert scenario.num_steps == H + F
        np.testing.assert_array_equal(scenario.timestamps[: len(timestamps)], timestamps)
        assert len(timestamps) == (H if split.startswith("test") else H + F)
        rows_per_track = frame.groupby("TRACK_ID").size()
        np.testing.assert_array_equal(scenario.agent_visible.sum(axis=1), rows_per_track[observed_ids].to_numpy())
        kinds = frame.drop_duplicates("TRACK_ID").set_index("TRACK_ID")["OBJECT_TYPE"]
        assert scenario.agent_track_ids[scenario.focal_index] == kinds[kinds == "AGENT"].index[0]
        assert scenario.agent_track_ids[scenario.av_index] == kinds[kinds == "AV"].index[0]
        picked = {scenario.focal_index, scenario.av_index, scenario.num_agents - 1, scenario.num_agents // 2}
        for n in picked:
            rows = frame[frame["TRACK_ID"] == scenario.agent_track_ids[n]].sort_values("TIMESTAMP")
            steps = np.searchsorted(timestamps, rows["TIMESTAMP"].to_numpy())
            np.testing.assert_array_equal(scenario.agent_position[n, steps], rows[["X", "Y"]].to_numpy())
            assert scenario.agent_visible[n].sum() == len(rows)
        assert scenario.num_lanes > 0
        np.testing.assert_allclose(
            scenario.agent_velocity,
            naive_velocity(scenario.agent_position, scenario.agent_visible, scenario.timestamps),
            rtol=1e-9,
            atol=1e-9,
        )


def test_real_irregular_timestamps_are_kept(sample_data: Path) -> None:
    irregular = 0
    for split, csv_path in _real_csvs(sample_data):
        _, timestamps, _ = raw_tracks(csv_path, H)
        if np.diff(timestamps).max() > 0.15:
            irregular += 1
            scenario = read_argoverse1_scenario(csv_path, sample_data / "argoverse1" / "map_derived", split=split)
            np.testing.assert_array_equal(np.diff(scenario.timestamps[: len(timestamps)]), np.diff(timestamps))
    if irregular == 0:  # a folder may hold only regular files: then there is nothing to check
        pytest.skip(f"no Argoverse 1 csv with time steps over 0.15 s under {sample_data / 'argoverse1'}")


def test_real_lane_crop_and_relations(sample_data: Path) -> None:
    map_dir = sample_data / "argoverse1" / "map_derived"
    for split, csv_path in _real_csvs(sample_data)[::4]:
        scenario = read_argoverse1_scenario(csv_path, map_dir, split=split)
        argoverse_map = load_argoverse_map(map_dir, scenario.city)
        frame, timestamps, _ = raw_tracks(csv_path, H)
        observed = frame[frame["TIMESTAMP"] <= timestamps[H - 1]][["X", "Y"]].to_numpy()
        low, high = observed.min(axis=0), observed.max(axis=0)
        centre, half = (low + high) / 2, (high - low).max() / 2 + 50.0
        boxes = argoverse_map.halluc_bboxes
        inside = (boxes[:, 0] <= centre[0] + half) & (boxes[:, 2] >= centre[0] - half)
        inside &= (boxes[:, 1] <= centre[1] + half) & (boxes[:, 3] >= centre[1] - half)
        assert scenario.lane_ids.tolist() == sorted(argoverse_map.lane_ids[inside].tolist())
        lane_ids = scenario.lane_ids.tolist()
        expected = {
            (lane_ids.index(s), j) for j, i in enumerate(lane_ids) for s in argoverse_map.successors(i) if s in lane_ids
        }
        assert {tuple(edge) for edge in scenario.lane_successor.T.tolist()} == expected
