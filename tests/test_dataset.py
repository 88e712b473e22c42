"""The scenario cache: atomic writes, resume, versioning, safe loading, skips, parallel == serial."""

from __future__ import annotations

import fcntl
import multiprocessing
import os
import pickle
import signal
import threading
import time
from pathlib import Path

import forked
import pandas as pd
import pytest
import torch
from fake_source import FakeSource, make_raw, reads

from datamodules import cache
from datamodules.benchmarks import make_source
from datamodules.cache import split_cache_dir
from datamodules.cache_build import CacheNotReadyError, build_cache
from datamodules.dataset import ScenarioDataset
from datamodules.errors import ScenarioReadError
from datamodules.graph import build_graph, graph_to_dict

TESTS = Path(__file__).resolve().parent


def _scenario_files(directory: Path) -> list[str]:
    return sorted(name for name in os.listdir(directory) if name.endswith(cache.SUFFIX))


def _assert_equal_dicts(left: object, right: object, where: str = "") -> None:
    if isinstance(left, dict):
        assert isinstance(right, dict) and left.keys() == right.keys(), where
        for key in left:
            _assert_equal_dicts(left[key], right[key], f"{where}/{key}")
    elif isinstance(left, torch.Tensor):
        assert isinstance(right, torch.Tensor) and left.dtype == right.dtype, where
        assert torch.equal(left, right), where
    else:
        assert left == right, where


def test_cache_holds_what_build_graph_gives(tmp_path: Path) -> None:
    source = FakeSource(tmp_path, count=4)
    dataset = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    assert len(dataset) == 4 and dataset.keys == source.keys()
    for index, key in enumerate(source.keys()):
        _assert_equal_dicts(graph_to_dict(dataset[index]), graph_to_dict(build_graph(make_raw(key))), key)
    directory = split_cache_dir(tmp_path / "cache", source)
    assert dataset.sizes == [(directory / cache.file_name(key)).stat().st_size for key in source.keys()]


def test_crash_mid_write_leaves_no_partial_file_and_resume_redoes_only_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    source = FakeSource(tmp_path, count=7, log_dir=tmp_path)
    real_save = torch.save
    calls = []

    def crashing_save(payload: object, handle: object) -> None:
        calls.append(1)
        if len(calls) == 4:  # half-write the fourth scenario, then "crash"
            handle.write(b"PK\x03\x04 half a zip")  # type: ignore[attr-defined]
            raise KeyboardInterrupt
        real_save(payload, handle)

    monkeypatch.setattr(cache.torch, "save", crashing_save)
    with pytest.raises(KeyboardInterrupt):
        build_cache(source, tmp_path / "cache", quiet=True)
    monkeypatch.setattr(cache.torch, "save", real_save)
    directory = split_cache_dir(tmp_path / "cache", source)
    assert _scenario_files(directory) == ["s000.pt", "s001.pt", "s002.pt"]
    assert not any(cache.is_temporary(name) for name in os.listdir(directory))
    assert not (directory / cache.MANIFEST_NAME).exists()
    for name in _scenario_files(directory):
        cache.load_scenario(directory / name)
    with pytest.raises(CacheNotReadyError, match="gamdtp preprocess"):
        ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)

    before = len(reads(tmp_path))
    report = build_cache(source, tmp_path / "cache", quiet=True)
    assert reads(tmp_path)[before:] == ["s003", "s004", "s005", "s006"]
    assert (report.total, report.reused, report.written) == (7, 3, 4)
    assert len(ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)) == 7


_KILLED_RUN = """
import sys
import threading
sys.path.insert(0, {tests!r})
from fake_source import FakeSource
from datamodules.cache_build import build_cache
build_cache(FakeSource({root!r}, count=16, delay=0.15, log_dir={root!r}), {cache!r}, num_workers=2, quiet=True)
"""


@pytest.mark.slow
def test_sigkill_halfway_then_resume(tmp_path: Path) -> None:
    """Issue 9: a preprocessing run killed with SIGKILL leaves only complete files and resumes."""
    cache_root = tmp_path / "cache"
    script = _KILLED_RUN.format(tests=str(TESTS), root=str(tmp_path), cache=str(cache_root))
    process = forked.Script(script, tmp_path / "killed_run.err")
    directory = split_cache_dir(cache_root, FakeSource(tmp_path))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if directory.is_dir() and len(_scenario_files(directory)) >= 4:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the run ended before it could be killed"
    os.killpg(process.pid, signal.SIGKILL)  # the run and its workers
    process.communicate(timeout=60)
    done = _scenario_files(directory)
    assert 4 <= len(done) < 16 and not (directory / cache.MANIFEST_NAME).exists()
    for name in done:
        cache.load_scenario(directory / name)  # complete files only

    resume_log = tmp_path / "resume"
    resume_log.mkdir()
    source = FakeSource(tmp_path, count=16, log_dir=resume_log)
    dataset = ScenarioDataset(None, source, None, cache_dir=cache_root, quiet=True)
    assert dataset.report is not None and dataset.report.reused == len(done)
    redone = reads(resume_log)
    assert sorted(redone) == sorted(set(source.keys()) - {name.removesuffix(".pt") for name in done})
    assert not any(cache.is_temporary(name) for name in os.listdir(directory))
    for index, key in enumerate(source.keys()):
        _assert_equal_dicts(graph_to_dict(dataset[index]), graph_to_dict(build_graph(make_raw(key))), key)


def test_options_change_invalidates_with_a_reason(tmp_path: Path) -> None:
    build_cache(FakeSource(tmp_path, count=3), tmp_path / "cache", quiet=True)
    changed = FakeSource(tmp_path, count=3, variant=1, log_dir=tmp_path)
    with pytest.raises(CacheNotReadyError, match="option variant 0 -> 1"):
        ScenarioDataset(None, changed, None, cache_dir=tmp_path / "cache", build=False)
    own_file = split_cache_dir(tmp_path / "cache", changed) / "notes.txt"
    own_file.write_text("a user's file")
    report = build_cache(changed, tmp_path / "cache", quiet=True)
    assert report.rebuilt_reason == "option variant 0 -> 1" and own_file.is_file()
    assert (report.reused, report.written) == (0, 3) and len(reads(tmp_path)) == 3
    assert build_cache(changed, tmp_path / "cache", quiet=True).reused == 3


def test_cache_version_bump_invalidates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    source = FakeSource(tmp_path, count=2)
    dataset = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    monkeypatch.setattr(cache, "CACHE_VERSION", cache.CACHE_VERSION + 1)
    with pytest.raises(cache.CacheFileError, match="cache version"):
        dataset[0]  # an old file read by a newer gamdtp is refused, not misread
    with pytest.raises(CacheNotReadyError, match=f"cache_version {cache.CACHE_VERSION - 1} -> {cache.CACHE_VERSION}"):
        ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)
    rebuilt = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    assert (
        rebuilt.report is not None
        and rebuilt.report.written == 2
        and "cache_version" in str(rebuilt.report.rebuilt_reason)
    )
    assert rebuilt[1].scenario_id == "s001"


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.mkdir, (str(self.marker),))


def test_crafted_pickle_is_refused_naming_the_file(tmp_path: Path) -> None:
    source = FakeSource(tmp_path, count=3)
    dataset = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    victim = Path(dataset.processed_dir) / "s001.pt"
    marker = tmp_path / "code-was-run"
    victim.write_bytes(pickle.dumps({"format": cache.FILE_FORMAT, "data": _Payload(marker)}, protocol=2))
    with pytest.raises(cache.CacheFileError, match="refused to load") as caught:
        dataset[1]
    assert str(victim) in str(caught.value) and not marker.exists()
    torch.save({"format": cache.FILE_FORMAT, "data": _Payload(marker)}, victim)  # the zip flavour
    with pytest.raises(cache.CacheFileError, match="refused to load"):
        dataset[1]
    assert not marker.exists()
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(cache.CacheFileError, match="corrupt"):
        dataset[1]
    torch.save({"something": torch.zeros(2)}, victim)
    with pytest.raises(cache.CacheFileError, match="not a gamdtp scenario file"):
        dataset[1]
    dataset[0]  # the others still load


def test_in_process_conversion_keeps_the_thread_count(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    build_cache(FakeSource(tmp_path, count=2), tmp_path / "cache", quiet=True)
    assert torch.get_num_threads() == threads


def test_resume_with_nothing_left_to_convert(tmp_path: Path) -> None:
    source = FakeSource(tmp_path, count=3)
    build_cache(source, tmp_path / "cache", quiet=True)
    (split_cache_dir(tmp_path / "cache", source) / cache.MANIFEST_NAME).unlink()  # killed just before the end
    report = build_cache(source, tmp_path / "cache", num_workers=2, quiet=True)
    assert (report.reused, report.written) == (3, 0)
    assert len(ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)) == 3


def test_a_worker_importing_an_unguarded_script_is_told_why(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    with pytest.raises(RuntimeError, match="if __name__ == '__main__'"):
        build_cache(FakeSource(tmp_path, count=1), tmp_path / "cache", quiet=True)


@pytest.mark.slow
def test_parallel_equals_serial(tmp_path: Path) -> None:
    serial = ScenarioDataset(None, FakeSource(tmp_path, count=8), None, cache_dir=tmp_path / "a", quiet=True)
    parallel = ScenarioDataset(
        None, FakeSource(tmp_path, count=8), None, cache_dir=tmp_path / "b", num_workers=2, quiet=True
    )
    assert parallel.keys == serial.keys and len(parallel) == 8
    for index in range(8):
        _assert_equal_dicts(graph_to_dict(parallel[index]), graph_to_dict(serial[index]), serial.keys[index])


@pytest.mark.parametrize("num_workers", [0, 2])
def test_skips_are_counted_reported_and_recorded(tmp_path: Path, num_workers: int) -> None:
    source = FakeSource(tmp_path, count=9, skip=("s002", "s007"), bad=("s004",))
    with pytest.raises(ScenarioReadError, match="s004: missing column 'x'") as caught:
        build_cache(source, tmp_path / "cache", num_workers=num_workers, quiet=True)
    assert any("on_error='skip'" in note for note in caught.value.__notes__)
    dataset = ScenarioDataset(
        None, source, None, cache_dir=tmp_path / "cache", on_error="skip", num_workers=num_workers, quiet=True
    )
    assert dataset.keys == [key for key in source.keys() if key not in {"s002", "s004", "s007"}]
    report = dataset.report
    assert report is not None and report.total == 9 and len(report.skipped) == 3
    assert report.skip_reasons() == {"no agent to predict": 2, "missing column 'x'": 1}
    assert "skipped 2 x no agent to predict" in report.summary()
    again = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)
    assert sorted((skip.key, skip.reason) for skip in again.skipped) == [
        ("s002", "no agent to predict"), ("s004", "missing column 'x'"), ("s007", "no agent to predict"),
    ]  # fmt: skip
    assert again.skipped[0].path == str(source.path(again.skipped[0].key))


class _BuggySource(FakeSource):
    def read(self, key: str):  # type: ignore[no-untyped-def]
        if key == "s001":
            raise TypeError("a bug in a reader")
        return super().read(key)


@pytest.mark.slow
def test_a_bug_is_never_skipped(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"(?s)scenario 's001'.*unexpected error.*TypeError: a bug in a reader"):
        build_cache(_BuggySource(tmp_path, count=3), tmp_path / "cache", on_error="skip", num_workers=2, quiet=True)


def test_two_runs_never_build_one_folder_at_once(tmp_path: Path) -> None:
    source = FakeSource(tmp_path, count=3)
    directory = split_cache_dir(tmp_path / "cache", source)
    directory.parent.mkdir(parents=True)
    finished = threading.Event()
    with open(directory.parent / f".{directory.name}.lock", "a+b") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)  # another run holds the folder
        worker = threading.Thread(target=lambda: (build_cache(source, tmp_path / "cache", quiet=True), finished.set()))
        worker.start()
        time.sleep(0.5)
        assert not finished.is_set() and not directory.exists()
    worker.join(30)
    assert finished.is_set() and len(_scenario_files(directory)) == 3


def test_length_comes_from_the_manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    source = FakeSource(tmp_path, count=5)
    ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)

    def no_scan(self: FakeSource) -> list[str]:
        raise AssertionError("the raw split was listed again")

    monkeypatch.setattr(FakeSource, "keys", no_scan)
    dataset = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache")
    assert len(dataset) == 5 and dataset.report is None and dataset[4].scenario_id == "s004"


def test_missing_split_folder_says_what_to_fix(tmp_path: Path) -> None:
    with pytest.raises(
        FileNotFoundError, match=r"av2 split 'train'.*does not exist.*check the dataset root and the split name"
    ):
        ScenarioDataset(tmp_path, "av2", "train", quiet=True)
    with pytest.raises(ValueError, match="unknown dataset 'waymo'"):
        ScenarioDataset(tmp_path, "waymo", "train")


# --- real samples --------------------------------------------------------------------------------


def _expected_keys(root: Path, dataset: str, split: str) -> list[str]:
    """The scenarios of a sample split, from the raw files (independently of the sources)."""
    folder = root / dataset / split
    if dataset == "av2":
        return sorted(p.name for p in folder.iterdir() if (p / f"scenario_{p.name}.parquet").is_file())
    if dataset == "argoverse1":
        return sorted(p.stem for p in (folder / "data").glob("*.csv"))
    return sorted(
        f"{csv.stem}-{int(case)}" for csv in folder.glob("*.csv") for case in pd.read_csv(csv)["case_id"].unique()
    )


SAMPLE_SPLITS = [
    ("av2", "train"), ("av2", "val"), ("av2", "test"),
    ("argoverse1", "train"), ("argoverse1", "val"), ("argoverse1", "test_obs"),
    ("interaction", "train"), ("interaction", "test_multi-agent"),
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.sample_data
@pytest.mark.parametrize(("dataset", "split"), SAMPLE_SPLITS)
def test_every_sample_scenario_converts(sample_data: Path, tmp_path: Path, dataset: str, split: str) -> None:
    expected = _expected_keys(sample_data, dataset, split)
    assert expected, f"no raw scenarios found in {sample_data / dataset / split}"
    cached = ScenarioDataset(sample_data / dataset, dataset, split, cache_dir=tmp_path, quiet=True)
    assert cached.report is not None and cached.report.skipped == []
    assert sorted(cached.keys) == expected and len(cached) == len(expected)
    for index in range(len(cached)):
        data = cached[index]
        assert data.dataset == dataset and data.split == split
        if dataset == "interaction":
            assert cached.keys[index].endswith(f"-{data.case_id}")
        else:
            assert data.scenario_id == cached.keys[index]


@pytest.mark.slow
@pytest.mark.sample_data
def test_sample_parallel_equals_serial(sample_data: Path, tmp_path: Path) -> None:
    root = sample_data / "argoverse1"
    serial = ScenarioDataset(root, "argoverse1", "train", cache_dir=tmp_path / "a", quiet=True)
    parallel = ScenarioDataset(root, "argoverse1", "train", cache_dir=tmp_path / "b", num_workers=2, quiet=True)
    assert parallel.keys == serial.keys and len(serial) == len(_expected_keys(sample_data, "argoverse1", "train"))
    for index in range(len(serial)):
        _assert_equal_dicts(graph_to_dict(parallel[index]), graph_to_dict(serial[index]), serial.keys[index])


@pytest.mark.slow
@pytest.mark.sample_data
def test_sample_recording_windows(sample_data: Path, tmp_path: Path) -> None:
    """Windows of the raw recording: their number follows from its frame range and the stride."""
    folder = sample_data / "interaction" / "recorded_trackfiles"
    frames = pd.concat(pd.read_csv(path, usecols=["frame_id"]) for path in folder.glob("*/*_tracks_*.csv"))["frame_id"]
    stride = 50
    expected = len(range(int(frames.min()), int(frames.max()) - 40 + 2, stride))
    cached = ScenarioDataset(
        sample_data / "interaction", "interaction", "recorded_trackfiles", cache_dir=tmp_path, num_workers=2,
        quiet=True, window_stride=stride,
    )  # fmt: skip
    assert cached.report is not None and len(cached) + len(cached.report.skipped) == expected
    starts = [int(key.rpartition("-f")[2]) for key in cached.keys]
    assert starts == sorted(starts) and all((start - int(frames.min())) % stride == 0 for start in starts)
    train = make_source(
        "interaction", sample_data / "interaction", "recorded_trackfiles", window_stride=stride, windows="train"
    )
    val = make_source(
        "interaction", sample_data / "interaction", "recorded_trackfiles", window_stride=stride, windows="val"
    )
    train_starts = [int(key.rpartition("-f")[2]) for key in train.keys()]
    val_starts = [int(key.rpartition("-f")[2]) for key in val.keys()]
    assert train_starts and val_starts and max(train_starts) + 40 - 1 < min(val_starts)
    assert train.cache_name != val.cache_name
