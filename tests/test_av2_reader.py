"""The Argoverse 2 reader, checked against the raw files (real samples and synthetic ones)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synthetic_av2 import write_av2_scenario

from datamodules._optional import MissingExtraError
from datamodules.errors import ScenarioReadError
from datamodules.graph import AGENT, LANE, build_graph
from datamodules.readers.av2 import read_av2_scenario
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, LANE_TYPES, POLYLINE_SIDES, RawScenario

pytest.importorskip("av2")

H, F = 50, 60
_CATEGORY_OF_CODE = {0: "track_fragment", 1: "unscored", 2: "scored", 3: "focal"}


def _files(folder: Path) -> tuple[Path, Path]:
    return next(folder.glob("scenario_*.parquet")), next(folder.glob("log_map_archive_*.json"))


def _check_against_raw_files(folder: Path, raw: RawScenario, split: str) -> None:
    """Every count, id, position and relation of ``raw`` re-derived from the files with pandas/json."""
    parquet, archive = _files(folder)
    table = pd.read_parquet(parquet)
    if split == "test":
        table = table[table["timestep"] < H]
    track_ids = sorted(table["track_id"].unique())
    assert raw.agent_track_ids == track_ids
    assert raw.scenario_id == table["scenario_id"].iloc[0] and raw.city == table["city"].iloc[0]
    assert raw.num_steps == H + F and raw.agent_position.shape == (len(track_ids), H + F, 2)
    assert int(raw.agent_visible.sum()) == len(table)
    assert raw.agent_track_ids[raw.focal_index] == table["focal_track_id"].iloc[0]
    assert raw.av_index == (track_ids.index("AV") if "AV" in track_ids else -1)
    assert raw.agent_ids.tolist() == [-1 if t == "AV" else int(t) for t in track_ids]
    first = table.groupby("track_id").first()
    assert [AGENT_TYPES[i] for i in raw.agent_type] == first.loc[track_ids, "object_type"].tolist()
    categories = [_CATEGORY_OF_CODE[c] for c in first.loc[track_ids, "object_category"]]
    assert [AGENT_CATEGORIES[i] for i in raw.agent_category] == categories
    assert raw.agent_scored.tolist() == [c in ("scored", "focal") for c in categories]
    for _, row in table.iloc[:: max(len(table) // 7, 1)].iterrows():
        agent, step = track_ids.index(row["track_id"]), int(row["timestep"])
        assert raw.agent_visible[agent, step]
        np.testing.assert_array_equal(raw.agent_position[agent, step], [row["position_x"], row["position_y"]])
        assert raw.agent_heading[agent, step] == row["heading"]
        np.testing.assert_array_equal(raw.agent_velocity[agent, step], [row["velocity_x"], row["velocity_y"]])
    if split == "test":
        assert not raw.agent_visible[:, H:].any()
    start, end, count = (table[c].iloc[0] for c in ("start_timestamp", "end_timestamp", "num_timestamps"))
    np.testing.assert_allclose(raw.timestamps[:count], np.linspace(start, end, count) * 1e-9, rtol=0, atol=1e-6)

    segments = json.loads(archive.read_text())["lane_segments"]
    lane_ids = sorted(int(key) for key in segments)
    assert raw.lane_ids.tolist() == lane_ids
    expected_edges: dict[str, set[tuple[int, int]]] = {
        "left": set(),
        "right": set(),
        "predecessor": set(),
        "successor": set(),
    }
    for lane_id in lane_ids:
        segment = segments[str(lane_id)]
        for relation, others in (
            ("left", [segment["left_neighbor_id"]]),
            ("right", [segment["right_neighbor_id"]]),
            ("predecessor", segment["predecessors"]),
            ("successor", segment["successors"]),
        ):
            expected_edges[relation] |= {(other, lane_id) for other in others if other in lane_ids}
    for relation, expected in expected_edges.items():
        edges = getattr(raw, f"lane_{relation}")
        actual = [(lane_ids[s], lane_ids[t]) for s, t in edges.T]
        assert len(actual) == len(expected) and set(actual) == expected, relation
    for row, lane_id in enumerate(lane_ids):
        segment = segments[str(lane_id)]
        left = np.array([[p["x"], p["y"]] for p in segment["left_lane_boundary"]])
        right = np.array([[p["x"], p["y"]] for p in segment["right_lane_boundary"]])
        pieces = np.flatnonzero(raw.polyline_lane == row)
        assert [POLYLINE_SIDES[raw.polyline_side[p]] for p in pieces] == ["left", "center", "right"]
        polyline = [raw.polyline_points[raw.polyline_offsets[p] : raw.polyline_offsets[p + 1]] for p in pieces]
        np.testing.assert_array_equal(polyline[0], left)
        np.testing.assert_array_equal(polyline[2], right)
        centerline = raw.lane_centerline_points[raw.lane_centerline_offsets[row] : raw.lane_centerline_offsets[row + 1]]
        np.testing.assert_array_equal(polyline[1], centerline)
        assert len(centerline) == 10
        np.testing.assert_allclose(centerline[0], (left[0] + right[0]) / 2, atol=1e-6)
        np.testing.assert_allclose(centerline[-1], (left[-1] + right[-1]) / 2, atol=1e-6)
        assert LANE_TYPES[raw.lane_type[row]] == segment["lane_type"].lower()
        assert raw.lane_is_intersection[row] == int(segment["is_intersection"])
    assert (raw.lane_turn_direction == -1).all() and (raw.lane_traffic_control == -1).all()

    data = build_graph(raw)
    observed_tracks = table[table["timestep"] < H]["track_id"].nunique()
    assert data[AGENT].num_nodes == observed_tracks
    assert data[LANE].num_nodes == len(lane_ids)
    assert (
        data[AGENT].focal_mask.sum() == 1
        and data[AGENT].track_id[int(data[AGENT].focal_mask.nonzero())] == raw.agent_track_ids[raw.focal_index]
    )


def _check_against_av2_api(folder: Path, raw: RawScenario) -> None:
    """The vectorised track reading and the centerlines agree with av2's own loader and map API."""
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    parquet, archive = _files(folder)
    scenario = load_argoverse_scenario_parquet(parquet)
    assert raw.agent_track_ids == [track.track_id for track in scenario.tracks]
    assert (raw.scenario_id, raw.city) == (scenario.scenario_id, scenario.city_name)
    assert raw.agent_track_ids[raw.focal_index] == scenario.focal_track_id
    count = min(len(scenario.timestamps_ns), raw.num_steps)
    np.testing.assert_array_equal(raw.timestamps[:count], np.asarray(scenario.timestamps_ns[:count]) * 1e-9)
    for row, track in enumerate(scenario.tracks):
        assert AGENT_TYPES[raw.agent_type[row]] == track.object_type.value
        assert raw.agent_category[row] == AGENT_CATEGORIES.index(_CATEGORY_OF_CODE[track.category.value])
        states = [state for state in track.object_states if raw.split != "test" or state.timestep < H]
        assert raw.agent_visible[row].sum() == len(states)
        steps = [state.timestep for state in states]
        np.testing.assert_array_equal(raw.agent_position[row, steps], [state.position for state in states])
        np.testing.assert_array_equal(raw.agent_heading[row, steps], [state.heading for state in states])
        np.testing.assert_array_equal(raw.agent_velocity[row, steps], [state.velocity for state in states])
    static_map = ArgoverseStaticMap.from_json(archive)
    for row, lane_id in enumerate(raw.lane_ids):
        centerline = raw.lane_centerline_points[raw.lane_centerline_offsets[row] : raw.lane_centerline_offsets[row + 1]]
        np.testing.assert_array_equal(centerline, static_map.get_lane_segment_centerline(int(lane_id))[:, :2])


def _sample_folders(sample_data: Path) -> list[tuple[str, Path]]:
    folders = [
        (split, folder)
        for split in ("train", "val", "test")
        for folder in sorted((sample_data / "av2" / split).glob("*"))
        if folder.is_dir()
    ]
    assert {split for split, _ in folders} == {"train", "val", "test"}, "the samples should hold all three splits"
    return folders


def test_every_real_sample_matches_its_raw_files(sample_data: Path) -> None:
    for split, folder in _sample_folders(sample_data):
        raw = read_av2_scenario(folder, split=split)
        _check_against_raw_files(folder, raw, split)
        _check_against_av2_api(folder, raw)


@pytest.mark.parametrize("split", ["train", "test"])
def test_synthetic_scenario_matches_its_raw_files(tmp_path: Path, split: str) -> None:
    folder = write_av2_scenario(tmp_path, seed=3, split=split, num_lanes_across=3, num_segments_along=2)
    raw = read_av2_scenario(folder, split=split)
    _check_against_raw_files(folder, raw, split)
    _check_against_av2_api(folder, raw)
    assert raw.num_lanes == 6 and len(raw.lane_successor.T) == 3  # the last segments lead outside the map
    if split == "train":
        assert not raw.agent_visible[raw.agent_track_ids.index("10259"), :H].any()  # the future-only track


def test_parquet_path_reads_like_the_folder(tmp_path: Path) -> None:
    folder = write_av2_scenario(tmp_path, seed=4)
    by_folder = read_av2_scenario(folder, split="val")
    by_file = read_av2_scenario(_files(folder)[0], split="val")
    np.testing.assert_array_equal(by_folder.agent_position, by_file.agent_position)
    assert by_folder.source_files == by_file.source_files


def test_test_split_hides_the_future_of_a_full_file(tmp_path: Path) -> None:
    folder = write_av2_scenario(tmp_path, seed=5, split="train")
    raw = read_av2_scenario(folder, split="test")
    assert raw.agent_visible[:, :H].any() and not raw.agent_visible[:, H:].any()
    assert np.isnan(raw.agent_position[:, H:]).all()


def _rewrite(folder: Path, change) -> Path:
    parquet = _files(folder)[0]
    table = change(pd.read_parquet(parquet))
    table.to_parquet(parquet, index=False)
    return parquet


def _edit_archive(folder: Path, change) -> Path:
    archive = _files(folder)[1]
    content = json.loads(archive.read_text())
    change(content)
    archive.write_text(json.dumps(content))
    return archive


def _raises(target: Path, folder: Path, pattern: str) -> ScenarioReadError:
    with pytest.raises(ScenarioReadError, match=pattern) as caught:
        read_av2_scenario(folder, split="train")
    assert caught.value.path == str(target) and str(target) in str(caught.value)
    assert isinstance(caught.value, ValueError)
    return caught.value


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return write_av2_scenario(tmp_path, seed=7, num_other_agents=3)


def test_missing_parquet(folder: Path) -> None:
    _files(folder)[0].unlink()
    _raises(folder, folder, "exactly one scenario_")


def test_missing_parquet_path(tmp_path: Path) -> None:
    path = tmp_path / "scenario_x.parquet"
    with pytest.raises(ScenarioReadError, match="does not exist") as caught:
        read_av2_scenario(path, split="val")
    assert caught.value.path == str(path)


def test_missing_map_archive(folder: Path) -> None:
    archive = _files(folder)[1]
    archive.unlink()
    _raises(archive, folder, "map archive")


def test_corrupt_parquet(folder: Path) -> None:
    parquet = _files(folder)[0]
    parquet.write_bytes(parquet.read_bytes()[:200])
    _raises(parquet, folder, "not a readable parquet file")


def test_corrupt_map_archive(folder: Path) -> None:
    archive = _files(folder)[1]
    archive.write_text(archive.read_text()[:-40])
    _raises(archive, folder, "not valid JSON")


def test_map_archive_without_lane_segments_key(folder: Path) -> None:
    archive = _edit_archive(folder, lambda content: content.pop("lane_segments"))
    _raises(archive, folder, "missing key 'lane_segments'")


def test_map_archive_with_a_broken_lane_segment(folder: Path) -> None:
    archive = _edit_archive(
        folder, lambda content: next(iter(content["lane_segments"].values())).update(lane_type="TRAIN")
    )
    _raises(archive, folder, "cannot parse the map archive")


def test_missing_column(folder: Path) -> None:
    parquet = _rewrite(folder, lambda table: table.drop(columns=["heading"]))
    _raises(parquet, folder, r"missing column\(s\) heading")


def test_no_rows(folder: Path) -> None:
    parquet = _rewrite(folder, lambda table: table.iloc[:0])
    _raises(parquet, folder, "no rows")


def test_nan_coordinate(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[5, "position_y"] = np.nan
        return table

    parquet = _rewrite(folder, change)
    table = pd.read_parquet(parquet)
    _raises(
        parquet,
        folder,
        f"track '{table.loc[5, 'track_id']}' has a non-finite position_y at timestep {table.loc[5, 'timestep']}",
    )


def test_duplicate_track_timestep(folder: Path) -> None:
    parquet = _rewrite(folder, lambda table: pd.concat([table, table.iloc[[3]]], ignore_index=True))
    table = pd.read_parquet(parquet)
    _raises(
        parquet,
        folder,
        f"track '{table.loc[3, 'track_id']}' has duplicate rows for timestep {table.loc[3, 'timestep']}",
    )


def test_timestep_outside_the_scenario(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[0, "timestep"] = 110
        return table

    _raises(_rewrite(folder, change), folder, "timestep 110 outside the scenario's 110 steps")


def test_missing_timestep_value(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table["timestep"] = table["timestep"].astype("Int64")
        table.loc[4, "timestep"] = pd.NA
        return table

    _raises(_rewrite(folder, change), folder, "column timestep has missing values")


def test_object_type_changing_within_a_track(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[(table["track_id"] == "10074") & (table["timestep"] == 30), "object_type"] = "bus"
        return table

    _raises(_rewrite(folder, change), folder, "track '10074' has several values in column object_type")


def test_two_cities_in_one_scenario(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[7, "city"] = "miami"
        return table

    _raises(_rewrite(folder, change), folder, "column city should hold one value per scenario, found 2")


def test_unknown_category(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[table["track_id"] == "10111", "object_category"] = 7
        return table

    _raises(_rewrite(folder, change), folder, "track '10111' has the unknown object category 7")


def test_unknown_object_type(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[table["track_id"] == table["track_id"].iloc[0], "object_type"] = "spaceship"
        return table

    _raises(_rewrite(folder, change), folder, "has the unknown object type 'spaceship'")


def test_non_numeric_track_id(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[table["track_id"] == "10074", "track_id"] = "car-7"
        return table

    _raises(_rewrite(folder, change), folder, "track id 'car-7' is neither numeric nor 'AV'")


def test_focal_track_not_observed_now(folder: Path) -> None:
    def change(table: pd.DataFrame) -> pd.DataFrame:
        return table[~((table["track_id"] == table["focal_track_id"]) & (table["timestep"] == H - 1))]

    _raises(_rewrite(folder, change), folder, "focal track '10037' is not observed at the current step 49")


def test_map_without_lanes_is_allowed(folder: Path) -> None:
    _edit_archive(folder, lambda content: content.update(lane_segments={}))
    raw = read_av2_scenario(folder, split="train")
    assert raw.num_lanes == 0 and len(raw.polyline_offsets) == 1
    data = build_graph(raw)
    assert data[LANE].num_nodes == 0 and data["lane_piece"].num_nodes == 0


def test_track_with_one_observed_step_is_read_as_is(folder: Path) -> None:
    parquet = _rewrite(folder, lambda table: table[(table["track_id"] != "10074") | (table["timestep"] == 20)])
    row = pd.read_parquet(parquet).query("track_id == '10074'").iloc[0]
    raw = read_av2_scenario(folder, split="train")
    agent = raw.agent_track_ids.index("10074")
    assert raw.agent_visible[agent].tolist() == [step == 20 for step in range(H + F)]
    np.testing.assert_array_equal(raw.agent_position[agent, 20], [row["position_x"], row["position_y"]])
    assert raw.agent_heading[agent, 20] == row["heading"]
    assert build_graph(raw)[AGENT].visible_mask.sum(dim=1).min() == 1


def test_missing_av2_extra_names_the_extra(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "av2.datasets.motion_forecasting.data_schema", None)
    with pytest.raises(MissingExtraError, match=r"gamdtp\[av2\]"):
        read_av2_scenario(folder, split="train")
