from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from gamdtp.model import GAMDTPModule
from gamdtp.optim import parameter_groups, warmup_cosine, warmup_cosine_over_time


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


def scheduled_rates(module: GAMDTPModule, steps: int) -> tuple[str, list[float]]:
    """The scheduler's interval and the learning rate, as a share of ``lr``, at each of ``steps`` scheduler steps
    of ``module.configure_optimizers()`` (``module.trainer`` set by the caller)."""
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(steps):
        rates.append(optimizer.param_groups[0]["lr"] / module.hparams.lr)
        optimizer.step()
        scheduler.step()
    return config["lr_scheduler"]["interval"], rates


def _rates(module: GAMDTPModule, steps: int) -> tuple[str, list[float]]:
    module.trainer = _TrainerStub()  # type: ignore[assignment]
    return scheduled_rates(module, steps)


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


def test_warmup_cosine_over_time_follows_the_elapsed_share() -> None:
    """The factor depends on the clock alone: 10 % warm-up, then cosine to 0 at the budget."""
    optimizer = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=2.0)
    clock = {"fraction": 0.0}
    scheduler = warmup_cosine_over_time(optimizer, lambda: clock["fraction"], warmup_fraction=0.1)
    expected = {0.0: 1e-3, 0.05: 0.5, 0.1: 1.0, 0.55: 0.5, 1.0: 0.0, 1.7: 0.0}
    for fraction, factor in expected.items():
        clock["fraction"] = fraction
        optimizer.step()
        scheduler.step()
        assert optimizer.param_groups[0]["lr"] == pytest.approx(2.0 * factor, abs=1e-12), fraction
    with pytest.raises(ValueError, match="warmup_fraction"):
        warmup_cosine_over_time(optimizer, lambda: 0.0, warmup_fraction=1.0)


def test_time_schedule_ends_at_the_trainer_budget(tmp_path) -> None:
    """``schedule_interval='time'`` reads Lightning's Timer: the rate at each step is the warm-up +
    cosine factor at the elapsed share of ``max_time`` (fake clock), and it needs a ``max_time``."""
    from lightning.pytorch.callbacks import Timer

    module = GAMDTPModule(
        dataset="interaction", num_historical_steps=4, num_future_steps=6, hidden_dim=16, num_heads=2, num_rep=1,
        mamba_kwargs={"d_state": 4, "head_dim": 8}, warmup_epochs=1, max_epochs=4, schedule_interval="time",
    )  # fmt: skip
    timer = Timer(duration={"seconds": 100})
    clock = {"elapsed": 0.0}
    timer.time_elapsed = lambda stage="train": clock["elapsed"]  # type: ignore[method-assign]
    timer.time_remaining = lambda stage="train": 100.0 - clock["elapsed"]  # type: ignore[method-assign]

    class _Trainer:
        callbacks = [timer]

    module.trainer = _Trainer()  # type: ignore[assignment]
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    assert config["lr_scheduler"]["interval"] == "step"
    for elapsed, factor in ((12.5, 0.5), (25.0, 1.0), (62.5, 0.5), (100.0, 0.0)):
        clock["elapsed"] = elapsed
        optimizer.step()
        scheduler.step()
        assert optimizer.param_groups[0]["lr"] / module.hparams.lr == pytest.approx(factor, abs=1e-12), elapsed
    _Trainer.callbacks = []
    with pytest.raises(ValueError, match="max_time"):
        module.configure_optimizers()


def test_cpu_time_budget_counts_process_time_and_resumes(monkeypatch) -> None:
    """The budget reads ``time.process_time`` (not the wall clock), stops the trainer when spent,
    carries the spent time through a checkpoint, and drives the time schedule."""
    import gamdtp.budget as budget_module
    from gamdtp.budget import CPUTimeBudget, parse_duration

    assert parse_duration("00:00:30:00") == 1800 and parse_duration({"minutes": 2}) == 120 and parse_duration(5) == 5
    with pytest.raises(ValueError, match="DD:HH:MM:SS"):
        parse_duration("30:00")
    clock = {"cpu": 100.0}
    monkeypatch.setattr(budget_module.time, "process_time", lambda: clock["cpu"])

    class _Strategy:
        @staticmethod
        def reduce_boolean_decision(decision: bool, all: bool = True) -> bool:
            return decision

    class _Trainer:
        strategy = _Strategy()
        should_stop = False

    budget = CPUTimeBudget("00:00:01:40")  # 100 s
    trainer = _Trainer()
    budget.on_train_start(trainer, None)
    clock["cpu"] = 160.0
    budget.on_train_batch_end(trainer, None)
    assert budget.fraction() == pytest.approx(0.6) and not trainer.should_stop
    resumed = CPUTimeBudget(100)
    resumed.load_state_dict(budget.state_dict())
    resumed.on_train_start(trainer, None)
    clock["cpu"] = 200.0
    assert resumed.elapsed() == pytest.approx(100.0)
    resumed.on_train_batch_end(trainer, None)
    assert trainer.should_stop

    module = GAMDTPModule(
        dataset="interaction", num_historical_steps=4, num_future_steps=6, hidden_dim=16, num_heads=2, num_rep=1,
        mamba_kwargs={"d_state": 4, "head_dim": 8}, warmup_epochs=0, max_epochs=4, schedule_interval="time",
    )  # fmt: skip

    class _Fit:
        callbacks = [CPUTimeBudget(100)]

    module.trainer = _Fit()  # type: ignore[assignment]
    config = module.configure_optimizers()
    _Fit.callbacks[0].on_train_start(trainer, None)
    clock["cpu"] = 250.0  # 50 s of 100 into the run
    config["optimizer"].step()
    config["lr_scheduler"]["scheduler"].step()
    assert config["optimizer"].param_groups[0]["lr"] / module.hparams.lr == pytest.approx(0.5)
