"""Steady under load, on short runs: memory stays flat through training, a predict pass and a stream.

The parts of ``benchmarks/bench_steady_memory.py`` (which runs the long variants: 2000 steps, 3000 scenes,
36 000 frames) run here in a forked child process each, on small generated scenes, and their samples after the
warm-up are checked against bounds: the resident set size (RSS) and the bytes ``malloc`` holds in use (glibc's
``mallinfo2``, the sharper measure: it moves with what the process keeps, not with pages the allocator keeps or
returns). Measured on a busy 2-core machine (in brackets the bound):

* ``gamdtp fit``, 24 steps in four epochs with a validation and checkpoints each: heap +0.01 MiB (0.5) and RSS
  +0.9 MiB (8) after the first validation;
* ``gamdtp predict``, 30 scenes: heap -0.2 MiB per 1000 scenes (4, i.e. 4 KiB kept per scene). Before ``predict``
  defaulted ``return_predictions`` to false, Lightning kept every batch's predictions: +18.4 MiB per 1000 of these
  scenes (26 per 1000 of the benchmark's);
* :class:`~gamdtp.streaming.StreamingPredictor`, 200 frames of a scene that repeats every 100 frames: the caches
  it carries have the same size at frames 100 and 199 (317 KiB), heap +0.002 MiB (0.25); then it goes on for 100
  frames by turns with a second predictor that starts on the same scene, and the median CPU time of its frames
  240-299 is 23.0 ms against 23.0 ms for the same frames 40-99 of the second (measured with the machine otherwise idle;
  bound: 1.5x; each pair measured back to back, so that the rest of the machine's load is the same for both).
"""

from __future__ import annotations

import gc
import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from clean_fork import CleanForks
from synthetic_av2 import write_av2_scenario

from benchmarks.bench_steady_memory import fit_part, heap_mib, predict_part, stream_part, summary

TIMEOUT_S = 300.0
MIB = 2**20


def _tiny_scenes(root: Path, split: str, count: int, seed: int = 0) -> None:
    """``count`` small Argoverse 2 scenario folders (four agents, one lane) in ``root/split``."""
    for i in range(count):
        write_av2_scenario(
            root / split,
            scenario_id=f"{split}{i:05d}",
            split=split,
            seed=seed + i,
            num_other_agents=2,
            num_lanes_across=1,
            num_segments_along=1,
        )


def _measured(function: Callable[..., Any], args: tuple, out: str) -> None:
    """In the child: ``function(*args)``'s JSON result written to ``out``."""
    gc.collect()  # the server's garbage, freed now: not by a collection halfway through the measured run
    Path(out).write_text(json.dumps(function(*args)))


def _forked(clean_forks: CleanForks, tmp_path: Path, function: Callable[..., Any], *args: Any) -> Any:
    """``function(*args)`` in a child process of its own memory, forked from the state before any test ran
    (:mod:`clean_fork`): its JSON result."""
    out = tmp_path / "result.json"
    code, error = clean_forks.run(_measured, (function, args, str(out)), TIMEOUT_S)
    assert code == 0, f"the child failed ({code}):\n{error or 'no traceback (killed)'}"
    return json.loads(out.read_text())


def _heap_available() -> None:
    if heap_mib() != heap_mib():  # NaN: no mallinfo2 (not glibc)
        pytest.skip("the heap in use needs glibc's mallinfo2")


@pytest.mark.slow
def test_training_memory_stays_flat(clean_forks: CleanForks, tmp_path: Path) -> None:
    _heap_available()
    result = _forked(clean_forks, tmp_path, fit_part, 24, tmp_path / "work", _tiny_scenes, 6)
    steps = [row[0] for row in result["samples"]]
    assert steps == list(range(3, 25, 3)), steps
    heap, rss = summary(result["samples"], 0.3, column=2), summary(result["samples"], 0.3)  # after the 1st validation
    assert abs(heap["growth_mib"]) < 0.5 and heap["spread_mib"] < 0.5, heap
    assert rss["growth_mib"] < 8.0, rss


@pytest.mark.slow
def test_predict_pass_keeps_nothing_per_scene(clean_forks: CleanForks, tmp_path: Path) -> None:
    _heap_available()
    result = _forked(clean_forks, tmp_path, predict_part, 30, tmp_path / "work", _tiny_scenes, (), 1)
    assert result["samples"][-1][0] == 30
    heap, rss = summary(result["samples"], 0.25, column=2), summary(result["samples"], 0.25)
    assert heap["slope_mib_per_1000"] < 4.0, heap  # MiB per 1000 scenes: KiB per scene
    assert rss["growth_mib"] < 8.0, rss


@pytest.mark.slow
def test_stream_keeps_bounded_caches_and_a_flat_frame_time(clean_forks: CleanForks, tmp_path: Path) -> None:
    _heap_available()
    from benchmarks.common import batches, uniform_scene

    scene = batches([uniform_scene(num_agents=5, num_lanes=4, num_steps=20, side=60.0)], 1)[0]
    result = _forked(clean_forks, tmp_path, stream_part, 200, scene, 10.0, 100)  # the scene repeats every 100 frames
    cached = {t: size for t, size in result["cached_bytes"]}
    # slot 3 is hidden in frames 0-19: from frame 30 on, the windows (10 frames) hold the same rows
    assert cached[100] == cached[199], cached
    heap = summary(result["samples"], 0.5, column=2)
    assert abs(heap["growth_mib"]) < 0.25, heap
    late, early = zip(*result["twin_cpu_ms"][40:])  # frames 240-299 of the stream, 40-99 of a new one: one scene
    assert statistics.median(late) < 1.5 * statistics.median(early), (late, early)  # each pair measured back to back
