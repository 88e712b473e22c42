"""trajectory_yaw: exact tangents on arcs, less noise than raw differences, slow-agent fallbacks."""

from __future__ import annotations

import math

import pytest
import torch

from gamdtp.yaw import trajectory_yaw


def _angle_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a - b), torch.cos(a - b)).abs()


def test_smoothed_yaw_is_the_tangent_of_a_circular_arc() -> None:
    radius, step = 30.0, 0.03  # 30 m radius, 0.9 m per step: a car at 9 m/s
    angles = step * torch.arange(1, 31, dtype=torch.float64)  # [F]
    arc = radius * torch.stack([torch.sin(angles), 1 - torch.cos(angles)], -1)  # [F, 2], starts along +x
    yaw = trajectory_yaw(arc, start_position=torch.zeros(2, dtype=torch.float64))
    interior = slice(2, 27)  # the chord is centred there
    assert torch.allclose(yaw[interior], angles[interior], atol=1e-9)
    assert _angle_error(yaw, angles).max() < 2 * step  # ends: one-sided chords, off by less than 2 steps of turning


def test_diff_yaw_is_the_direction_of_each_step() -> None:
    points = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert torch.allclose(
        trajectory_yaw(points, mode="diff", start_position=torch.zeros(2)), torch.tensor([0.0, math.pi / 2, math.pi])
    )
    assert torch.allclose(trajectory_yaw(points, mode="diff"), torch.tensor([math.pi / 2, math.pi / 2, math.pi]))


def test_smoothing_reduces_noise_on_a_straight_road() -> None:
    generator = torch.Generator().manual_seed(0)
    heading = 0.7
    direction = torch.tensor([math.cos(heading), math.sin(heading)], dtype=torch.float64)
    clean = 0.8 * torch.arange(1, 31, dtype=torch.float64)[:, None] * direction  # [F, 2] 8 m/s
    noisy = clean + 0.1 * torch.randn(200, 30, 2, generator=generator, dtype=torch.float64)  # [B, F, 2]
    diff = _angle_error(trajectory_yaw(noisy, mode="diff"), torch.tensor(heading)).mean()
    smooth = _angle_error(trajectory_yaw(noisy), torch.tensor(heading)).mean()
    assert smooth < diff / 3


def test_slow_agents_fall_back_to_constant_or_current_heading() -> None:
    generator = torch.Generator().manual_seed(1)
    wiggle = 0.05 * torch.randn(30, 2, generator=generator, dtype=torch.float64)
    parked = torch.tensor([10.0, 5.0], dtype=torch.float64) + 0.01 * wiggle  # travels a few cm in total
    yaw = trajectory_yaw(parked, start_position=torch.tensor([10.0, 5.0]), start_heading=torch.tensor(1.2))
    assert torch.allclose(yaw, torch.full((30,), 1.2, dtype=torch.float64))
    creeping = 0.12 * torch.arange(1, 31, dtype=torch.float64)[:, None] * torch.tensor([0.0, -1.0]) + 0.2 * wiggle
    yaw = trajectory_yaw(creeping, start_position=torch.zeros(2), start_heading=torch.tensor(0.0))
    overall = math.atan2(float(creeping[-1, 1]), float(creeping[-1, 0]))
    assert torch.allclose(yaw, torch.full((30,), overall, dtype=torch.float64))
    never_moves = torch.zeros(2, 5, 2)
    assert torch.equal(trajectory_yaw(never_moves, mode="diff"), torch.zeros(2, 5))


def test_batch_shapes_and_bad_input() -> None:
    trajectory = torch.randn(4, 6, 30, 2).cumsum(-2)
    start = torch.zeros(4, 1, 2)
    assert trajectory_yaw(trajectory, start_position=start, start_heading=torch.zeros(4, 1)).shape == (4, 6, 30)
    with pytest.raises(ValueError, match="F, 2"):
        trajectory_yaw(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="mode"):
        trajectory_yaw(trajectory, mode="spline")


def test_noisy_difference_yaw_creates_false_collisions_smoothed_yaw_does_not() -> None:
    from gamdtp.metrics import CrossCollisionRate

    generator = torch.Generator().manual_seed(3)
    k, f = 6, 30
    lane = 0.4 * torch.arange(1, f + 1, dtype=torch.float64)  # 4 m/s along x
    clean = torch.stack(
        [
            torch.stack([lane, torch.zeros(f, dtype=torch.float64)], -1),
            torch.stack([lane, torch.full((f,), 3.0, dtype=torch.float64)], -1),
        ]
    )  # [2, F, 2] 3 m apart
    pred = clean[:, None] + 0.12 * torch.randn(2, k, f, 2, generator=generator, dtype=torch.float64)  # [2, K, F, 2]
    size = {"length": torch.full((2,), 4.5, dtype=torch.float64), "width": torch.full((2,), 1.8, dtype=torch.float64)}
    rates = {}
    for mode in ("diff", "smoothed"):
        ccr = CrossCollisionRate()
        yaw = trajectory_yaw(pred, mode=mode, start_position=clean[:, None, 0] - torch.tensor([0.4, 0.0]))
        ccr.update(pred, clean, batch=torch.zeros(2, dtype=torch.long), yaw=yaw, **size)
        rates[mode] = ccr.compute().item()
    assert rates["smoothed"] == 0.0 and rates["diff"] > 0.5  # 12 cm of noise on 40 cm steps
