"""A generated scenario source for the cache tests (no raw files needed).

:class:`FakeSource` yields small random but deterministic :class:`RawScenario` records, one per key
``s000, s001, ...``, three keys per group. Keys listed in ``skip`` raise ``ScenarioSkipped``, keys
in ``bad`` raise ``ScenarioReadError``. Every read appends the key to ``<log_dir>/reads-<pid>.txt``
(so tests can count reads across worker processes), and ``delay`` seconds are slept per read.
"""

from __future__ import annotations

import os
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.scenario import RawScenario
from datamodules.sources import ScenarioSource


def make_raw(key: str, split: str = "train", num_historical_steps: int = 5, num_future_steps: int = 6) -> RawScenario:
    """A small valid scenario whose content is a function of ``key``."""
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    n, t, m = int(rng.integers(2, 6)), num_historical_steps + num_future_steps, int(rng.integers(1, 4))
    visible = rng.random((n, t)) < 0.8
    visible[:, num_historical_steps - 1] = True
    position = np.cumsum(rng.normal(size=(n, t, 2)), axis=1) + 1000.0
    position[~visible] = np.nan
    heading = np.where(visible, rng.uniform(-np.pi, np.pi, (n, t)), np.nan)
    velocity = np.where(visible[..., None], rng.normal(size=(n, t, 2)), np.nan)
    points_per_lane = rng.integers(2, 5, m)
    offsets = np.concatenate([[0], np.cumsum(points_per_lane)]).astype(np.int64)
    centerline = rng.normal(size=(int(offsets[-1]), 2)) * 10 + 1000.0
    successor = np.array([[i + 1 for i in range(m - 1)], list(range(m - 1))], dtype=np.int64).reshape(2, -1)
    empty = np.zeros((2, 0), dtype=np.int64)
    return RawScenario(
        dataset="fake",
        split=split,
        scenario_id=key,
        city="nowhere",
        num_historical_steps=num_historical_steps,
        num_future_steps=num_future_steps,
        timestamps=np.arange(t) * 0.1,
        agent_track_ids=[f"{key}-{i}" for i in range(n)],
        agent_ids=np.arange(n, dtype=np.int64),
        agent_position=position,
        agent_heading=heading,
        agent_velocity=velocity,
        agent_visible=visible,
        agent_type=rng.integers(0, 5, n).astype(np.int64),
        agent_category=np.full(n, 2, dtype=np.int64),
        agent_length=np.full(n, 4.5),
        agent_width=np.full(n, np.nan),
        focal_index=0,
        av_index=n - 1,
        agent_scored=np.ones(n, dtype=bool),
        lane_ids=np.arange(m, dtype=np.int64) + 100,
        lane_centerline_offsets=offsets,
        lane_centerline_points=centerline,
        lane_type=np.zeros(m, dtype=np.int64),
        lane_is_intersection=np.full(m, -1, dtype=np.int64),
        lane_turn_direction=np.full(m, -1, dtype=np.int64),
        lane_traffic_control=np.full(m, -1, dtype=np.int64),
        polyline_offsets=offsets.copy(),
        polyline_points=centerline.copy(),
        polyline_lane=np.arange(m, dtype=np.int64),
        polyline_side=np.ones(m, dtype=np.int64),
        lane_left=empty,
        lane_right=empty,
        lane_predecessor=successor[::-1].copy(),
        lane_successor=successor,
        source_files=(f"fake/{key}",),
    )


class FakeSource(ScenarioSource):
    dataset = "fake"
    default_num_historical_steps = 5
    default_num_future_steps = 6

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        count: int = 7,
        skip: tuple[str, ...] = (),
        bad: tuple[str, ...] = (),
        delay: float = 0.0,
        log_dir: str | Path | None = None,
        variant: int = 0,
        **steps: Any,
    ) -> None:
        super().__init__(root, split, **steps)
        self.count, self.skip, self.bad, self.delay, self.variant = count, tuple(skip), tuple(bad), delay, variant
        self.log_dir = None if log_dir is None else Path(log_dir)

    def layout_hint(self) -> str:
        return "nothing (generated)"

    def keys(self) -> list[str]:
        return [f"s{i:03d}" for i in range(self.count)]

    def path(self, key: str) -> Path:
        return self.root / self.split / key

    def group(self, key: str) -> str:
        return str(int(key[1:]) // 3)

    def read(self, key: str) -> RawScenario:
        if self.log_dir is not None:
            with open(self.log_dir / f"reads-{os.getpid()}.txt", "a") as handle:
                handle.write(key + "\n")
        if self.delay:
            time.sleep(self.delay)
        if key in self.skip:
            raise ScenarioSkipped(self.path(key), "no agent to predict")
        if key in self.bad:
            raise ScenarioReadError(self.path(key), "missing column 'x'")
        return make_raw(key, self.split, self.num_historical_steps, self.num_future_steps)

    def options(self) -> dict[str, Any]:
        return {**super().options(), "variant": self.variant}


def reads(log_dir: Path) -> list[str]:
    """Every key read so far, over all processes."""
    return [line for file in sorted(log_dir.glob("reads-*.txt")) for line in file.read_text().split()]
