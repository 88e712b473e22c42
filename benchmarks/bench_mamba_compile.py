"""Eager against ``torch.compile``d :class:`gamdtp.layers.Mamba2` on the shapes a GAMDTP step feeds it.

The EP0 recipe's Mamba2 (D 64, ``d_state`` 16, ``head_dim`` 16, ``expand`` 2) runs forward + backward
over the ``[rows, length, D]`` inputs that the GAM layers of one training step on real INTERACTION
batches pass to it (length buckets of the agent, mode and history sequences, and the length-1 rows).
The compiled module is ``torch.compile(..., dynamic=True)`` (inductor on CPU), so the shapes share one
graph where they can. Prints the compile time (the first pass over all shapes) and the steady-state
ratio compiled / eager, min over ``--repeats`` rounds, one thread, both in this process.

Usage::

    python benchmarks/bench_mamba_compile.py --repeats 5
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import min_time_ms  # noqa: E402
from gamdtp.layers.mamba2 import Mamba2  # noqa: E402

SHAPES = [(120, 32), (60, 9), (60, 2), (294, 10), (66, 10), (484, 6), (110, 6), (200, 1)]  # [rows, L]


def one_pass(layer: Callable[[torch.Tensor], torch.Tensor], inputs: list[torch.Tensor]) -> None:
    for x in inputs:
        layer(x).square().mean().backward()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    layer = Mamba2(64, d_state=16, head_dim=16, expand=2)
    inputs = [torch.randn(rows, length, 64, requires_grad=True) for rows, length in SHAPES]
    one_pass(layer, inputs)  # warm-up
    eager = min_time_ms(partial(one_pass, layer, inputs), args.repeats)
    compiled = torch.compile(layer, dynamic=True)
    start = time.perf_counter()
    one_pass(compiled, inputs)
    compile_s = time.perf_counter() - start
    fast = min_time_ms(partial(one_pass, compiled, inputs), args.repeats)
    print(f"torch {torch.__version__}, 1 thread; shapes {SHAPES}")
    print(f"eager {eager:.1f} ms, compiled {fast:.1f} ms: {fast / eager:.2f}x; compile {compile_s:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
