"""Latency of an exported GAMDTP: eager PyTorch against onnxruntime and AOTInductor (issue 18).

One network (``--size``, as in ``bench_model.py``; the steps of the data) is exported to ONNX and to a
PT2 package in a temporary folder, then every scene runs, round robin over ``--repeats`` rounds, on one
CPU thread through

* ``eager``: ``GAMDTP.forward`` on the scene (graph construction included),
* ``prepare``: :func:`gamdtp.export.prepare` alone (the plain-PyTorch step every exported run needs),
* ``program``: the eager :class:`~gamdtp.export.GAMDTPProgram` on the prepared tensors,
* ``onnxruntime`` and ``aotinductor``: the exported graphs on the prepared tensors,

and per streaming frame (every history step of half of the scenes, the four predictors in turn on
each frame) through the eager :class:`~gamdtp.streaming.StreamingPredictor`, the eager step program
(:func:`gamdtp.export.streaming.eager_streaming`) and the exported step (``--streaming`` exports) in
onnxruntime and AOTInductor. Printed: median and 95th percentile per scene or frame (ms) and the
ratios of the medians to ``eager`` (per scene) and to ``eager streaming frame`` (per frame) measured
in this process; the exports' own durations.

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_export.py --dataset interaction --size ep0
    python benchmarks/bench_export.py --quick   # generated scenes, small model
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import torch
from torch_geometric.data import Batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import QUICK, SIZES  # noqa: E402
from benchmarks.common import scenarios  # noqa: E402
from datamodules.graph import build_graph  # noqa: E402
from gamdtp.export import GAMDTPProgram, prepare  # noqa: E402
from gamdtp.export.formats import ExportedGAMDTP, ExportedStreaming, export_network  # noqa: E402
from gamdtp.export.streaming import eager_streaming  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402
from gamdtp.streaming import Frame, StreamingPredictor  # noqa: E402


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="interaction", choices=("av1", "av2", "interaction"))
    parser.add_argument("--size", choices=sorted(SIZES), default="ep0")
    parser.add_argument("--quick", action="store_true", help="the small model on generated scenes")
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    raws, source = scenarios(args.dataset, args.scenes)
    graphs = [Batch.from_data_list([build_graph(raw)]) for raw in raws]
    h, f = raws[0].num_historical_steps, raws[0].num_future_steps
    torch.manual_seed(0)
    net = GAMDTP(
        GAMDTPConfig(num_historical_steps=h, num_future_steps=f, **(QUICK if args.quick else SIZES[args.size]))
    )
    net = net.eval()
    print(f"scenes: {len(graphs)} {source}, H={h}, F={f}; model {net.config}")
    with tempfile.TemporaryDirectory() as tmp:
        runners, streaming = {}, {}
        for format, name in (("onnx", "onnxruntime"), ("pt2", "aotinductor")):
            start = time.perf_counter()
            path = export_network(net, format, Path(tmp) / f"gamdtp.{format}")
            print(f"export {format}: {time.perf_counter() - start:.0f} s")
            runners[name] = ExportedGAMDTP(path, threads=1)
            start = time.perf_counter()
            path = export_network(net, format, Path(tmp) / f"step.{format}", streaming=True)
            print(f"export {format} --streaming: {time.perf_counter() - start:.0f} s")
            streaming[f"{name} streaming frame"] = ExportedStreaming(path, threads=1).predictor
        prepared = [prepare(net.config, data) for data in graphs]
        program = GAMDTPProgram(net, list(prepared[0]))
        times: dict[str, list[float]] = defaultdict(list)
        with torch.no_grad():
            for _ in range(args.repeats):
                for data, inputs in zip(graphs, prepared):
                    times["eager"].append(timed(lambda: net(data)))
                    times["prepare"].append(timed(lambda: prepare(net.config, data)))
                    times["program"].append(timed(lambda: program(*inputs.values())))
                    for name, runner in runners.items():
                        times[name].append(timed(lambda: runner.run(inputs)))
            for data in graphs[: max(1, len(graphs) // 2)]:
                predictors = {"eager streaming frame": StreamingPredictor(net, data)}
                predictors["step program streaming frame"] = eager_streaming(net, data)
                predictors.update({name: make(data) for name, make in streaming.items()})
                for t in range(h):
                    frame = Frame.from_data(data, t)
                    for name, predictor in predictors.items():
                        times[name].append(timed(lambda: predictor.step(frame)))
    print(f"\none thread, {args.repeats} rounds per scene (ms)")
    print(f"{'':<32}{'median':>10}{'p95':>10}{'/ eager':>10}")
    for name, values in times.items():
        baseline = statistics.median(times["eager streaming frame" if "frame" in name else "eager"])
        median = statistics.median(values)
        print(f"{name:<32}{median:>10.2f}{percentile(values, 0.95):>10.2f}{median / baseline:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
