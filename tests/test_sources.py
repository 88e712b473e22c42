"""Scenario sources on small files in each raw format: keys, groups, options and map invalidation."""

from __future__ import annotations

from pathlib import Path

import pytest
from synthetic_argoverse1 import demo_lanes, regular_timestamps, sequence_rows, write_derived_map, write_sequence_csv
from synthetic_av2 import write_av2_scenario
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm, write_recording

from datamodules.benchmarks import BENCHMARKS, make_source
from datamodules.cache_build import CacheNotReadyError, build_cache
from datamodules.dataset import ScenarioDataset
from datamodules.errors import ScenarioReadError
from datamodules.sources import check_key


def test_av2_keys_are_the_scenario_folders(tmp_path: Path) -> None:
    folders = [write_av2_scenario(tmp_path / "val", split="val", seed=seed, num_other_agents=1) for seed in (4, 2)]
    (tmp_path / "val" / ".hidden").mkdir()
    source = make_source("av2", tmp_path, "val")
    assert source.keys() == sorted(folder.name for folder in folders)
    raw = source.read(source.keys()[0])
    assert raw.scenario_id == source.keys()[0] and raw.split == "val"
    assert (raw.num_historical_steps, raw.num_future_steps) == (50, 60)


def test_argoverse1_keys_sort_numerically_and_map_changes_invalidate(tmp_path: Path) -> None:
    for name in ("10", "2", "1"):
        write_sequence_csv(tmp_path / "train" / "data" / f"{name}.csv", sequence_rows(50), regular_timestamps(50))
    map_path = write_derived_map(tmp_path / "map_derived", "PIT", demo_lanes())
    source = make_source("argoverse1", tmp_path, "train")
    assert source.keys() == ["1", "2", "10"] and source.path("2") == tmp_path / "train" / "data" / "2.csv"
    dataset = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    assert [dataset[i].scenario_id for i in range(3)] == ["1", "2", "10"]
    assert dataset[0]["agent"].position.shape[1] == 50

    write_derived_map(tmp_path / "map_derived", "PIT", demo_lanes()[:-1])  # the map changed
    assert map_path.is_file()
    with pytest.raises(CacheNotReadyError, match="option map_files"):
        ScenarioDataset(
            None, make_source("argoverse1", tmp_path, "train"), None, cache_dir=tmp_path / "cache", build=False
        )


def test_interaction_case_files_one_group_per_file(tmp_path: Path) -> None:
    write_lanelet2_osm(tmp_path / "maps" / "LOC.osm")
    car = SyntheticTrack("1", "car", 1, 40, (1.0, 1.7), (5.0, 0.0))
    write_case_csv(tmp_path / "val" / "LOC_val.csv", {3: [car], 1: [car]})
    write_case_csv(tmp_path / "val" / "LOC2_val.csv", {7: [car]})
    (tmp_path / "maps" / "LOC2.osm").write_bytes((tmp_path / "maps" / "LOC.osm").read_bytes())
    source = make_source("interaction", tmp_path, "val")
    assert source.keys() == ["LOC2_val-7", "LOC_val-1", "LOC_val-3"]
    assert source.group("LOC_val-1") == source.group("LOC_val-3") != source.group("LOC2_val-7")
    scenarios = dict(source.read_many(["LOC_val-3", "LOC_val-1"]))
    assert [scenarios[key].case_id for key in ("LOC_val-1", "LOC_val-3")] == [1, 3]
    assert source.read("LOC2_val-7").city == "LOC2"
    with pytest.raises(ValueError, match="recordings only"):
        make_source("interaction", tmp_path, "val", windows="train").keys()


@pytest.mark.parametrize(("train_stride", "val_stride"), [(1, 10), (13, 7), (10, 10)])
def test_interaction_recording_split_ignores_the_strides(tmp_path: Path, train_stride: int, val_stride: int) -> None:
    """Training windows cut with a smaller stride than the validation ones still never share a
    frame with them: the cut depends on the recording's frame span only."""
    last_frame = 403
    write_recording(
        tmp_path / "train" / "LOC",
        [SyntheticTrack("1", "car", 1, last_frame, (0.0, 0.0), (5.0, 0.0))],
        [SyntheticTrack("P1", "pedestrian/bicycle", 5, 60, (3.0, 3.0), (1.0, 0.0))],
    )

    def starts(windows: str, stride: int) -> list[int]:
        keys = make_source("interaction", tmp_path, "train", windows=windows, window_stride=stride).keys()
        return [int(key.rpartition("-f")[2]) for key in keys]

    train, val = starts("train", train_stride), starts("val", val_stride)
    boundary = 1 + round(0.8 * last_frame)  # frames 1..403 cut at 0.8 of their span
    assert train == list(range(1, boundary - 40 - 39, train_stride))
    assert val == [start for start in range(1, last_frame - 38, val_stride) if start >= boundary]
    assert train and val and max(train) + 39 + 40 < min(val)


def test_interaction_windows_cut_differently_have_their_own_cache_folders(tmp_path: Path) -> None:
    """Two sources of one recording with different strides (or parts) build side by side in one cache
    directory: neither rebuilds (deletes) the other's files."""
    write_lanelet2_osm(tmp_path / "maps" / "LOC.osm")
    write_recording(tmp_path / "rec" / "LOC", [SyntheticTrack("1", "car", 1, 400, (0.0, 0.0), (5.0, 0.0))], [])
    sources = [
        make_source("interaction", tmp_path, "rec", windows=windows, window_stride=stride)
        for windows, stride in (("train", 2), ("train", 10), ("val", 10), ("all", 10))
    ]
    names = [source.cache_name for source in sources]
    assert names == ["interaction_rec_train_stride2", "interaction_rec_train_stride10", "interaction_rec_val_stride10",
                     "interaction_rec_stride10"]  # fmt: skip
    other_split = make_source("interaction", tmp_path, "rec", windows="train", window_stride=2, val_fraction=0.5)
    assert other_split.cache_name == "interaction_rec_train_val0.5_gap40_stride2"
    less = make_source("interaction", tmp_path, "rec", windows="train", window_stride=2, train_fraction=0.5)
    assert less.cache_name == "interaction_rec_train_last0.5_stride2"
    assert 0 < len(less.keys()) < len(sources[0].keys())
    assert make_source("interaction", tmp_path, "rec", windows="val", train_fraction=0.5).cache_name == names[2]
    for source in sources:
        assert build_cache(source, tmp_path / "cache", quiet=True).written == len(source.keys()) > 0
    for source in sources:  # everything still there: nothing rebuilt
        report = build_cache(source, tmp_path / "cache", quiet=True)
        assert report.written == 0 and report.reused == len(source.keys()) and report.rebuilt_reason is None


def test_interaction_missing_map_is_a_named_error_for_each_case(tmp_path: Path) -> None:
    car = SyntheticTrack("1", "car", 1, 40, (1.0, 1.7), (5.0, 0.0))
    write_case_csv(tmp_path / "train" / "NOMAP_train.csv", {1: [car], 2: [car]})
    source = make_source("interaction", tmp_path, "train")
    results = dict(source.read_many(source.keys()))
    assert all(isinstance(error, ScenarioReadError) and "NOMAP.osm" in str(error) for error in results.values())
    report = build_cache(source, tmp_path / "cache", on_error="skip", quiet=True)
    assert len(report.skipped) == 2 and "NOMAP.osm" in report.skipped[0].path


def test_every_dataset_has_a_source_and_keys_must_be_file_names() -> None:
    assert sorted(BENCHMARKS) == ["argoverse1", "av2", "interaction"]
    assert check_key("DR_USA_f10") == "DR_USA_f10"
    for bad in ("../x", "a/b", ".hidden", ""):
        with pytest.raises(ValueError, match="not a safe file name"):
            check_key(bad)
