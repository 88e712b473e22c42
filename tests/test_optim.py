from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from gamdtp.model import GAMDTPModule
from gamdtp.optim import parameter_groups, warmup_cosine


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embedding = nn.Embedding(4, 3)
        self.linear = nn.Linear(3, 5)
        self.norm = nn.LayerNorm(5)
        self.special = nn.Parameter(torch.ones(2, 2))
        self.special._no_weight_decay = True  # type: ignore[attr-defined]
        self.frozen = nn.Parameter(torch.ones(2, 2), requires_grad=False)


def test_parameter_groups_split_decay_and_no_decay() -> None:
    model = _Toy()
    decay, no_decay = parameter_groups(model, weight_decay=0.1)
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    not_decayed = {names[id(p)] for p in no_decay["params"]}
    assert decayed == {"linear.weight"}
    assert not_decayed == {"embedding.weight", "linear.bias", "norm.weight", "norm.bias", "special"}
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0


def test_warmup_cosine_matches_hand_values() -> None:
    optimizer = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=1.0)
    scheduler = warmup_cosine(optimizer, warmup_steps=4, total_steps=12)
    rates = []
    for _ in range(13):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    expected = [0.25, 0.5, 0.75, 1.0] + [0.5 * (1 + math.cos(math.pi * i / 8)) for i in range(9)]
    assert rates == pytest.approx(expected)


def test_warmup_cosine_rejects_bad_lengths() -> None:
    optimizer = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=1.0)
    with pytest.raises(ValueError):
        warmup_cosine(optimizer, warmup_steps=1, total_steps=0)


class _TrainerStub:
    """What :meth:`GAMDTPModule.configure_optimizers` reads from the trainer."""

    estimated_stepping_batches = 40
    num_training_batches = 10
    accumulate_grad_batches = 2


def _rates(module: GAMDTPModule, steps: int) -> tuple[str, list[float]]:
    module.trainer = _TrainerStub()  # type: ignore[assignment]
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(steps):
        rates.append(optimizer.param_groups[0]["lr"] / module.hparams.lr)
        optimizer.step()
        scheduler.step()
    return config["lr_scheduler"]["interval"], rates


@pytest.mark.parametrize("interval", ["epoch", "step"])
def test_module_schedule_lengths_are_epochs_in_either_interval(interval: str) -> None:
    """``warmup_epochs=1.2, max_epochs=3``: per epoch, rounded to 1 and 3 epochs; per step, with 5
    optimiser steps an epoch (10 batches, 2 accumulated), 6 warm-up steps of 15."""
    module = GAMDTPModule(
        dataset="interaction", num_historical_steps=4, num_future_steps=6, hidden_dim=16, num_heads=2, num_rep=1,
        mamba_kwargs={"d_state": 4, "head_dim": 8},
        warmup_epochs=1.2, max_epochs=3, schedule_interval=interval,
    )  # fmt: skip
    got, rates = _rates(module, 16)
    warmup, total = (1, 3) if interval == "epoch" else (6, 15)
    cosine = [0.5 * (1 + math.cos(math.pi * min(1, i / (total - warmup)))) for i in range(16 - warmup)]
    expected = [(i + 1) / warmup for i in range(warmup)] + cosine
    assert got == interval and rates == pytest.approx(expected)


def test_module_rejects_an_unknown_schedule_interval() -> None:
    with pytest.raises(ValueError, match="schedule_interval"):
        GAMDTPModule(dataset="interaction", schedule_interval="batch")
