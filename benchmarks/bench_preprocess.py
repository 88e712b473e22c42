"""Preprocessing speed per worker and cache size per scenario, on the real samples, in one process.

For every sample split the script times the three stages of the conversion of one scenario in
this process (one worker): reading the raw files (the dataset's reader, through its source),
building the graph (:func:`datamodules.graph.build_graph`) and writing the cache file
(``graph_to_dict`` + atomic ``torch.save``). A first pass warms the per-process caches (imports,
city / lanelet maps), as a worker does on its first scenarios; then the minimum over ``--repeats``
passes is reported. It also times loading a cached scenario (``torch.load(weights_only=True)`` +
``graph_from_dict``), the baseline the cache is for: the ratio says how much faster training reads
a scenario from the cache than from the raw files. Finally ``build_cache`` runs on each split
with ``--workers`` processes (wall time including the start of the workers, so with a handful of
samples it shows the fixed cost rather than the throughput).

The Argoverse 2 target (200k train scenarios in under an hour on 16 cores) needs
200000 / 3600 / 16 = 3.5 scenarios/s per worker.

Usage::

    GAMDTP_SAMPLE_DATA=../shared/data python benchmarks/bench_preprocess.py
    python benchmarks/bench_preprocess.py --data ../shared/data --repeats 5 --workers 2
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from datamodules import cache
from datamodules.benchmarks import make_source
from datamodules.cache_build import build_cache
from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.graph import build_graph, graph_from_dict, graph_to_dict
from datamodules.sources import ScenarioSource

AV2_TARGET_PER_WORKER = 200_000 / 3600 / 16

SPLITS: list[tuple[str, str, dict[str, Any]]] = [
    ("av2", "train", {}),
    ("av2", "val", {}),
    ("av2", "test", {}),
    ("argoverse1", "train", {}),
    ("argoverse1", "val", {}),
    ("argoverse1", "test_obs", {}),
    ("interaction", "train", {}),
    ("interaction", "test_multi-agent", {}),
    ("interaction", "recorded_trackfiles", {"window_stride": 10}),
]


@dataclass
class Timing:
    """Per-scenario milliseconds of each stage (best pass) and the cache file sizes."""

    scenarios: int
    read_ms: float
    build_ms: float
    write_ms: float
    load_ms: float
    sizes: list[int]

    @property
    def total_ms(self) -> float:
        return self.read_ms + self.build_ms + self.write_ms

    @property
    def per_worker(self) -> float:
        return 1e3 / self.total_ms


def _one_pass(
    source: ScenarioSource, groups: list[list[str]], folder: Path
) -> tuple[float, float, float, float, list[int]]:
    """Seconds spent reading, building, writing and loading every scenario once, and the sizes."""
    read = build = write = load = 0.0
    sizes = []
    for keys in groups:
        start = time.perf_counter()
        results = list(source.read_many(keys))
        read += time.perf_counter() - start
        for key, raw in results:
            if isinstance(raw, (ScenarioReadError, ScenarioSkipped)):
                continue
            start = time.perf_counter()
            data = build_graph(raw)
            build += time.perf_counter() - start
            path = folder / cache.file_name(key)
            start = time.perf_counter()
            sizes.append(cache.save_scenario(path, key, "bench", graph_to_dict(data)))
            write += time.perf_counter() - start
            start = time.perf_counter()
            graph_from_dict(cache.load_scenario(path))
            load += time.perf_counter() - start
    return read, build, write, load, sizes


def time_split(source: ScenarioSource, repeats: int) -> Timing:
    keys = source.keys()
    groups: dict[str, list[str]] = {}
    for key in keys:
        groups.setdefault(source.group(key), []).append(key)
    passes = []
    for _ in range(repeats + 1):  # pass 0 warms up: imports and map caches
        with tempfile.TemporaryDirectory() as folder:  # a fresh folder each pass, as in a real run
            passes.append(_one_pass(source, list(groups.values()), Path(folder)))
    passes = passes[1:]
    best = min(passes, key=lambda p: p[0] + p[1] + p[2])
    count = max(len(best[4]), 1)
    return Timing(len(best[4]), *(1e3 * seconds / count for seconds in best[:4]), sizes=best[4])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=os.environ.get("GAMDTP_SAMPLE_DATA"), help="the samples folder")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="processes for the build_cache run")
    args = parser.parse_args()
    if not args.data:
        parser.error("give --data or set GAMDTP_SAMPLE_DATA")
    torch.set_num_threads(1)  # as in a preprocessing worker
    data = Path(args.data)
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}; "
          f"per-scenario ms are the best of {args.repeats} warm passes in one process")  # fmt: skip
    header = (
        f"{'dataset':<11} {'split':<20} {'n':>4} {'read':>7} {'graph':>7} {'write':>7} {'load':>6} "
        f"{'scen/s/worker':>13} {'KiB/scen':>9} {'raw/load':>8} {f'{args.workers}-proc wall s':>15}"
    )
    print(header)
    print("-" * len(header))
    for dataset, split, options in SPLITS:
        source = make_source(dataset, data / dataset, split, **options)
        timing = time_split(source, args.repeats)
        with tempfile.TemporaryDirectory() as cache_dir:
            start = time.perf_counter()
            build_cache(source, cache_dir, num_workers=args.workers, quiet=True)
            wall = time.perf_counter() - start
        print(
            f"{dataset:<11} {split:<20} {timing.scenarios:>4} {timing.read_ms:>7.1f} {timing.build_ms:>7.1f} "
            f"{timing.write_ms:>7.1f} {timing.load_ms:>6.1f} {timing.per_worker:>13.1f} "
            f"{statistics.mean(timing.sizes) / 1024:>9.1f} {(timing.read_ms + timing.build_ms) / timing.load_ms:>8.1f} "
            f"{wall:>15.2f}"
        )
    print(f"(AV2 target: {AV2_TARGET_PER_WORKER:.1f} scenarios/s per worker = 200k train scenarios in 1 h on 16 cores)")


if __name__ == "__main__":
    main()
