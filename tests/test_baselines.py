"""Physics baselines against hand-computed extrapolations, and the evaluator's agent selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from raw_scenarios import random_raw
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.transforms import TargetBuilder
from gamdtp.baselines import ConstantAcceleration, ConstantVelocity
from gamdtp.evaluation import Evaluator, evaluated_agents

H, F = 5, 4


def _scene(seed: int):
    data = TargetBuilder(1)(build_graph(random_raw(seed, H, F)))
    return data


def test_constant_velocity_by_hand() -> None:
    data = _scene(1)
    agent = data["agent"]
    model = ConstantVelocity(dataset="av2", num_historical_steps=H, num_future_steps=F, dt=0.5)
    trajectories, probabilities = model.forecast(data)
    assert trajectories.shape == (agent.num_nodes, 1, F, 2) and probabilities.shape == (agent.num_nodes, 1)
    for n in range(agent.num_nodes):
        for f in range(F):
            expected = agent.position[n, H - 1] + 0.5 * (f + 1) * agent.velocity[n, H - 1]
            if not agent.visible_mask[n, H - 1]:
                expected = torch.zeros(2)
            torch.testing.assert_close(trajectories[n, 0, f], expected)


def test_heading_variant_moves_along_the_heading_at_the_speed() -> None:
    data = _scene(2)
    agent = data["agent"]
    model = ConstantVelocity(num_historical_steps=H, num_future_steps=F, velocity="heading")
    trajectories, _ = model.forecast(data)
    n = int(agent.visible_mask[:, H - 1].nonzero()[0])
    step = trajectories[n, 0, 1] - trajectories[n, 0, 0]
    speed = float(agent.velocity[n, H - 1].norm())
    heading = float(agent.heading[n, H - 1])
    torch.testing.assert_close(step, 0.1 * speed * torch.tensor([math.cos(heading), math.sin(heading)]))


def test_constant_acceleration_by_hand() -> None:
    data = _scene(3)
    agent = data["agent"]
    model = ConstantAcceleration(num_historical_steps=H, num_future_steps=F, window=2, dt=0.1)
    trajectories, _ = model.forecast(data)
    for n in agent.visible_mask[:, H - 1].nonzero().flatten().tolist():
        v = agent.velocity[n, H - 1].double()
        a = (v - agent.velocity[n, H - 3].double()) / 0.2 * float(agent.visible_mask[n, H - 3])
        for f in range(F):
            tau = 0.1 * (f + 1)
            expected = agent.position[n, H - 1].double() + tau * v + 0.5 * tau**2 * a
            torch.testing.assert_close(trajectories[n, 0, f].double(), expected, rtol=1e-5, atol=1e-4)


def test_heading_acceleration_stops_instead_of_reversing() -> None:
    data = _scene(4)
    agent = data["agent"]
    n = int(agent.visible_mask[:, H - 1].nonzero()[0])
    agent.visible_mask[n, H - 2] = True
    agent.velocity[n, H - 1] = torch.tensor([1.0, 0.0])
    agent.velocity[n, H - 2] = torch.tensor([3.0, 0.0])  # decelerating at 20 m/s^2: stops after 0.05 s
    agent.heading[n, H - 1] = 0.0
    model = ConstantAcceleration(num_historical_steps=H, num_future_steps=F, window=1, velocity="heading")
    trajectories, _ = model.forecast(data)
    travelled = trajectories[n, 0, :, 0] - agent.position[n, H - 1, 0]
    torch.testing.assert_close(travelled, torch.full((F,), 1.0 * 0.05 - 0.5 * 20.0 * 0.05**2))


def test_evaluator_scores_focal_agents_and_matches_direct_fde() -> None:
    graphs = [_scene(s) for s in (5, 6, 7)]
    batch = Batch.from_data_list(graphs)
    model = ConstantVelocity(dataset="av2", num_historical_steps=H, num_future_steps=F)
    trajectories, probabilities = model.forecast(batch)
    evaluator = Evaluator("av2", "val")
    count = evaluator.update(batch, trajectories, probabilities)
    rows = evaluated_agents(batch, "av2").nonzero().flatten()
    assert count == len(rows) and bool(batch["agent"].focal_mask[rows].all())
    errors = []
    for n in rows.tolist():
        valid = batch["agent"].target_mask[n, H - 1].nonzero().flatten()
        last = int(valid.max())
        errors.append(float((trajectories[n, 0, last] - batch["agent"].target[n, H - 1, last]).norm()))
    assert float(evaluator.compute()["val_minFDE"]) == pytest.approx(np.mean(errors), rel=1e-5)


def test_baselines_refuse_to_fit() -> None:
    with pytest.raises(RuntimeError, match="no parameters to fit"):
        ConstantVelocity().configure_optimizers()
