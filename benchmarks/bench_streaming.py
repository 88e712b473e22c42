"""Streaming inference against re-running the full forward pass whenever a frame arrives.

An online system without caches re-runs :class:`~gamdtp.network.GAMDTP` over the whole history at
every new frame; :class:`~gamdtp.streaming.StreamingPredictor` processes the new frame only. For
each scene this prints the time of one full forward over the ``H`` observed steps, the mean time
of a streaming step (over the ``H`` frames, caches included), their ratio, and the largest
difference between the streamed and the full predictions. Same model, same scenes, one process;
inference (``eval``, no gradients); times are minima over the repeats.

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_streaming.py --dataset av1
    python benchmarks/bench_streaming.py --quick
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import FULL, QUICK, build  # noqa: E402
from benchmarks.common import batches, min_time_ms, scenarios  # noqa: E402
from gamdtp.streaming import Frame, StreamingPredictor  # noqa: E402


def infer(net, data) -> None:
    with torch.no_grad():
        net(data)


def stream(predictor: StreamingPredictor, data, h: int) -> tuple[float, list]:
    predictor.reset()
    outputs = []
    start = time.perf_counter()
    for t in range(h):
        outputs.append(predictor.step(Frame.from_data(data, t)))
    return 1e3 * (time.perf_counter() - start) / h, outputs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="av1", choices=["av1", "av2", "interaction"])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="small model, 1 scene, 2 repeats")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = QUICK if args.quick else FULL
    count, repeats = (1, 2) if args.quick else (args.scenes, args.repeats)
    raws, source = scenarios(args.dataset, count)
    h, f = raws[0].num_historical_steps, raws[0].num_future_steps
    net, _ = build("gate", config, h, f, seed=0)
    net.eval()
    print(f"scenes: {len(raws)} {source}, H={h}; model {config}")
    print(f"{'scene':<6} {'agents':>6} {'lanes':>6} {'full ms':>9} {'step ms':>9} {'step/full':>9} {'max |diff|':>11}")
    ratios = []
    for i, data in enumerate(batches(raws, 1)):
        with torch.no_grad():
            full = net(data)
        full_ms = min_time_ms(lambda: infer(net, data), repeats)  # noqa: B023
        predictor = StreamingPredictor(net, data)
        step_ms, outputs = min((stream(predictor, data, h) for _ in range(repeats)), key=lambda run: run[0])
        diff = max(
            float((out.refinement - full.refinement[out.agent, t]).abs().max()) if out.agent.numel() else 0.0
            for t, out in enumerate(outputs)
        )
        ratios.append(step_ms / full_ms)
        agents, lanes = data["agent"].num_nodes, data["lane"].num_nodes
        print(f"{i:<6} {agents:>6} {lanes:>6} {full_ms:9.1f} {step_ms:9.1f} {ratios[-1]:9.3f} {diff:11.2e}")
    print(f"streaming step / full forward: mean {sum(ratios) / len(ratios):.3f} (1/H = {1 / h:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
