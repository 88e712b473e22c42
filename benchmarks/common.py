"""Shared helpers of the model benchmarks: scenes, peak-memory measurement, min-of-rounds timing.

Peak memory on CPU: the kernel's resident-set high-water mark. Before each measured call the mark is
reset (``echo 5 > /proc/self/clear_refs``, Linux) and the resident size read (``VmRSS``); after the
call the peak is ``VmHWM - VmRSS_before``, i.e. the most memory the call held at once above what was
resident before (tensors, autograd buffers and allocator overhead). So that freed memory really
leaves the process between calls (and is counted again by the next call), glibc's dynamic mmap
threshold is pinned at 64 KiB (``mallopt``: every larger block is its own mapping, unmapped when
freed) and ``malloc_trim(0)`` runs before each measurement; the pinning starts with the first
memory measurement, so benchmarks time everything first.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import re
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.scenario import RawScenario
from datamodules.transforms import TargetBuilder

_STATUS = Path("/proc/self/status")
_M_MMAP_THRESHOLD = -3


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """glibc with the mmap threshold pinned, on the first memory measurement (not before: a pinned
    threshold makes every large allocation a fresh mapping, which slows allocation-heavy code down,
    so all timings of a benchmark run before its memory measurements)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None:
            libc.mallopt(_M_MMAP_THRESHOLD, 64 * 1024)
        return libc
    except (OSError, AttributeError):
        return None


_CLEAR_REFS = Path("/proc/self/clear_refs")


def _status_kib(key: str) -> int:
    match = re.search(rf"^{key}:\s+(\d+)", _STATUS.read_text(), flags=re.MULTILINE)
    if match is None:
        raise RuntimeError(f"{_STATUS} has no {key} line")
    return int(match.group(1))


def peak_memory_available() -> bool:
    try:
        _CLEAR_REFS.write_text("5")
        _status_kib("VmHWM")
    except OSError:
        return False
    return True


def peak_memory_mib(fn: Callable[[], object]) -> float:
    """Peak resident memory (MiB) that ``fn()`` adds above the current resident size (NaN where the
    kernel does not expose the high-water mark)."""
    gc.collect()
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
    if not peak_memory_available():
        fn()
        return float("nan")
    before = _status_kib("VmRSS")
    fn()
    return (_status_kib("VmHWM") - before) / 1024.0


def min_time_ms(fn: Callable[[], object], repeats: int, clock: Callable[[], float] = time.perf_counter) -> float:
    """The least time (ms) of ``repeats`` calls of ``fn``, read on ``clock`` (wall clock by default)."""
    best = float("inf")
    for _ in range(repeats):
        start = clock()
        fn()
        best = min(best, 1e3 * (clock() - start))
    return best


def sample_scenarios(root: Path, dataset: str, limit: int) -> list[RawScenario]:
    """Up to ``limit`` real scenarios of ``dataset`` ("av1", "av2", "interaction") under ``root``."""
    if dataset == "av1":
        from datamodules.readers.argoverse1 import read_argoverse1_scenario

        files = sorted((root / "argoverse1" / "train" / "data").glob("*.csv"))
        files += sorted((root / "argoverse1" / "val" / "data").glob("*.csv"))
        return [read_argoverse1_scenario(path, split="train") for path in files[:limit]]
    if dataset == "av2":
        from datamodules.readers.av2 import read_av2_scenario

        folders = sorted((root / "av2" / "train").iterdir()) + sorted((root / "av2" / "val").iterdir())
        return [read_av2_scenario(path, split="train") for path in folders[:limit]]
    if dataset == "interaction":
        from datamodules.readers.interaction import read_interaction_cases

        scenes: list[RawScenario] = []
        for path in sorted((root / "interaction" / "train").glob("*_train.csv")):
            scenes += read_interaction_cases(path)
            if len(scenes) >= limit:
                break
        return scenes[:limit]
    raise ValueError(f"unknown dataset {dataset!r} (av1, av2, interaction)")


def synthetic_scenarios(count: int, seed: int = 0) -> list[RawScenario]:
    """``count`` generated Argoverse 2 scenes (written in the raw format and read back)."""
    from datamodules.readers.av2 import read_av2_scenario
    from datamodules.synthetic import write_synthetic_av2_scenario

    with tempfile.TemporaryDirectory() as tmp:
        return [read_av2_scenario(write_synthetic_av2_scenario(tmp, seed + i), split="train") for i in range(count)]


def scenarios(dataset: str, count: int) -> tuple[list[RawScenario], str]:
    """Real samples when ``GAMDTP_SAMPLE_DATA`` is set, generated AV2 scenes otherwise."""
    root = os.environ.get("GAMDTP_SAMPLE_DATA")
    if root:
        return sample_scenarios(Path(root), dataset, count), f"real {dataset} samples from {root}"
    return synthetic_scenarios(count), "generated Argoverse 2 scenes (datamodules.synthetic)"


def batches(raws: list[RawScenario], batch_size: int) -> list[Batch]:
    graphs = [TargetBuilder(2)(build_graph(raw)) for raw in raws]  # predictions need 2 visible steps (HPNet)
    return [Batch.from_data_list(graphs[i : i + batch_size]) for i in range(0, len(graphs), batch_size)]


def set_threads(threads: int) -> None:
    torch.set_num_threads(threads)


def uniform_scene(
    num_agents: int, num_lanes: int, num_steps: int, side: float, num_future_steps: int = 10, seed: int = 0
) -> RawScenario:
    """A square scene of side ``side`` metres with agents driving straight from uniform random
    starts (all visible at every step) and straight 20 m lanes (each the successor of the next),
    for scaling measurements at a chosen density."""
    import numpy as np

    rng = np.random.default_rng(seed)
    steps = num_steps + num_future_steps
    yaw = rng.uniform(-np.pi, np.pi, num_agents)  # [N]
    velocity = np.stack([np.cos(yaw), np.sin(yaw)], -1) * rng.uniform(1, 10, (num_agents, 1))  # [N, 2]
    start = rng.uniform(0, side, (num_agents, 2))  # [N, 2]
    position = start[:, None] + velocity[:, None] * 0.1 * np.arange(steps)[None, :, None]  # [N, T, 2]
    lane_yaw = rng.uniform(-np.pi, np.pi, num_lanes)
    unit = np.stack([np.cos(lane_yaw), np.sin(lane_yaw)], -1)  # [M, 2]
    center = rng.uniform(0, side, (num_lanes, 1, 2)) + np.linspace(0, 20, 5)[None, :, None] * unit[:, None]  # [M, 5, 2]
    normal = np.stack([-unit[:, 1], unit[:, 0]], -1)[:, None]  # [M, 1, 2]
    ring = np.arange(num_lanes)
    successor = np.stack([ring, (ring + 1) % num_lanes])  # [2, M]
    empty = np.zeros((2, 0), dtype=np.int64)
    return RawScenario(
        dataset="av2",
        split="train",
        scenario_id=f"uniform-{num_agents}-{num_lanes}-{num_steps}",
        city="synthetic",
        num_historical_steps=num_steps,
        num_future_steps=num_future_steps,
        timestamps=np.arange(steps) * 0.1,
        agent_track_ids=[str(i) for i in range(num_agents)],
        agent_ids=np.arange(num_agents, dtype=np.int64),
        agent_position=position,
        agent_heading=np.repeat(yaw[:, None], steps, 1),
        agent_velocity=np.repeat(velocity[:, None], steps, 1),
        agent_visible=np.ones((num_agents, steps), dtype=bool),
        agent_type=np.zeros(num_agents, dtype=np.int64),
        agent_category=np.full(num_agents, 2),
        agent_length=np.full(num_agents, 4.5),
        agent_width=np.full(num_agents, 2.0),
        focal_index=0,
        av_index=-1,
        agent_scored=np.ones(num_agents, dtype=bool),
        lane_ids=np.arange(num_lanes, dtype=np.int64),
        lane_centerline_offsets=np.arange(num_lanes + 1, dtype=np.int64) * 5,
        lane_centerline_points=center.reshape(-1, 2),
        lane_type=np.zeros(num_lanes, dtype=np.int64),
        lane_is_intersection=np.zeros(num_lanes, dtype=np.int64),
        lane_turn_direction=np.zeros(num_lanes, dtype=np.int64),
        lane_traffic_control=np.zeros(num_lanes, dtype=np.int64),
        polyline_offsets=np.arange(2 * num_lanes + 1, dtype=np.int64) * 5,
        polyline_points=np.concatenate([center + 1.8 * normal, center - 1.8 * normal], 1).reshape(-1, 2),
        polyline_lane=np.repeat(ring, 2),
        polyline_side=np.tile([0, 2], num_lanes),
        lane_left=empty,
        lane_right=empty,
        lane_predecessor=successor[::-1].copy(),
        lane_successor=successor,
    )
