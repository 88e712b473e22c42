"""Mamba2's causal depthwise convolution: :func:`gamdtp.layers.causal_conv.causal_depthwise_conv1d` against
``F.conv1d`` (with the transposes and the causal padding the ``[B, L, C]`` layout needs), forward + backward.

Both run on the same inputs in this process, round robin; the time is the minimum over the repeats. Shapes
are those of the GAMDTP Mamba calls (``C = d_inner + 2 d_state`` channels; sequences along time, modes and
agents).

Usage::

    python benchmarks/bench_conv.py --threads 1
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import min_time_ms  # noqa: E402
from gamdtp.layers.causal_conv import causal_depthwise_conv1d  # noqa: E402

SHAPES = [(2000, 20, 288), (2000, 20, 384), (4000, 6, 384), (300, 60, 384), (8000, 1, 384)]


def conv1d_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    taps = weight.shape[-1]
    padded = F.pad(x.transpose(1, 2), (taps - 1, 0))  # [B, C, d - 1 + L]
    return F.conv1d(padded, weight, bias, groups=x.shape[-1]).transpose(1, 2)  # [B, L, C]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {args.threads} thread(s); forward + backward, min of {args.repeats}")
    print(f"{'B':>6} {'L':>4} {'C':>4}  {'conv1d ms':>10} {'shifted ms':>10}  ratio")
    for batch, length, channels in SHAPES:
        x = torch.randn(batch, length, channels, requires_grad=True)
        weight = torch.randn(channels, 1, 4, requires_grad=True)
        bias = torch.randn(channels, requires_grad=True)
        grad = torch.randn(batch, length, channels)

        def run(fn):  # noqa: ANN001, ANN202
            return lambda: fn(x, weight, bias).backward(grad)

        cases = {"conv1d": run(conv1d_reference), "shifted": run(causal_depthwise_conv1d)}
        best = {name: float("inf") for name in cases}
        for _ in range(args.repeats):
            for name, case in cases.items():
                best[name] = min(best[name], min_time_ms(case, 1))
        ratio = best["shifted"] / best["conv1d"]
        print(f"{batch:>6} {length:>4} {channels:>4}  {best['conv1d']:>10.1f} {best['shifted']:>10.1f}  {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
