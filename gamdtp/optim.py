"""Optimiser set-up shared by every GAMDTP model: AdamW parameter groups and the warm-up + cosine schedule."""

from __future__ import annotations

import math
from collections.abc import Callable

from torch import nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

_NO_DECAY_MODULES = (
    nn.LayerNorm,
    nn.GroupNorm,
    nn.BatchNorm1d,
    nn.BatchNorm2d,
    nn.Embedding,
)


def parameter_groups(module: nn.Module, weight_decay: float) -> list[dict[str, object]]:
    """Split ``module``'s trainable parameters into a decayed and a non-decayed AdamW group.

    No weight decay on biases, on every normalisation layer (including gated RMSNorm weights), on
    embeddings, and on parameters marked ``_no_weight_decay = True`` (Mamba2's ``A_log``, ``D`` and
    ``dt_bias``). Every trainable parameter lands in exactly one group.
    """
    decay: dict[str, nn.Parameter] = {}
    no_decay: dict[str, nn.Parameter] = {}
    for module_name, child in module.named_modules():
        is_norm_like = isinstance(child, _NO_DECAY_MODULES) or "norm" in type(child).__name__.lower()
        for name, parameter in child.named_parameters(recurse=False):
            if not parameter.requires_grad:
                continue
            full_name = f"{module_name}.{name}" if module_name else name
            if (
                name.endswith("bias")
                or is_norm_like
                or getattr(parameter, "_no_weight_decay", False)
                or parameter.ndim < 2
            ):
                no_decay[full_name] = parameter
            else:
                decay[full_name] = parameter
    return [
        {"params": list(decay.values()), "weight_decay": weight_decay},
        {"params": list(no_decay.values()), "weight_decay": 0.0},
    ]


def cosine_decay(fraction: float, min_ratio: float = 0.0) -> float:
    """The cosine factor from 1 at ``fraction = 0`` to ``min_ratio`` at ``fraction >= 1``."""
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, max(0.0, fraction))))


def warmup_cosine(optimizer: Optimizer, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> LambdaLR:
    """Linear warm-up from ``1/warmup_steps`` of the base rate to the base rate, then a cosine decay
    to ``min_ratio`` of it at ``total_steps``. Steps are whatever the caller steps it by (epochs or batches).
    """
    if total_steps < 1 or warmup_steps < 0:
        raise ValueError(f"need total_steps >= 1 and warmup_steps >= 0, got {total_steps}, {warmup_steps}")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        return cosine_decay((step - warmup_steps) / max(1, total_steps - warmup_steps), min_ratio)

    return LambdaLR(optimizer, factor)


def warmup_cosine_over_time(
    optimizer: Optimizer, elapsed_fraction: Callable[[], float], warmup_fraction: float, min_ratio: float = 0.0
) -> LambdaLR:
    """The warm-up + cosine shape over a **time budget**: at every scheduler step the factor is read at
    ``elapsed_fraction()`` (0 at the start of training, 1 when the budget is spent), with the first
    ``warmup_fraction`` of the budget a linear warm-up (from 0.1 % of the base rate). Runs of different
    speeds under one budget each end their schedule when their budget ends, whatever their step rate.
    """
    if not 0.0 <= warmup_fraction < 1.0:
        raise ValueError(f"warmup_fraction must be in [0, 1), got {warmup_fraction}")

    def factor(_step: int) -> float:
        fraction = min(1.0, max(0.0, elapsed_fraction()))
        if fraction < warmup_fraction:
            return max(fraction / warmup_fraction, 1e-3)
        return cosine_decay((fraction - warmup_fraction) / (1.0 - warmup_fraction), min_ratio)

    return LambdaLR(optimizer, factor)
