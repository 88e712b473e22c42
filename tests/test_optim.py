from __future__ import annotations

import math

import pytest
import torch
from torch import nn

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
