"""One cache folder, several processes: builds never overlap, a rebuild never pulls files from under a reader.

Every test runs real processes beside this one (forked copies of it, :class:`forked.Script`) on small generated
data.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import forked
import pytest
from fake_source import FakeSource, reads
from synthetic_av2 import write_av2_scenario

from datamodules import cache, cache_locks
from datamodules.benchmarks import make_source
from datamodules.cache import read_manifest, split_cache_dir
from datamodules.cache_build import build_cache

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="the cache locks are POSIX flock locks")


_BUILDER = """
import time
from pathlib import Path
from fake_source import FakeSource
from datamodules.cache_build import ensure_cache

source = FakeSource({root!r}, count={count}, delay={delay}, log_dir={log!r}, variant={variant})
print("ready", flush=True)
while not Path({go!r}).exists():
    time.sleep(0.01)
manifest, report = ensure_cache(source, {cache!r}, quiet=True)
print("written", 0 if report is None else report.written, len(manifest["keys"]), flush=True)
"""

_READER = """
import time
from pathlib import Path
from datamodules.dataset import ScenarioDataset
print("started", flush=True)
while not Path({begin!r}).exists():
    time.sleep(0.01)
{make_dataset}
keys = list(dataset.keys)
print("ready", len(dataset), flush=True)
stop, done = Path({stop!r}), 0
while not stop.exists() or done < 2 * len(keys):
    for index in range(len(dataset)):
        assert dataset[index].scenario_id == keys[index]
        done += 1
    time.sleep(0.2)
print("read", done, flush=True)
"""


def _start(script: str, folder: Path) -> forked.Script:
    """``script`` in a new process; its stderr in a file of its own under ``<folder>/helpers`` (created here,
    before the process starts, so the next helper's file gets the next number)."""
    (folder / "helpers").mkdir(exist_ok=True)
    err = folder / "helpers" / f"{len(list((folder / 'helpers').iterdir()))}.err"
    err.touch(exist_ok=False)
    return forked.Script(script, err)


def _wait_ready(process: forked.Script, word: str = "ready") -> str:
    line = process.stdout.readline() if process.stdout is not None else ""
    if not line.startswith(word):
        _, err = process.communicate(timeout=60)
        pytest.fail(f"the helper process did not start: {line!r}\n{err}")
    return line


def _finish(process: forked.Script) -> tuple[int, str, str]:
    out, err = process.communicate(timeout=180)
    return process.returncode, out, err


@pytest.mark.slow
def test_two_preprocessing_runs_at_once_build_one_cache(tmp_path: Path) -> None:
    """Released at the same moment, the second run waits for the first and converts nothing again."""
    count, go, log = 12, tmp_path / "go", tmp_path / "log"
    log.mkdir()
    script = _BUILDER.format(
        root=str(tmp_path), count=count, delay=0.2, log=str(log), variant=0, go=str(go), cache=str(tmp_path / "cache")
    )
    runs = [_start(script, tmp_path) for _ in range(2)]
    for run in runs:
        _wait_ready(run)
    go.touch()
    results = [_finish(run) for run in runs]
    for code, _, err in results:
        assert code == 0, err
    written = [int(out.split()[1]) for _, out, _ in results]
    assert sorted(written) == [0, count] and all(int(out.split()[2]) == count for _, out, _ in results)
    assert sorted(reads(log)) == sorted(FakeSource(tmp_path, count=count).keys())  # each scenario read once
    assert any("waiting for another preprocessing run" in err for _, _, err in results), "the runs did not overlap"
    source = FakeSource(tmp_path, count=count)
    directory = split_cache_dir(tmp_path / "cache", source)
    manifest = json.loads((directory / cache.MANIFEST_NAME).read_text())
    assert manifest["keys"] == source.keys()
    for key in manifest["keys"]:
        cache.load_scenario(directory / cache.file_name(key), manifest["fingerprint"])
    assert not [name for name in os.listdir(directory) if cache.is_temporary(name)]


def _fingerprint(directory: Path) -> str | None:
    """The header's fingerprint; ``None`` while a rebuild replaces the header."""
    try:
        return json.loads((directory / cache.HEADER_NAME).read_text())["fingerprint"]
    except FileNotFoundError:
        return None


def _snapshot(directory: Path) -> dict[str, tuple[int, int]]:
    return {entry.name: (entry.stat().st_size, entry.stat().st_mtime_ns) for entry in os.scandir(directory)}


@pytest.mark.slow
def test_no_rebuild_under_a_running_reader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--force`` and a new cache version are refused while a training run (another process) reads the folder;
    it reads on. The preprocessing runs are ``gamdtp preprocess`` in this process: the lock is the reader's."""
    from gamdtp.cli import main

    root, cache_dir, stop = tmp_path / "av2", tmp_path / "cache", tmp_path / "stop"
    write_av2_scenario(root / "train", seed=0, num_other_agents=1)
    source = make_source("av2", root, "train")
    build_cache(source, cache_dir, quiet=True)
    directory = split_cache_dir(cache_dir, source)
    before = _snapshot(directory)
    make_dataset = f"dataset = ScenarioDataset({str(root)!r}, 'av2', 'train', cache_dir={str(cache_dir)!r}, quiet=True)"
    reader = _start(_READER.format(make_dataset=make_dataset, stop=str(stop), begin=str(root)), tmp_path)
    _wait_ready(reader, "started")
    assert _wait_ready(reader).split() == ["ready", "1"]

    args = ["preprocess", "--dataset", "av2", "--root", str(root), "--split", "train", "--cache-dir", str(cache_dir)]
    args += ["--quiet", "--num-workers", "0"]
    capsys.readouterr()

    def preprocess(*extra: str) -> tuple[int, str, str]:
        code = main([*args, *extra])
        out, err = capsys.readouterr()
        return code, out, err

    # the reader holds its lock until told to stop: the refusals need not wait the full grace for it to let go
    monkeypatch.setattr(cache_locks, "REBUILD_GRACE_S", 0.3)
    forced = preprocess("--force")
    version = cache.CACHE_VERSION
    monkeypatch.setattr(cache, "CACHE_VERSION", version + 1)
    upgraded = preprocess()
    for (code, _, err), why in ((forced, "a rebuild was requested"), (upgraded, f"cache_version {version} ->")):
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1, err
        assert str(directory) in lines[0] and why in lines[0] and "another process is reading this cache" in lines[0]
    assert _snapshot(directory) == before  # not one file touched

    stop.touch()
    code, out, err = _finish(reader)
    assert code == 0 and out.split()[0] == "read" and int(out.split()[1]) >= 2, err
    code, out, err = preprocess()  # with the reader gone, it goes ahead
    assert code == 0 and "rebuilt: cache_version" in out, err


def test_adding_scenarios_never_withdraws_the_manifest(tmp_path: Path) -> None:
    """A build that deletes nothing (the folder is current; it adds the missing scenarios, or none) keeps the
    manifest until it writes the new one. A process reading the folder meanwhile, e.g. a run that has just built
    the cache while this one waited for it, finds a complete cache (once it found none and failed with "the cache
    was built but is not readable")."""
    cache_dir = tmp_path / "cache"
    old = FakeSource(tmp_path, count=4)
    build_cache(old, cache_dir, quiet=True)
    seen = []

    class Watched(FakeSource):
        def read(self, key: str) -> object:
            seen.append(read_manifest(old, cache_dir)[0])  # another process reading the folder now
            return super().read(key)

    report = build_cache(Watched(tmp_path, count=6), cache_dir, quiet=True)
    assert (report.written, report.reused, len(seen)) == (2, 4, 2)
    assert all(manifest is not None and manifest["keys"] == old.keys() for manifest in seen)
    assert read_manifest(old, cache_dir)[0]["keys"] == FakeSource(tmp_path, count=6).keys()
    assert build_cache(Watched(tmp_path, count=6), cache_dir, quiet=True).written == 0 and len(seen) == 2


@pytest.mark.slow
def test_a_reader_arriving_during_a_rebuild_waits_for_the_new_build(tmp_path: Path) -> None:
    """A run that starts while another process rebuilds the folder reads the finished new build only."""
    count, go, log = 6, tmp_path / "go", tmp_path / "log"
    log.mkdir()
    build_cache(FakeSource(tmp_path, count=count), tmp_path / "cache", quiet=True)  # the old build (variant 0)
    directory = split_cache_dir(tmp_path / "cache", FakeSource(tmp_path))
    old = _fingerprint(directory)
    begin = tmp_path / "begin"
    make_dataset = (
        "from fake_source import FakeSource\n"
        f"dataset = ScenarioDataset(None, FakeSource({str(tmp_path)!r}, count={count}, variant=1, log_dir={str(log)!r}), "
        f"None, cache_dir={str(tmp_path / 'cache')!r}, quiet=True)"
    )
    reader = _start(_READER.format(make_dataset=make_dataset, stop=str(go), begin=str(begin)), tmp_path)
    rebuild = _start(
        _BUILDER.format(
            root=str(tmp_path),
            count=count,
            delay=0.5,
            log=str(log),
            variant=1,
            go=str(go),
            cache=str(tmp_path / "cache"),
        ),
        tmp_path,
    )
    _wait_ready(rebuild)
    _wait_ready(reader, "started")
    go.touch()
    deadline = time.monotonic() + 60
    while _fingerprint(directory) in (old, None):
        assert time.monotonic() < deadline and rebuild.poll() is None, "the rebuild did not start"
        time.sleep(0.02)
    assert not (directory / cache.MANIFEST_NAME).exists()  # mid-rebuild
    begin.touch()
    assert _wait_ready(reader).split() == ["ready", str(count)]
    code, out, err = _finish(rebuild)
    assert code == 0 and out.split()[1:] == [str(count), str(count)], err
    code, out, err = _finish(reader)
    assert code == 0 and out.split()[0] == "read", err
    assert len(reads(log)) == count  # the reader converted nothing itself
    assert "waiting for another preprocessing run" in err  # it came in while the rebuild ran
