"""Cost of GAMDTP as the scene grows: agents, lanes and historical steps.

Scenes: :func:`benchmarks.common.uniform_scene`, at a constant density in the agent sweep (the
square grows with the agents, one lane per agent, about 5 other agents and 5 lanes within 50 m of
an agent), a fixed square of 50 agents in the lane sweep (lanes 50 -> 1000: each query sees more
lanes), and 30 agents / 30 lanes with windows ``W_h = W_p = H`` in the step sweep. For each size:
a training step (forward, loss, backward; min over the repeats), its peak resident memory above
the resident size before it (:func:`benchmarks.common.peak_memory_mib`) and the number of
attention edges of one forward (query level: an edge shared by the ``K`` modes counts ``K`` times).
The fitted growth exponent is the least-squares slope of ``log(cost)`` against ``log(size)``;
"time / edges" compares the time exponent with the edge exponent (<= 1 means time grows no faster
than the edges).

Usage::

    python benchmarks/bench_scaling.py            # agents 10..400, lanes 50..1000, steps 10..50
    python benchmarks/bench_scaling.py --quick    # agents 10..100, lanes 50..400, steps 10..30
"""

from __future__ import annotations

import argparse
import math
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import train_step  # noqa: E402
from benchmarks.common import batches, min_time_ms, peak_memory_mib, uniform_scene  # noqa: E402
from gamdtp.layers.graph_attention import GraphAttention  # noqa: E402
from gamdtp.losses import GAMDTPLoss  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402

AREA_PER_AGENT = 1500.0  # m^2: about pi * 50^2 / 1500 = 5 agents within the 50 m radius
MODEL = {
    "hidden_dim": 32,
    "num_heads": 4,
    "num_modes": 6,
    "num_rep": 1,
    "mamba_kwargs": {"d_state": 16, "head_dim": 16},
}


def count_edges(net: GAMDTP) -> list[int]:
    """A list that every GraphAttention call of ``net`` appends its query-level edge count to."""
    counts: list[int] = []

    def hook(module, args) -> None:  # noqa: ANN001
        group_size = args[3] if len(args) > 3 else 1
        counts.append(int(args[1].size(1)) * int(group_size))

    for module in net.modules():
        if isinstance(module, GraphAttention):
            module.register_forward_pre_hook(hook)
    return counts


def setup(agents: int, lanes: int, steps: int, side: float):  # noqa: ANN201
    torch.manual_seed(0)
    net = GAMDTP(
        GAMDTPConfig(
            **MODEL, num_historical_steps=steps, num_future_steps=10, history_window=steps, prediction_window=steps
        )
    )
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4)
    batch = batches([uniform_scene(agents, lanes, steps, side)], 1)[0]
    return partial(train_step, net, optimizer, GAMDTPLoss(), batch), count_edges(net)


def measure_time(agents: int, lanes: int, steps: int, side: float, repeats: int) -> tuple[float, int]:
    step, counts = setup(agents, lanes, steps, side)
    step()  # warm-up, and the edge count
    return min_time_ms(step, repeats), sum(counts)


def measure_memory(agents: int, lanes: int, steps: int, side: float) -> float:
    step, _ = setup(agents, lanes, steps, side)
    step()
    return peak_memory_mib(step)


def slope(sizes: list[int], values: list[float]) -> float:
    keep = [(s, v) for s, v in zip(sizes, values) if v > 0 and math.isfinite(v)]
    if len(keep) < 2:
        return float("nan")
    x, y = np.log([s for s, _ in keep]), np.log([v for _, v in keep])
    return float(np.polyfit(x, y, 1)[0])


def sweep(name: str, sizes: list[int], scene, repeats: int) -> list[tuple[float, int]]:  # noqa: ANN001
    """Training-step times and edge counts of every size (all timings run before any memory
    measurement, see :func:`benchmarks.common.peak_memory_mib`)."""
    return [measure_time(*scene(size), repeats) for size in sizes]


def report(name: str, sizes: list[int], timed: list[tuple[float, int]], memory: list[float]) -> None:
    print(f"\n{name} sweep")
    print(f"{name:>8} {'edges':>10} {'train ms':>10} {'peak MiB':>9}")
    for size, (time_ms, edges), mib in zip(sizes, timed, memory):
        print(f"{size:>8} {edges:>10} {time_ms:>10.1f} {mib:>9.1f}")
    e_time, e_memory = slope(sizes, [t for t, _ in timed]), slope(sizes, memory)
    e_edges = slope(sizes, [e for _, e in timed])
    print(
        f"growth exponent in {name}: time {e_time:.2f}, memory {e_memory:.2f}, edges {e_edges:.2f} "
        f"(time / edges {e_time / e_edges:.2f}, memory / edges {e_memory / e_edges:.2f})"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    agents = [10, 25, 50, 100] if args.quick else [10, 25, 50, 100, 200, 400]
    lanes = [50, 100, 200, 400] if args.quick else [50, 100, 250, 500, 1000]
    steps = [10, 20, 30] if args.quick else [10, 20, 30, 50]
    print(f"torch {torch.__version__}, {args.threads} thread(s); model {MODEL}, F=10, training steps")
    sweeps = {
        "agents": (agents, lambda n: (n, n, 10, math.sqrt(n * AREA_PER_AGENT))),
        "lanes": (lanes, lambda m: (50, m, 10, math.sqrt(50 * AREA_PER_AGENT))),
        "steps": (steps, lambda h: (30, 30, h, math.sqrt(30 * AREA_PER_AGENT))),
    }
    timed = {name: sweep(name, sizes, scene, args.repeats) for name, (sizes, scene) in sweeps.items()}
    for name, (sizes, scene) in sweeps.items():
        report(name, sizes, timed[name], [measure_memory(*scene(size)) for size in sizes])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
