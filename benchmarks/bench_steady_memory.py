"""Steady under load: resident memory over a long training run, a long predict pass and a one-hour stream.

Three parts, each in a fresh Python process (``--part``) so that nothing else shares its memory; each samples
its resident set size (RSS: ``psutil``, else ``/proc/self/statm``) as it goes and prints one JSON line:

* ``fit``: ``gamdtp fit`` (a tiny GAMDTP of ``configs/cpu_tiny.yaml`` on generated Argoverse 2 scenes, 20 steps
  an epoch, a validation, the configs' checkpoints and the CSV logger every epoch) for ``--steps`` optimizer steps,
  sampled every 10 steps;
* ``predict``: ``gamdtp predict`` of the same model over ``--scenes`` generated test scenes (batches of 2, the
  Argoverse 2 submission written as it goes), sampled every 5 batches; the merge of the submission file at the end is
  reported apart (it reads every scene's predictions, by design);
* ``stream``: :class:`gamdtp.streaming.StreamingPredictor` (a network of ``configs/cpu_tiny.yaml``'s sizes) over
  ``--frames`` frames at 10 Hz of a generated scene whose agents drive on circles through its map, the scene
  repeating every minute (one slot in eight hidden for 2 s every 50 s), RSS and the bytes of the predictor's
  caches every 100 frames, and every frame's latency.

Each part also samples the bytes ``malloc`` holds in use (glibc's ``mallinfo2``: torch's CPU tensors, Python's
objects), which moves with what the process keeps, not with pages the allocator holds on to or gives back.

For each the summary is the RSS at the end of the warm-up (the first ``--warmup`` share of the run), the growth
from there to the end, the spread (max - min) after the warm-up, and the least-squares slope after the warm-up
(MiB per 1000 steps, scenes or frames); ``stream`` adds the median and 99th-percentile latency of the first and
the last tenth of the frames. The scenes are clones (new scenario ids) of a few scenes of
:mod:`datamodules.synthetic`, so that thousands cost seconds to write.

Usage::

    nice -n 10 python benchmarks/bench_steady_memory.py                 # 2000 steps, 3000 scenes, 36 000 frames
    nice -n 10 python benchmarks/bench_steady_memory.py --parallel      # the same, the three parts at once
    python benchmarks/bench_steady_memory.py --steps 300 --scenes 400 --frames 3000
    python benchmarks/bench_steady_memory.py --part stream --count 36000    # one part, its JSON line only
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import functools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import Callback, LightningModule, Trainer

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STEPS_PER_EPOCH = 20  # 40 training scenes, batches of 2
POOL = 8  # distinct generated scenes, cloned
TRAFFIC = 0.3  # of datamodules.synthetic: about 5-8 agents a scene
MALLINFO2_FIELDS = (
    "arena",
    "ordblks",
    "smblks",
    "hblks",
    "hblkhd",
    "usmblks",
    "fsmblks",
    "uordblks",
    "fordblks",
    "keepcost",
)
STREAM_NET = {
    "hidden_dim": 16,
    "num_heads": 2,
    "num_modes": 6,
    "num_rep": 1,
    "history_window": 10,
    "prediction_window": 10,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8},
}
"""The streaming part's network (the sizes of ``configs/cpu_tiny.yaml``)."""
HISTORY, FUTURE = 10, 60  # steps of the fit and predict parts (AV2 submissions need 60 future steps)


def rss_mib() -> float:
    """This process's resident set size in MiB."""
    try:
        import psutil
    except ImportError:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    return psutil.Process().memory_info().rss / 2**20


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in MALLINFO2_FIELDS]


@functools.cache
def _mallinfo2() -> Any:
    """glibc's ``mallinfo2`` (2.33+), or ``None``."""
    try:
        function = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    function.restype = _MallInfo2
    return function


def heap_mib() -> float:
    """Bytes that ``malloc`` holds for the process (in use, not freed; torch's CPU tensors included) in MiB, NaN
    without glibc's ``mallinfo2``: unlike the RSS, not moved by pages the allocator keeps or returns."""
    function = _mallinfo2()
    if function is None:
        return float("nan")
    info = function()
    return (info.uordblks + info.hblkhd) / 2**20


def sample(count: int) -> tuple[int, float, float]:
    """``(count, RSS MiB, heap in use MiB)`` now."""
    return count, rss_mib(), heap_mib()


class RssSampler(Callback):
    """:func:`sample` after every ``every``-th training or prediction batch: ``samples`` of ``(count, RSS MiB, heap
    MiB)``, the count being optimizer steps (fit) or scenes predicted (predict); ``path``: written as JSON at the
    end."""

    def __init__(self, path: str, every: int = 10) -> None:
        self.path, self.every = path, every
        self.samples: list[tuple[int, float, float]] = []
        self.scenes = self.batches = 0

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, *args: Any) -> None:
        if trainer.global_step % self.every == 0:
            self.samples.append(sample(trainer.global_step))

    def on_predict_batch_end(self, trainer: Trainer, pl_module: LightningModule, outputs: Any, batch: Any, *args: Any):
        self.scenes, self.batches = self.scenes + len(batch.scenario_id), self.batches + 1
        if self.batches % self.every == 0:
            self.samples.append(sample(self.scenes))

    def on_train_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._save(trainer.global_step)

    def on_predict_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._save(self.scenes)  # before the writer merges the submission

    def _save(self, count: int) -> None:
        if not self.samples or self.samples[-1][0] != count:
            self.samples.append(sample(count))
        Path(self.path).write_text(json.dumps(self.samples))


def write_scenes(root: Path, split: str, count: int, seed: int = 0) -> None:
    """``count`` Argoverse 2 scenario folders in ``root/split``: clones (new scenario ids) of :data:`POOL`
    scenes of :mod:`datamodules.synthetic`."""
    import pandas as pd

    from datamodules.synthetic import write_synthetic_av2_scenario

    pool = root / f".pool_{split}"
    sources = [
        write_synthetic_av2_scenario(pool, seed + i, test=split == "test", traffic=TRAFFIC)
        for i in range(min(POOL, count))
    ]
    tables = [pd.read_parquet(next(source.glob("scenario_*.parquet"))) for source in sources]
    maps = [next(source.glob("log_map_archive_*.json")).read_text() for source in sources]
    for i in range(count):
        scenario_id = f"{split}{i:06d}"
        folder = root / split / scenario_id
        folder.mkdir(parents=True, exist_ok=True)
        table = tables[i % len(tables)].assign(scenario_id=scenario_id)
        table.to_parquet(folder / f"scenario_{scenario_id}.parquet", index=False)
        (folder / f"log_map_archive_{scenario_id}.json").write_text(maps[i % len(maps)])


def _gamdtp(argv: list[str]) -> None:
    from gamdtp.cli import main

    code = main(argv)
    if code != 0:
        raise SystemExit(f"gamdtp {' '.join(argv[:1])} failed with status {code}")


def _lightning_args(work: Path, samples: Path, every: int) -> list[str]:
    return [
        "--config", str(ROOT / "configs" / "av2.yaml"),
        "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
        "--data.root", str(work / "av2"),
        "--data.cache_dir", str(work / "cache"),
        "--data.preprocess_workers", "0",
        "--data.num_historical_steps", str(HISTORY),
        "--data.num_future_steps", str(FUTURE),
        "--model.init_args.history_window", "5",
        "--model.init_args.prediction_window", "5",
        "--trainer.default_root_dir", str(work / "runs"),
        "--trainer.enable_progress_bar", "false",
        "--trainer.enable_model_summary", "false",
        "--trainer.callbacks+=benchmarks.bench_steady_memory.RssSampler",
        f"--trainer.callbacks.path={samples}",
        f"--trainer.callbacks.every={every}",
    ]  # fmt: skip


def _preprocess(work: Path, split: str) -> None:
    _gamdtp([
        "preprocess", "--dataset", "av2", "--root", str(work / "av2"), "--split", split, "--quiet",
        "--cache-dir", str(work / "cache"), "--num-workers", "0",
        "--num-historical-steps", str(HISTORY), "--num-future-steps", str(FUTURE),
    ])  # fmt: skip


def fit_part(
    steps: int, work: Path, write: Callable[..., None] = write_scenes, steps_per_epoch: int = STEPS_PER_EPOCH
) -> dict[str, Any]:
    """``gamdtp fit`` for ``steps`` optimizer steps, ``steps_per_epoch`` an epoch: :func:`sample` ``s [(step, RSS,
    heap)]`` every ``steps_per_epoch / 2`` steps and seconds. ``write``: writes the scenes, as :func:`write_scenes`."""
    write(work / "av2", "train", 2 * steps_per_epoch)
    write(work / "av2", "val", 4, seed=100)
    for split in ("train", "val"):
        _preprocess(work, split)
    samples = work / "fit_samples.json"
    epochs = max(1, steps // steps_per_epoch)
    start = time.perf_counter()
    _gamdtp([
        "fit", *_lightning_args(work, samples, max(1, steps_per_epoch // 2)), "--data.num_workers", "0",
        "--trainer.max_epochs", str(epochs), "--seed_everything", "0",
    ])  # fmt: skip
    return {"samples": json.loads(samples.read_text()), "seconds": time.perf_counter() - start}


def predict_part(
    scenes: int, work: Path, write: Callable[..., None] = write_scenes, extra: tuple[str, ...] = (), every: int = 5
) -> dict[str, Any]:
    """``gamdtp predict <extra>`` over ``scenes`` test scenes: :func:`sample` ``s [(scenes so far, RSS, heap)]``
    every ``every`` batches, the RSS after the submission's merge, and seconds. ``write``: as in :func:`fit_part`."""
    write(work / "av2", "test", scenes, seed=200)
    _preprocess(work, "test")
    samples = work / "predict_samples.json"
    start = time.perf_counter()
    _gamdtp([
        "predict", *_lightning_args(work, samples, every), "--data.num_workers", "0", "--seed_everything", "0", *extra,
    ])  # fmt: skip
    return {
        "samples": json.loads(samples.read_text()),
        "after_merge_mib": rss_mib(),
        "seconds": time.perf_counter() - start,
    }


def circling_frames(data: Any, count: int, period_s: float = 60.0, seed: int = 0) -> Iterator[Any]:
    """``count`` :class:`~gamdtp.streaming.Frame` s (10 Hz) of the scene ``data``'s agent slots driving on circles
    of 8-30 m about their positions at the last observed step, one or two laps every ``period_s`` seconds (so the
    scene repeats itself exactly every ``period_s``); one slot in eight is hidden for 2 s every 50 s."""
    from gamdtp.streaming import Frame

    generator = torch.Generator().manual_seed(seed)
    agent = data["agent"]
    n = agent.num_nodes
    centre = agent.position[:, int(data.num_historical_steps) - 1].double()  # [N, 2]
    radius = 8 + 22 * torch.rand(n, generator=generator, dtype=torch.float64)  # [N]
    laps = torch.randint(1, 3, (n,), generator=generator).double()  # [N] per period
    phase = 2 * math.pi * torch.rand(n, generator=generator, dtype=torch.float64)  # [N]
    sign = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0).double()  # [N] direction of turn
    rate = sign * 2 * math.pi * laps / period_s  # [N] radians per second
    hidden_slot = torch.arange(n) % 8 == 3  # [N]
    for t in range(count):
        seconds = 0.1 * t
        angle = phase + rate * seconds  # [N]
        position = centre + radius[:, None] * torch.stack([angle.cos(), angle.sin()], -1)  # [N, 2]
        velocity = (rate * radius)[:, None] * torch.stack([-angle.sin(), angle.cos()], -1)  # [N, 2]
        visible = ~(hidden_slot & (seconds % 50.0 < 2.0))  # [N]
        yield Frame(
            position=position.float(),
            velocity=velocity.float(),
            heading=torch.atan2(velocity[:, 1], velocity[:, 0]).float(),
            visible=visible,
            timestamp=seconds,
        )


def cached_bytes(predictor: Any) -> int:
    """Bytes of the tensors a :class:`~gamdtp.streaming.StreamingPredictor` carries between frames."""
    tensors = [value for record in predictor.frames for value in record.values()]
    tensors += [tensor for state in predictor.states.values() for tensor in state]
    return sum(tensor.numel() * tensor.element_size() for tensor in tensors)


def stream_part(frames: int, data: Any = None, period_s: float = 60.0, twin_frames: int = 0) -> dict[str, Any]:
    """The streaming predictor (the :data:`STREAM_NET` network) over ``frames`` :func:`circling_frames` of ``data`` (a
    one-scene batch; default a :mod:`datamodules.synthetic` scene) repeating every ``period_s``: :func:`sample` ``s
    [(frame, RSS, heap)]`` every 100 frames with the predictor's :func:`cached_bytes`, and every frame's milliseconds
    (wall clock, and CPU time of this thread).

    ``twin_frames``: then a second predictor of the same network and scene starts, and the two step by turns for
    ``twin_frames`` more frames (the first's frame ``frames + k``, then the twin's frame ``k``): ``twin_cpu_ms``
    holds their CPU times ``[first's, twin's]`` per ``k``, late frames of a long stream and early frames of a new
    one measured back to back, so that the load of the rest of the machine (which stretches CPU time too: shared
    caches and cores) is the same for both."""
    from benchmarks.bench_model import build
    from benchmarks.common import batches, synthetic_scenarios
    from gamdtp.streaming import StreamingPredictor

    torch.manual_seed(0)
    data = batches(synthetic_scenarios(1), 1)[0] if data is None else data
    net, _ = build({}, STREAM_NET, int(data.num_historical_steps), int(data.num_future_steps), seed=0)
    predictor = StreamingPredictor(net.eval(), data)
    samples, cached = [], []
    latency, cpu = torch.zeros(frames, dtype=torch.float64), torch.zeros(frames, dtype=torch.float64)  # [frames]
    stream = circling_frames(data, frames + twin_frames, period_s)
    for t, frame in zip(range(frames), stream):  # nothing of this loop grows but samples
        start, start_cpu = time.perf_counter(), time.thread_time()
        predictor.step(frame)
        latency[t], cpu[t] = 1e3 * (time.perf_counter() - start), 1e3 * (time.thread_time() - start_cpu)
        if t % 100 == 0 or t == frames - 1:
            samples.append(sample(t))
            cached.append((t, cached_bytes(predictor)))
    twin = StreamingPredictor(net, data) if twin_frames else None
    twin_cpu = torch.zeros(twin_frames, 2, dtype=torch.float64)  # [twin_frames, (first, twin)]
    for k, late, early in zip(range(twin_frames), stream, circling_frames(data, twin_frames, period_s)):
        for column, (runner, frame) in enumerate(((predictor, late), (twin, early))):
            start_cpu = time.thread_time()
            runner.step(frame)
            twin_cpu[k, column] = 1e3 * (time.thread_time() - start_cpu)
    return {
        "samples": samples,
        "cached_bytes": cached,
        "latency_ms": latency.tolist(),
        "cpu_ms": cpu.tolist(),
        "twin_cpu_ms": twin_cpu.tolist(),
        "agents": int(data["agent"].num_nodes),
    }


def summary(samples: list[tuple[int, float, float]], warmup: float, column: int = 1) -> dict[str, float]:
    """Of ``column`` of ``samples`` (1: RSS, 2: heap in use): the value after the warm-up (the first ``warmup``
    share of the counts), the growth to the end, the spread after the warm-up and its least-squares slope (MiB
    per 1000 counts)."""
    end = samples[-1][0]
    after = [row for row in samples if row[0] >= warmup * end] or samples[-1:]
    counts = torch.tensor([row[0] for row in after], dtype=torch.float64)
    mibs = torch.tensor([row[column] for row in after], dtype=torch.float64)
    centred = counts - counts.mean()
    slope = float((centred * (mibs - mibs.mean())).sum() / centred.square().sum().clamp_min(1e-9))
    return {
        "warm_mib": float(mibs[0]),
        "end_mib": float(mibs[-1]),
        "growth_mib": float(mibs[-1] - mibs[0]),
        "spread_mib": float(mibs.max() - mibs.min()),
        "slope_mib_per_1000": 1000 * slope,
    }


def latency_summary(latency: list[float]) -> dict[str, float]:
    """Median and 99th percentile (ms) of the first and the last tenth of the frames (after the first 100)."""
    tenth = max(1, (len(latency) - 100) // 10)
    first, last = torch.tensor(latency[100 : 100 + tenth]), torch.tensor(latency[-tenth:])
    return {
        "first_median_ms": float(first.median()),
        "last_median_ms": float(last.median()),
        "first_p99_ms": float(first.quantile(0.99)),
        "last_p99_ms": float(last.quantile(0.99)),
    }


def run_part(part: str, count: int, work: Path) -> dict[str, Any]:
    """One part in this process (``count``: steps, scenes or frames)."""
    torch.set_num_threads(1)
    if part == "fit":
        return fit_part(count, work)
    if part == "predict":
        return predict_part(count, work)
    return stream_part(count)


def _fresh_process(part: str, count: int) -> subprocess.Popen:
    """:func:`run_part` started in a new Python process (it prints its result as its last line, JSON)."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    command = [sys.executable, str(Path(__file__).resolve()), "--part", part, "--count", str(count)]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _result(part: str, process: subprocess.Popen) -> dict[str, Any]:
    stdout, stderr = process.communicate()
    if process.returncode != 0:
        raise SystemExit(f"part {part} failed:\n{stderr[-4000:]}")
    return json.loads(stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="fit: optimizer steps")
    parser.add_argument("--scenes", type=int, default=3000, help="predict: scenes")
    parser.add_argument("--frames", type=int, default=36_000, help="stream: frames at 10 Hz (36 000: one hour)")
    parser.add_argument("--warmup", type=float, default=0.1, help="share of each run left out as warm-up")
    parser.add_argument(
        "--parallel", action="store_true", help="run the three parts at once (wall times then share the cores)"
    )
    parser.add_argument("--part", choices=["fit", "predict", "stream"], help="run one part here, print its JSON")
    parser.add_argument("--count", type=int, help="with --part: its steps, scenes or frames")
    args = parser.parse_args(argv)
    if args.part:
        with tempfile.TemporaryDirectory() as work:
            print(json.dumps(run_part(args.part, args.count, Path(work))))
        return 0
    counts = {"fit": args.steps, "predict": args.scenes, "stream": args.frames}
    units = {"fit": "steps", "predict": "scenes", "stream": "frames"}
    print(
        f"{'part':<8} {'count':>7} {'RSS MiB':>8} {'growth':>7} {'spread':>7} {'MiB/1000':>9} | {'heap MiB':>8} "
        f"{'growth':>7} {'MiB/1000':>9} | time"
    )
    started = {part: _fresh_process(part, count) for part, count in counts.items()} if args.parallel else {}
    for part, count in counts.items():
        result = _result(part, started.get(part) or _fresh_process(part, count))
        rss, heap = summary(result["samples"], args.warmup), summary(result["samples"], args.warmup, column=2)
        seconds = result.get("seconds", sum(result.get("latency_ms", [])) / 1e3)
        print(
            f"{part:<8} {count:>7} {rss['warm_mib']:8.1f} {rss['growth_mib']:+7.1f} {rss['spread_mib']:7.1f} "
            f"{rss['slope_mib_per_1000']:+9.2f} | {heap['warm_mib']:8.1f} {heap['growth_mib']:+7.1f} "
            f"{heap['slope_mib_per_1000']:+9.2f} | {seconds:.0f} s ({units[part]})"
        )
        if part == "predict":
            print(f"{'':<8} after merging the submission file: RSS {result['after_merge_mib']:.1f} MiB")
        if part == "stream":
            warm = [size for t, size in result["cached_bytes"] if t >= args.warmup * count]
            print(
                f"{'':<8} {result['agents']} agent slots; cached tensors {min(warm) / 1024:.1f}-{max(warm) / 1024:.1f} "
                "KiB after the warm-up"
            )
            for name, key in (("wall", "latency_ms"), ("CPU", "cpu_ms")):
                latency = latency_summary(result[key])
                print(
                    f"{'':<8} {name} time per frame: median {latency['first_median_ms']:.2f} -> "
                    f"{latency['last_median_ms']:.2f} ms, p99 {latency['first_p99_ms']:.2f} -> "
                    f"{latency['last_p99_ms']:.2f} ms (first -> last tenth of the frames)"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
