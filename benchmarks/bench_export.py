"""Latency of the exported network against eager PyTorch, per scene and per streaming frame, one CPU thread.

For each scene: eager ``GAMDTP`` (``no_grad``), :func:`gamdtp.export.prepare.prepare` (the plain
PyTorch step every exported run needs), the ONNX export in onnxruntime and the AOTInductor (PT2)
package, each run ``--repeats`` times; printed are the median and the 95th percentile over all
(scene, repeat) runs, the ratio of the medians to eager's, and the largest difference to eager's
refined trajectories. Streaming: eager :class:`~gamdtp.streaming.StreamingPredictor` per frame
(the streaming step itself is not exported, see the README). Same model and scenes, one process;
the export is traced on the first scene only.

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data OMP_NUM_THREADS=1 python benchmarks/bench_export.py --dataset av1
    python benchmarks/bench_export.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch_geometric.data import Batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import FULL, QUICK, build
from benchmarks.common import scenarios
from datamodules.graph import build_graph
from gamdtp.export.exporter import Runner, export_program, save
from gamdtp.export.prepare import prepare
from gamdtp.streaming import Frame, StreamingPredictor


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    start = time.perf_counter()
    result = fn()
    return 1e3 * (time.perf_counter() - start), result


def percentiles(samples: list[float]) -> tuple[float, float]:
    """Median and 95th percentile (linear interpolation) of ``samples``."""
    ordered = sorted(samples)
    rank = 0.95 * (len(ordered) - 1)
    low = int(rank)
    high = min(low + 1, len(ordered) - 1)
    return statistics.median(ordered), ordered[low] + (ordered[high] - ordered[low]) * (rank - low)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="av1", choices=["av1", "av2", "interaction"])
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--formats", nargs="+", default=["onnx", "pt2"], choices=["onnx", "pt2"])
    parser.add_argument("--quick", action="store_true", help="small model, 2 scenes, 2 repeats")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config = QUICK if args.quick else FULL
    count, repeats = (2, 2) if args.quick else (args.scenes, args.repeats)
    raws, source = scenarios(args.dataset, count)
    h, f = raws[0].num_historical_steps, raws[0].num_future_steps
    net, _ = build("gate", config, h, f, seed=0)
    net.eval()
    scenes = [Batch.from_data_list([build_graph(raw)]) for raw in raws]
    print(f"{len(scenes)} scenes: {source}; model {config}; H={h}, F={f}; 1 thread")
    with torch.no_grad():
        eager = [net(scene) for scene in scenes]
    runners = {}
    with tempfile.TemporaryDirectory() as tmp:
        ms, program = timed(lambda: export_program(net, prepare(net, scenes[0])))
        print(f"torch.export: {ms / 1e3:.0f} s")
        for fmt in args.formats:
            ms, path = timed(lambda fmt=fmt: save(program, net, Path(tmp) / f"gamdtp.{fmt}", fmt))
            print(f"{fmt} file: {ms / 1e3:.0f} s, {path.stat().st_size / 2**20:.1f} MiB")
            runners[fmt] = Runner(path, threads=1)
        times: dict[str, list[float]] = {
            "eager": [],
            "prepare": [],
            **{fmt: [] for fmt in runners},
        }
        worst = dict.fromkeys(runners, 0.0)
        for scene, full in zip(scenes, eager):
            for _ in range(repeats):
                with torch.no_grad():
                    times["eager"].append(timed(lambda scene=scene: net(scene))[0])
                    ms, inputs = timed(lambda scene=scene: prepare(net, scene))
                times["prepare"].append(ms)
                n, t = inputs["pair_agent"], inputs["pair_step"]
                for fmt, runner in runners.items():
                    ms, out = timed(lambda runner=runner, inputs=inputs: runner(inputs))
                    times[fmt].append(ms)
                    worst[fmt] = max(
                        worst[fmt],
                        float((out["refinement"] - full.refinement[n, t]).abs().max()),
                    )
        frames = []
        for scene in scenes:
            predictor = StreamingPredictor(net, scene)
            for _ in range(repeats):
                predictor.reset()
                with torch.no_grad():
                    for t in range(h):
                        frame = Frame.from_data(scene, t)
                        frames.append(timed(lambda p=predictor, frame=frame: p.step(frame))[0])
    base = statistics.median(times["eager"])
    print(f"\nper scene ({len(times['eager'])} runs)   median ms   p95 ms   median / eager   max |diff| to eager (m)")
    for name, samples in times.items():
        median, p95 = percentiles(samples)
        label = {"onnx": "onnxruntime", "pt2": "AOTInductor"}.get(name, name)
        diff = f"{worst[name]:.1e}" if name in worst else "-"
        print(f"{label:<24} {median:>9.1f} {p95:>8.1f} {median / base:>16.2f}   {diff}")
    median, p95 = percentiles(frames)
    print(
        f"\nper streaming frame ({len(frames)} frames): eager StreamingPredictor median {median:.1f} ms, p95 {p95:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
