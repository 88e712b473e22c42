"""benchmarks/error_breakdown.py: the joint / marginal split of the final displacement."""

from __future__ import annotations

import torch

from benchmarks.error_breakdown import joint_and_marginal_fde
from gamdtp.metrics import MinJointFDE


def test_hand_case() -> None:
    """One scene, two agents, two modes, one step: mode 0 misses agent a by 3 m and hits b, mode 1
    misses a by 1 m and b by 4 m. Joint: mode 0 (mean 1.5 < 2.5); marginal: a's best is mode 1."""
    target = torch.zeros(2, 1, 2)
    pred = torch.tensor([[[[3.0, 0.0]], [[1.0, 0.0]]], [[[0.0, 0.0]], [[0.0, 4.0]]]])  # [2, 2, 1, 2]
    joint, marginal, scene_min = joint_and_marginal_fde(
        pred, target, torch.ones(2, 1, dtype=torch.bool), torch.zeros(2, dtype=torch.long)
    )
    assert joint.tolist() == [3.0, 0.0] and marginal.tolist() == [1.0, 0.0] and scene_min.tolist() == [1.5]


def test_against_the_metric_and_a_loop() -> None:
    generator = torch.Generator().manual_seed(0)
    a, k, f = 11, 6, 8
    pred = torch.randn(a, k, f, 2, generator=generator, dtype=torch.float64) * 3
    target = torch.randn(a, f, 2, generator=generator, dtype=torch.float64)
    valid = torch.rand(a, f, generator=generator) > 0.3
    valid[:, 0] = True
    scene = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3, 3])
    joint, marginal, scene_min = joint_and_marginal_fde(pred, target, valid, scene)
    metric = MinJointFDE(max_guesses=k)
    metric.update(pred, target, torch.full((a, k), 1.0 / k, dtype=torch.float64), valid, batch=scene)
    assert torch.allclose(scene_min.mean(), metric.compute().double())
    for s in range(4):
        agents = (scene == s).nonzero().flatten().tolist()
        last = [max(i for i in range(f) if valid[n, i]) for n in agents]
        fde = [[float((pred[n, m, t] - target[n, t]).norm()) for m in range(k)] for n, t in zip(agents, last)]
        means = [sum(row[m] for row in fde) / len(fde) for m in range(k)]
        best = min(range(k), key=means.__getitem__)
        assert abs(scene_min[s] - means[best]) < 1e-12
        for n, row in zip(agents, fde):
            assert abs(joint[n] - row[best]) < 1e-12 and abs(marginal[n] - min(row)) < 1e-12
