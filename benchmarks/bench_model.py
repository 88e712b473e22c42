"""GAMDTP against the HPNet configuration and against its attention-only GAMs.

Three networks, built from the same seed and run on the same batches in this one process, round
robin, so the ratios are meaningful on a loaded machine even where absolute times are not:
``gamdtp`` (gated GAMs, Mamba block, quality score), ``attention_only`` (``fusion="attention"``:
Mamba block and score kept, Table 3 row 3) and ``hpnet`` (``configs/ablation/hpnet.yaml``: attention
in every module, no Mamba block, no score; the baseline of the ratios and of the targets, GAMDTP
<= 1.15x HPNet's training step and peak memory, <= 1.10x its inference). For each
configuration and batch: a **training step** (forward, GAMDTP loss, backward, AdamW step) and an
**inference** forward (``eval``, ``torch.no_grad``); the time is the minimum over the repeats and
the peak memory the resident high-water mark above the resident size before the call; the
repeats run round robin over all cases
(:func:`benchmarks.common.peak_memory_mib`). ``--profile`` prints the top operators of one GAMDTP
training step (``torch.autograd.profiler``) and the modules that call ``aten::mul``.

Scenes: the real samples of ``--dataset`` when ``GAMDTP_SAMPLE_DATA`` is set, generated Argoverse 2
scenes otherwise.

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset av1 --repeats 5
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset interaction --size ep0
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset interaction --size ep0 --breakdown
    python benchmarks/bench_model.py --quick            # generated scenes, small model, 2 repeats
    python benchmarks/bench_model.py --quick --profile
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset interaction --size ep0 --compile
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections import defaultdict
from functools import partial
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import batches, min_time_ms, peak_memory_mib, scenarios  # noqa: E402
from gamdtp.benchmarks import benchmark  # noqa: E402
from gamdtp.compile import compile_mamba_layers  # noqa: E402
from gamdtp.losses import GAMDTPLoss  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402

FULL = {"hidden_dim": 128, "num_heads": 8, "num_modes": 6, "num_rep": 2}
QUICK = {
    "hidden_dim": 32,
    "num_heads": 4,
    "num_modes": 6,
    "num_rep": 1,
    "history_window": 10,
    "prediction_window": 10,
    "mamba_kwargs": {"d_state": 16, "head_dim": 16},
}
EP0 = {  # the model of configs/interaction_ep0_cpu.yaml
    "hidden_dim": 64,
    "num_heads": 4,
    "num_modes": 6,
    "num_rep": 1,
    "lane_radius": 30.0,
    "agent_radius": 30.0,
    "history_window": 10,
    "prediction_window": 10,
    "gam_residual": "single",
    "mode_anchor_std": 2.0,
    "mamba_kwargs": {"d_state": 16, "head_dim": 16, "expand": 2},
}
SIZES = {"full": FULL, "quick": QUICK, "ep0": EP0}
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "gamdtp": {"fusion": "gate"},
    "attention_only": {"fusion": "attention"},
    "hpnet": {"fusion": "attention", "num_mamba_layers": 0, "use_score": False},
}
BREAKDOWN: dict[str, dict[str, Any]] = {  # HPNet plus one of GAMDTP's three additions
    "gam_mamba_only": {"fusion": "gate", "num_mamba_layers": 0, "use_score": False},
    "block_only": {"fusion": "attention", "use_score": False},
    "score_only": {"fusion": "attention", "num_mamba_layers": 0},
}
TARGETS = {"train": 1.15, "infer": 1.10, "memory": 1.15}  # GAMDTP / HPNet


def build(
    overrides: dict[str, Any], config: dict[str, Any], h: int, f: int, seed: int
) -> tuple[GAMDTP, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    net = GAMDTP(GAMDTPConfig(**config, num_historical_steps=h, num_future_steps=f, **overrides))
    return net, torch.optim.AdamW(net.parameters(), lr=1e-4)


def train_step(net: GAMDTP, optimizer: torch.optim.Optimizer, loss_fn: GAMDTPLoss, batch) -> float:
    net.train()
    agent = batch["agent"]
    out = net(batch)
    loss = loss_fn(out, agent.target, agent.target_mask, agent.predict_mask, agent.batch).total
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def inference(net: GAMDTP, batch) -> None:
    net.eval()
    with torch.no_grad():
        net(batch)


def profile(net: GAMDTP, optimizer: torch.optim.Optimizer, loss_fn: GAMDTPLoss, batch, top: int) -> None:
    from torch.autograd import profiler

    train_step(net, optimizer, loss_fn, batch)
    with profiler.profile(with_stack=True) as prof:
        train_step(net, optimizer, loss_fn, batch)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
    callers: dict[str, float] = defaultdict(float)
    for event in prof.function_events:
        if event.name in ("aten::mul", "aten::mul_"):
            frames = [s for s in event.stack if "/gamdtp/" in s or "/torch_geometric/" in s]
            callers[frames[0] if frames else "<outside gamdtp>"] += event.self_cpu_time_total / 1e3
    print("aten::mul self time by innermost gamdtp / PyG caller (ms):")
    for caller, ms in sorted(callers.items(), key=lambda item: -item[1])[:top]:
        print(f"  {ms:9.1f}  {caller}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="av1", choices=["av1", "av2", "interaction"])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="small model, 2 scenes, 2 repeats")
    parser.add_argument(
        "--size", choices=sorted(SIZES), default="full", help="model size (full: D 128, ep0: the recipe)"
    )
    parser.add_argument("--profile", action="store_true", help="print an operator profile of one GAMDTP step")
    parser.add_argument(
        "--breakdown",
        action="store_true",
        help="also HPNet plus each of GAMDTP's additions alone (GAM Mamba, block, score)",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also GAMDTP with its Mamba2 layers torch.compile'd (gamdtp.compile; prints the warm-up time)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = QUICK if args.quick else SIZES[args.size]
    count, repeats = (2, 2) if args.quick else (args.scenes, args.repeats)
    raws, source = scenarios(args.dataset, count)
    h, f = raws[0].num_historical_steps, raws[0].num_future_steps
    data = batches(raws, args.batch_size)
    num_scenes = len(raws)
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, {args.threads} thread(s)")
    print(f"scenes: {num_scenes} {source}, H={h}, F={f}, batch size {args.batch_size}; model {config}")
    loss_fn = GAMDTPLoss(joint=benchmark(raws[0].dataset).joint)
    configurations = {**CONFIGURATIONS, **(BREAKDOWN if args.breakdown else {})}
    models = {name: build(overrides, config, h, f, seed=0) for name, overrides in configurations.items()}
    if args.compile:
        models["gamdtp_compiled"] = build(CONFIGURATIONS["gamdtp"], config, h, f, seed=0)
        compile_mamba_layers(models["gamdtp_compiled"][0])
        start = time.perf_counter()
        for batch in data:  # the compile: every batch's shapes once, training and inference
            train_step(*models["gamdtp_compiled"], loss_fn, batch)
            inference(models["gamdtp_compiled"][0], batch)
        print(f"gamdtp_compiled warm-up (compile) over the {len(data)} batches: {time.perf_counter() - start:.1f} s")
    if args.profile:
        profile(*models["gamdtp"], loss_fn, data[0], top=25)
        return 0
    for net, optimizer in models.values():  # warm-up (allocator, lazy inits)
        train_step(net, optimizer, loss_fn, data[0])
        inference(net, data[0])
    cases = {}
    for i, batch in enumerate(data):
        for fusion, (net, optimizer) in models.items():
            cases[fusion, "train", i] = partial(train_step, net, optimizer, loss_fn, batch)
            cases[fusion, "infer", i] = partial(inference, net, batch)
    best: dict[tuple[str, str, int], float] = defaultdict(lambda: float("inf"))
    for _ in range(repeats):  # round robin, so that a change of the machine's load hits every case alike
        for key, case in cases.items():
            best[key] = min(best[key], min_time_ms(case, 1))
    time_ms: dict[tuple[str, str], float] = defaultdict(float)
    memory: dict[tuple[str, str], float] = defaultdict(float)
    for (fusion, mode, _), value in best.items():
        time_ms[fusion, mode] += value
    for (fusion, mode, _), case in cases.items():  # memory after all timings (benchmarks.common.peak_memory_mib)
        memory[fusion, mode] = max(memory[fusion, mode], peak_memory_mib(case))
    params = {name: sum(p.numel() for p in net.parameters()) for name, (net, _) in models.items()}
    print("parameters: " + ", ".join(f"{name} {count:,}" for name, count in params.items()))
    print(f"{'mode':<6} {'config':<15} {'scenes/s':>9} {'peak MiB':>9} {'time / hpnet':>13} {'memory / hpnet':>15}")
    for mode in ("train", "infer"):
        for name in models:
            t = time_ms[name, mode] / time_ms["hpnet", mode]
            m = memory[name, mode] / max(memory["hpnet", mode], 1e-9)
            rate = 1e3 * num_scenes / time_ms[name, mode]
            print(f"{mode:<6} {name:<15} {rate:9.2f} {memory[name, mode]:9.1f} {t:12.2f}x {m:14.2f}x")
    for mode in ("train", "infer"):
        t = time_ms["gamdtp", mode] / time_ms["hpnet", mode]
        m = memory["gamdtp", mode] / max(memory["hpnet", mode], 1e-9)
        verdict = "ok" if t <= TARGETS[mode] else f"ABOVE the {TARGETS[mode]}x target"
        memory_verdict = "ok" if m <= TARGETS["memory"] else f"ABOVE the {TARGETS['memory']}x target"
        print(f"{mode}: GAMDTP / HPNet time {t:.2f}x ({verdict}), peak memory {m:.2f}x ({memory_verdict})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
