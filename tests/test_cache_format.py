"""A graph cache of another format (cache version or graph layout, older or newer) is rebuilt, or refused with one
line, never misread: by the dataset (through its build's fingerprint) and by ``load_scenario`` alone."""

from __future__ import annotations

from pathlib import Path

import pytest
from fake_source import FakeSource

from datamodules import cache, graph
from datamodules.cache import split_cache_dir
from datamodules.cache_build import CacheNotReadyError, build_cache
from datamodules.dataset import ScenarioDataset


def _one_line(error: pytest.ExceptionInfo[BaseException]) -> str:
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("change", [1, -1], ids=["written by an older gamdtp", "written by a newer gamdtp"])
def test_a_cache_of_another_graph_layout_is_rebuilt_or_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: int
) -> None:
    source = FakeSource(tmp_path, count=2)
    built = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    written, reading = graph.LAYOUT_VERSION, graph.LAYOUT_VERSION + change
    monkeypatch.setattr(graph, "LAYOUT_VERSION", reading)
    path = split_cache_dir(tmp_path / "cache", source) / cache.file_name("s000")
    with pytest.raises(cache.CacheFileError) as refused:
        cache.load_scenario(path)  # the file alone, without its build's fingerprint
    assert _one_line(refused) == f"{path}: graph layout {written}, this gamdtp reads {reading}; rebuild the cache"
    with pytest.raises(cache.CacheFileError, match="graph layout"):
        built[0]  # a dataset opened before (a reader of the old build)
    with pytest.raises(CacheNotReadyError) as stale:
        ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)
    assert f"graph_layout {written} -> {reading}" in _one_line(stale)
    rebuilt = ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    assert rebuilt.report is not None and rebuilt.report.written == 2
    assert f"graph_layout {written} -> {reading}" in str(rebuilt.report.rebuilt_reason)
    assert rebuilt[0].scenario_id == "s000"


def test_a_cache_file_of_a_newer_cache_version_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    source = FakeSource(tmp_path, count=1)
    monkeypatch.setattr(cache, "CACHE_VERSION", cache.CACHE_VERSION + 1)  # written by a newer gamdtp
    build_cache(source, tmp_path / "cache", quiet=True)
    monkeypatch.undo()
    path = split_cache_dir(tmp_path / "cache", source) / cache.file_name("s000")
    with pytest.raises(cache.CacheFileError) as refused:
        cache.load_scenario(path)
    newer, reads = cache.CACHE_VERSION + 1, cache.CACHE_VERSION
    assert _one_line(refused) == f"{path}: cache version {newer}, this gamdtp reads {reads}; rebuild the cache"
    with pytest.raises(CacheNotReadyError) as stale:
        ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", build=False)
    assert f"cache_version {newer} -> {reads}" in _one_line(stale)
