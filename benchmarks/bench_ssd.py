"""Time the chunked SSD scan against the sequential recurrence at GAMDTP sizes, in one process.

Shapes are those of a ``Mamba2(d_model=128)`` layer (d_inner 256 = 4 heads x head_dim 64, d_state 64, one group)
over thousands of sequences of the lengths GAMDTP scans (modes 6, history 20 / 50, AV2 history + future 110).
For every length the implementations run round-robin on the same inputs (a case faster than 0.5 s runs up to
10 times per round) and the minimum over all runs is reported, as wall-clock and as process CPU time (on a
shared machine the CPU time with ``--threads 1`` is the steadier measure), for the forward pass alone
(``torch.no_grad``, no final state, as in inference) and for forward + backward (as in training). The float64
sequential loop is the accuracy reference of the float32 chunked scan.

Usage::

    python benchmarks/bench_ssd.py            # 1024 sequences, lengths 6 20 50 110, 3 rounds
    python benchmarks/bench_ssd.py --quick    # 256 sequences, lengths 6 20 110, 2 rounds
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from gamdtp.layers.ssd import ssd_scan, ssd_scan_reference

HEADS, HEAD_DIM, D_STATE, GROUPS = 4, 64, 64, 1
ROUND_BUDGET_MS = 500.0  # a case shorter than this runs again within its round (up to 10 runs)

Inputs = tuple[torch.Tensor, ...]


def make_inputs(nseq: int, length: int, dtype: torch.dtype) -> Inputs:
    """x, dt = softplus(N(0, 1) - 2), A in [-16, -1], B, C: the statistics of an initialised Mamba2 layer."""
    generator = torch.Generator().manual_seed(length)
    x = torch.randn(nseq, length, HEADS, HEAD_DIM, generator=generator, dtype=dtype)
    dt = F.softplus(torch.randn(nseq, length, HEADS, generator=generator, dtype=dtype) - 2.0)
    A = -(torch.rand(HEADS, generator=generator, dtype=dtype) * 15.0 + 1.0)
    B = torch.randn(nseq, length, GROUPS, D_STATE, generator=generator, dtype=dtype)
    C = torch.randn(nseq, length, GROUPS, D_STATE, generator=generator, dtype=dtype)
    return x, dt, A, B, C


Scan = Callable[..., tuple[torch.Tensor, torch.Tensor | None]]
Timing = tuple[float, float]  # (wall-clock ms, process CPU ms)


def timed(run: Callable[[], object]) -> Timing:
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return 1e3 * (time.perf_counter() - wall), 1e3 * (time.process_time() - cpu)


def forward(scan: Scan, inputs: Inputs, chunk: int) -> Timing:
    """One inference forward (no autograd, no final state)."""

    def run() -> None:
        with torch.no_grad():
            scan(*inputs, chunk_size=chunk, return_final_state=False)

    return timed(run)


def forward_backward(scan: Scan, inputs: Inputs, chunk: int) -> Timing:
    """One training forward + backward (gradients for every input).

    The output gradient is a dense random tensor, as in training (``y.sum()`` would give a stride-0 gradient,
    which sends CPU ``bmm`` backward to a slow per-matrix path)."""
    leaves = [tensor.detach().requires_grad_() for tensor in inputs]
    grad_y = torch.randn(inputs[0].shape, generator=torch.Generator().manual_seed(1), dtype=inputs[0].dtype)

    def run() -> None:
        y, _ = scan(*leaves, chunk_size=chunk, return_final_state=False)
        y.backward(grad_y)

    return timed(run)


def bench_length(nseq: int, length: int, repeats: int, chunk: int) -> tuple[dict[str, Timing], float]:
    """Minimum (wall, CPU) milliseconds of every case, and the max relative error of the float32 chunked scan
    against the float64 loop."""
    inputs32 = make_inputs(nseq, length, torch.float32)
    inputs64 = tuple(tensor.double() for tensor in inputs32)
    cases: dict[str, Callable[[], Timing]] = {
        "fwd_chunked": lambda: forward(ssd_scan, inputs32, chunk),
        "fwd_loop": lambda: forward(ssd_scan_reference, inputs32, chunk),
        "fwd_loop64": lambda: forward(ssd_scan_reference, inputs64, chunk),
        "bwd_chunked": lambda: forward_backward(ssd_scan, inputs32, chunk),
        "bwd_loop": lambda: forward_backward(ssd_scan_reference, inputs32, chunk),
    }
    best = {name: (float("inf"), float("inf")) for name in cases}
    for _ in range(repeats):  # round-robin, so that machine noise hits every case alike
        for name, case in cases.items():
            spent, runs = 0.0, 0
            while runs == 0 or (spent < ROUND_BUDGET_MS and runs < 10):  # short cases: a few runs per round
                wall, cpu = case()
                best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
                spent, runs = spent + wall, runs + 1
    with torch.no_grad():
        y32, _ = ssd_scan(*inputs32, chunk_size=chunk, return_final_state=False)
        y64, _ = ssd_scan_reference(*inputs64)
    return best, float((y32.double() - y64).abs().max() / y64.abs().max())


def print_table(title: str, results: dict[int, tuple[dict[str, Timing], float]], clock: int) -> None:
    print(f"\n{title}")
    header = (
        "| L | fwd chunked ms | fwd loop ms | fwd speed-up | fwd+bwd chunked ms | fwd+bwd loop ms | fwd+bwd speed-up "
        "| fwd loop float64 ms | max rel err vs float64 |"
    )
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for length, (best, error) in results.items():
        t = {name: timing[clock] for name, timing in best.items()}
        print(
            f"| {length} | {t['fwd_chunked']:.1f} | {t['fwd_loop']:.1f} | {t['fwd_loop'] / t['fwd_chunked']:.1f}x "
            f"| {t['bwd_chunked']:.1f} | {t['bwd_loop']:.1f} | {t['bwd_loop'] / t['bwd_chunked']:.1f}x "
            f"| {t['fwd_loop64']:.1f} | {error:.1e} |"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nseq", type=int, default=1024, help="number of sequences (batch)")
    parser.add_argument("--lengths", type=int, nargs="+", default=[6, 20, 50, 110])
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds; the minimum over all runs is reported")
    parser.add_argument("--chunk-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--quick", action="store_true", help="256 sequences, lengths 6 20 110, 2 rounds")
    args = parser.parse_args(argv)
    if args.quick:
        args.nseq, args.lengths, args.repeats = 256, [6, 20, 110], 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(
        f"ssd_scan (chunk {args.chunk_size}) vs sequential loop (ssd_scan_reference): {args.nseq} sequences, "
        f"heads {HEADS}, head_dim {HEAD_DIM}, d_state {D_STATE}, groups {GROUPS}, float32, "
        f"min over >= {args.repeats} rounds, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{os.cpu_count()} CPUs, {platform.machine()}"
    )
    results = {}
    for length in args.lengths:
        results[length] = bench_length(args.nseq, length, args.repeats, args.chunk_size)
        print(f"  L = {length} done", file=sys.stderr, flush=True)
    print_table("wall-clock time (min over runs)", results, clock=0)
    print_table("process CPU time (min over runs; summed over threads)", results, clock=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
