"""GAMDTP against the HPNet configuration and against its attention-only GAMs.

Three networks, built from the same seed and run on the same batches in this one process, round
robin, so the ratios are meaningful on a loaded machine even where absolute times are not:
``gamdtp`` (gated GAMs, Mamba block, quality score), ``attention_only`` (``fusion="attention"``:
Mamba block and score kept, Table 3 row 3) and ``hpnet`` (``configs/ablation/hpnet.yaml``: attention
in every module, no Mamba block, no score; the baseline of the ratios and of the targets, GAMDTP
<= 1.15x HPNet's training step and peak memory, <= 1.10x its inference). For each
configuration and batch: a **training step** (forward, GAMDTP loss, backward, AdamW step) and an
**inference** forward (``eval``, ``torch.no_grad``). The repeats run in rounds, round robin over
all cases, so that every configuration meets a batch seconds after the others; a ratio to HPNet is
computed within each round (the sum over the batches) and reported as the median and range over
the rounds, which a slow or fast minute of a shared machine moves far less than a ratio of separate
minima. The peak memory is the resident high-water mark above the resident size before the call
(:func:`benchmarks.common.peak_memory_mib`); ``kept`` is what a training forward and its loss leave
allocated for the backward (:func:`held_mib`, the profiler's allocation records: exact; the measurement
``gamdtp profile`` reports, :func:`gamdtp.profiling.kept_bytes`).
``--profile`` prints the top operators of one GAMDTP training step (``torch.autograd.profiler``)
and the modules that call ``aten::mul``.

``--floor`` adds two measuring instruments, not models: GAMDTP with every Mamba2 layer cut down to
its input and output projections (``floor_projections``: the two matrix products that any Mamba2
implementation computes for every sequence step, without the convolution, the scan and the norm) and
GAMDTP whose Mamba2 layers return zeros at no cost (``floor_no_mamba``: the gates, the Mamba block's
and the score's plumbing and the sequence layouts alone). Their ratios to HPNet bound from below what
a faster Mamba2 can reach with this model. ``--clock process`` times with the process CPU clock
instead of the wall clock (steadier where other virtual machines share the host). ``--recompute``
adds GAMDTP with ``mamba_kwargs: {recompute: true}`` (every Mamba2 layer recomputes its inside in
the backward instead of keeping it: less training memory for more time).

Scenes: the real samples of ``--dataset`` when ``GAMDTP_SAMPLE_DATA`` is set, generated Argoverse 2
scenes otherwise.

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset av1 --repeats 5
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset interaction --size ep0
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset interaction --size ep0 --breakdown
    python benchmarks/bench_model.py --quick            # generated scenes, small model, 2 repeats
    python benchmarks/bench_model.py --quick --profile
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/bench_model.py --dataset av1 --floor --clock process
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
from statistics import median
from typing import Any

import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import batches, min_time_ms, peak_memory_mib, scenarios  # noqa: E402
from gamdtp.benchmarks import benchmark  # noqa: E402
from gamdtp.compile import compile_mamba_layers  # noqa: E402
from gamdtp.layers.mamba2 import Mamba2  # noqa: E402
from gamdtp.losses import GAMDTPLoss  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402
from gamdtp.profiling import kept_bytes  # noqa: E402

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
MODES = ("train", "infer")


class ProjectionsOnly(nn.Module):
    """A Mamba2 layer's two projections alone, ``out_proj(in_proj(x)[..., :d_inner])`` (the floor)."""

    def __init__(self, mamba: Mamba2) -> None:
        super().__init__()
        self.mamba = mamba

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        out = self.mamba.out_proj(self.mamba.in_proj(x)[..., : self.mamba.d_inner])  # [b, L, D]
        return out if mask is None else out.masked_fill(~mask.unsqueeze(-1), 0.0)


class NoMamba(nn.Module):
    """A Mamba2 stand-in that returns zeros and costs nothing."""

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        return x.new_zeros(x.shape)


def floor(net: GAMDTP, kind: str) -> GAMDTP:
    """``net`` with every Mamba2 layer replaced by :class:`ProjectionsOnly` or :class:`NoMamba`."""
    for module in list(net.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, Mamba2) and not isinstance(module, ProjectionsOnly):
                setattr(module, name, ProjectionsOnly(child) if kind == "projections" else NoMamba())
    return net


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


def held_mib(net: GAMDTP, loss_fn: GAMDTPLoss, batch) -> float:
    """MiB that a training forward and its loss leave allocated for the backward (the activations kept),
    from the profiler's allocation records (:func:`gamdtp.profiling.kept_bytes`, which ``gamdtp profile``
    reports too): exact and free of the allocator's and the kernel's noise."""
    net.train()
    agent = batch["agent"]

    def forward_and_loss() -> tuple[object, Tensor]:
        out = net(batch)
        return out, loss_fn(out, agent.target, agent.target_mask, agent.predict_mask, agent.batch).total

    return kept_bytes(forward_and_loss) / 2**20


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
    parser.add_argument(
        "--floor",
        action="store_true",
        help="also GAMDTP with its Mamba2 layers cut to their projections / to nothing (lower bounds)",
    )
    parser.add_argument(
        "--recompute", action="store_true", help="also GAMDTP with Mamba2 recompute (activation checkpointing)"
    )
    parser.add_argument(
        "--clock", choices=["wall", "process"], default="wall", help="time with the wall or the process CPU clock"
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
    if args.recompute:
        recompute = {**config, "mamba_kwargs": {**config.get("mamba_kwargs", {}), "recompute": True}}
        models["gamdtp_recompute"] = build(CONFIGURATIONS["gamdtp"], recompute, h, f, seed=0)
    if args.floor:
        for kind in ("projections", "no_mamba"):
            net, _ = build(CONFIGURATIONS["gamdtp"], config, h, f, seed=0)
            floor(net, kind)
            models[f"floor_{kind}"] = net, torch.optim.AdamW(net.parameters(), lr=1e-4)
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
        for name, (net, optimizer) in models.items():
            cases[name, "train", i] = partial(train_step, net, optimizer, loss_fn, batch)
            cases[name, "infer", i] = partial(inference, net, batch)
    clock = time.process_time if args.clock == "process" else time.perf_counter
    rounds: list[dict[tuple[str, str], float]] = []
    for _ in range(repeats):  # round robin: every configuration on a batch right after the others
        times: dict[tuple[str, str], float] = defaultdict(float)
        for (name, mode, _), case in cases.items():
            times[name, mode] += min_time_ms(case, 1, clock)
        rounds.append(times)
    memory: dict[tuple[str, str], float] = defaultdict(float)
    for (name, mode, _), case in cases.items():  # memory after all timings (benchmarks.common.peak_memory_mib)
        memory[name, mode] = max(memory[name, mode], peak_memory_mib(case))
    held = {name: max(held_mib(net, loss_fn, batch) for batch in data) for name, (net, _) in models.items()}
    ratios = {  # per round, then the median and range over the rounds
        (name, mode): sorted(r[name, mode] / r["hpnet", mode] for r in rounds) for name in models for mode in MODES
    }
    params = {name: sum(p.numel() for p in net.parameters()) for name, (net, _) in models.items()}
    print("parameters: " + ", ".join(f"{name} {count:,}" for name, count in params.items()))
    print(
        f"times: the {args.clock} clock; time / hpnet is the median (and range) over {repeats} rounds of the"
        " ratio within a round; scenes/s from the fastest round"
    )
    print(
        f"{'mode':<6} {'config':<17} {'scenes/s':>9} {'peak MiB':>9} {'time / hpnet':>13} {'(range)':>13}"
        f" {'memory / hpnet':>15} {'kept MiB':>9} {'kept / hpnet':>13}"
    )
    for mode in MODES:
        for name in models:
            spread = ratios[name, mode]
            m = memory[name, mode] / max(memory["hpnet", mode], 1e-9)
            rate = 1e3 * num_scenes / min(r[name, mode] for r in rounds)
            kept = f" {held[name]:9.1f} {held[name] / held['hpnet']:12.2f}x" if mode == "train" else ""
            print(
                f"{mode:<6} {name:<17} {rate:9.2f} {memory[name, mode]:9.1f} {median(spread):12.2f}x"
                f" {spread[0]:5.2f}-{spread[-1]:.2f}x {m:14.2f}x{kept}"
            )
    for mode in MODES:
        t = median(ratios["gamdtp", mode])
        m = memory["gamdtp", mode] / max(memory["hpnet", mode], 1e-9)
        verdict = "ok" if t <= TARGETS[mode] else f"ABOVE the {TARGETS[mode]}x target"
        memory_verdict = "ok" if m <= TARGETS["memory"] else f"ABOVE the {TARGETS['memory']}x target"
        print(f"{mode}: GAMDTP / HPNet time {t:.2f}x ({verdict}), peak memory {m:.2f}x ({memory_verdict})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
