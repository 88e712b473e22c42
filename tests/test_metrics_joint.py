"""Joint INTERACTION metrics against per-scene loops written from the README, and hand-built scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics import MetricCollection

from gamdtp.metrics import (
    ConsistentMinJointMR,
    CrossCollisionRate,
    EgoCollisionRate,
    MinJointADE,
    MinJointFDE,
    MinJointMR,
    longitudinal_threshold,
)
from gamdtp.metrics.collision import pair_collisions, scene_pairs


# ----------------------------------------------------------------------------- numpy oracles
def _official_circles(x, y, length, width, yaw):
    """The official ``return_circle_list`` re-typed: x, y, yaw scalars -> list of (x, y) centres."""
    d = (length - width) / 2
    c1 = (x - d * np.cos(yaw), y - d * np.sin(yaw))
    c2 = (x + d * np.cos(yaw), y + d * np.sin(yaw))
    if length < 4.0:
        return [c1, c2]
    if length < 8.0:
        return [(x, y), c1, c2]
    c3 = (x - d * np.cos(yaw) / 2, y - d * np.sin(yaw) / 2)
    c4 = (x + d * np.cos(yaw) / 2, y + d * np.sin(yaw) / 2)
    return [(x, y), c1, c2, c3, c4]


def _official_collide(pos_a, yaw_a, size_a, pos_b, yaw_b, size_b) -> bool:
    pos_a, pos_b = [float(v) for v in pos_a], [float(v) for v in pos_b]
    yaw_a, yaw_b = float(yaw_a), float(yaw_b)
    size_a, size_b = tuple(map(float, size_a)), tuple(map(float, size_b))
    threshold = (size_a[1] + size_b[1]) / np.sqrt(3.8)
    for ca in _official_circles(pos_a[0], pos_a[1], size_a[0], size_a[1], yaw_a):
        for cb in _official_circles(pos_b[0], pos_b[1], size_b[0], size_b[1], yaw_b):
            if math.hypot(ca[0] - cb[0], ca[1] - cb[1]) < threshold:
                return True
    return False


def _lon_threshold(v: float) -> float:
    if v < 1.4:
        return 1.0
    if v <= 11.0:
        return 1.0 + (v - 1.4) / (11.0 - 1.4)
    return 2.0


def _oracle(pred, target, valid, batch, exclude, heading, velocity, yaw, length, width) -> dict[str, list[float]]:
    """Per-scene loops over agents, modes, steps and pairs, straight from the README definitions."""
    out: dict[str, list[float]] = {"ade": [], "fde": [], "mr": [], "ccr": [], "cmr": [], "ecr": []}
    k_modes, steps = pred.shape[1], pred.shape[2]
    for b in sorted(set(batch.tolist())):
        agents = [i for i in range(len(batch)) if batch[i] == b and not exclude[i] and valid[i].any()]
        if not agents:
            continue
        ade_k, fde_k, mr_k, bad_k = [], [], [], []
        for k in range(k_modes):
            errors, finals, misses = [], [], []
            for i in agents:
                last = max(t for t in range(steps) if valid[i, t])
                for t in range(steps):
                    if valid[i, t]:
                        errors.append(float(np.hypot(*(pred[i, k, t] - target[i, t]))))
                finals.append(float(np.hypot(*(pred[i, k, last] - target[i, last]))))
                psi = float(heading[i, last])
                rotation = np.array([[np.cos(psi), np.sin(psi)], [-np.sin(psi), np.cos(psi)]])
                lon, lat = rotation @ (pred[i, k, last] - target[i, last])
                speed = float(np.hypot(*velocity[i, last]))
                misses.append(abs(lat) > 1.0 or abs(lon) > _lon_threshold(speed))
            collided = any(
                valid[i, t]
                and valid[j, t]
                and _official_collide(
                    pred[i, k, t],
                    yaw[i, k, t],
                    (length[i], width[i]),
                    pred[j, k, t],
                    yaw[j, k, t],
                    (length[j], width[j]),
                )
                for ii, i in enumerate(agents)
                for j in agents[ii + 1 :]
                for t in range(steps)
            )
            ade_k.append(np.mean(errors))
            fde_k.append(np.mean(finals))
            mr_k.append(np.mean(misses))
            bad_k.append(collided)
        out["ade"].append(min(ade_k))
        out["fde"].append(min(fde_k))
        out["mr"].append(min(mr_k))
        out["ccr"].append(sum(bad_k) / k_modes)
        free = [m for m, bad in zip(mr_k, bad_k) if not bad]
        out["cmr"].append(min(free) if free else 1.0)
        egos = [e for e in range(len(batch)) if batch[e] == b and exclude[e] and valid[e].any()]
        for e in egos:  # ego ground truth against every counted agent's prediction, in every mode
            hit = [
                any(
                    valid[e, t]
                    and valid[j, t]
                    and _official_collide(
                        target[e, t],
                        heading[e, t],
                        (length[e], width[e]),
                        pred[j, k, t],
                        yaw[j, k, t],
                        (length[j], width[j]),
                    )
                    for j in agents
                    for t in range(steps)
                )
                for k in range(k_modes)
            ]
            out["ecr"].append(float(all(hit)))
    return out


# ----------------------------------------------------------------------------- helpers
def _collection() -> MetricCollection:
    return MetricCollection(
        {
            "ade": MinJointADE(),
            "fde": MinJointFDE(),
            "mr": MinJointMR(),
            "ccr": CrossCollisionRate(),
            "cmr": ConsistentMinJointMR(),
            "ecr": EgoCollisionRate(),
        },
        compute_groups=False,
    )


def _random_scenes(generator: torch.Generator, num_scenes: int = 5, k: int = 6, f: int = 8) -> dict:
    sizes = torch.randint(1, 6, (num_scenes,), generator=generator)
    batch = torch.repeat_interleave(torch.arange(num_scenes), sizes)[
        torch.randperm(int(sizes.sum()), generator=generator)
    ]
    n = batch.numel()
    start = 6.0 * torch.rand(n, 2, generator=generator, dtype=torch.float64)  # crowded: collisions happen
    velocity = 3.0 * torch.randn(n, f, 2, generator=generator, dtype=torch.float64)
    target = start[:, None] + 0.1 * torch.cumsum(velocity, dim=1)  # [N, F, 2]
    pred = target[:, None] + 0.8 * torch.randn(n, k, f, 2, generator=generator, dtype=torch.float64)
    valid = torch.rand(n, f, generator=generator) > 0.2
    valid[0] = False
    exclude = torch.zeros(n, dtype=torch.bool)
    exclude[1] = True
    return {
        "pred": pred,
        "target": torch.where(valid[..., None], target, torch.nan),
        "valid_mask": valid,
        "batch": batch,
        "exclude_mask": exclude,
        "target_heading": math.pi * (2 * torch.rand(n, f, generator=generator, dtype=torch.float64) - 1),
        "target_velocity": velocity,
        "yaw": math.pi * (2 * torch.rand(n, k, f, generator=generator, dtype=torch.float64) - 1),
        "length": torch.tensor([3.5, 4.5, 9.0], dtype=torch.float64)[torch.randint(0, 3, (n,), generator=generator)],
        "width": 1.6 + 0.6 * torch.rand(n, generator=generator, dtype=torch.float64),
    }


def _update(metrics, scenes: dict, prob=None) -> None:
    extra = {key: value for key, value in scenes.items() if key not in ("pred", "target", "valid_mask")}
    metrics.update(scenes["pred"], scenes["target"], prob=prob, valid_mask=scenes["valid_mask"], **extra)


# ----------------------------------------------------------------------------- tests
def test_joint_metrics_equal_per_scene_loops() -> None:
    generator = torch.Generator().manual_seed(5)
    metrics = _collection()
    parts = [_random_scenes(generator) for _ in range(3)]
    expected: dict[str, list[float]] = {}
    for scenes in parts:
        _update(metrics, scenes)
        for name, value in _oracle(
            scenes["pred"].numpy(),
            scenes["target"].numpy(),
            scenes["valid_mask"].numpy(),
            scenes["batch"].numpy(),
            scenes["exclude_mask"].numpy(),
            scenes["target_heading"].numpy(),
            scenes["target_velocity"].numpy(),
            scenes["yaw"].numpy(),
            scenes["length"].numpy(),
            scenes["width"].numpy(),
        ).items():
            expected.setdefault(name, []).extend(value)
    result = metrics.compute()
    oracle = {name: float(np.mean(values)) for name, values in expected.items()}
    assert 0.0 < oracle["ccr"] < 1.0 and 0.0 < oracle["mr"] < 1.0 and len(expected["ecr"]) >= 2
    for name, value in oracle.items():
        assert result[name].item() == pytest.approx(value, rel=1e-12, abs=1e-12), name


def _side_by_side(gap: float, k: int = 6, f: int = 4) -> dict:
    """Two 4.5 m x 2 m cars driving along x, ``gap`` metres apart laterally (centre to centre)."""
    track = torch.stack([torch.arange(f, dtype=torch.float64), torch.zeros(f, dtype=torch.float64)], -1)  # [F, 2]
    target = torch.stack([track, track + torch.tensor([0.0, gap])])  # [2, F, 2]
    return {
        "pred": target[:, None].expand(2, k, f, 2).clone(),
        "target": target,
        "batch": torch.zeros(2, dtype=torch.long),
        "yaw": torch.zeros(2, k, f, dtype=torch.float64),
        "length": torch.full((2,), 4.5, dtype=torch.float64),
        "width": torch.full((2,), 2.0, dtype=torch.float64),
    }


@pytest.mark.parametrize(("gap", "expected"), [(1.5, 1.0), (2.0, 1.0), (2.1, 0.0), (3.0, 0.0)])
def test_side_by_side_cars_collide_only_when_close(gap: float, expected: float) -> None:
    # threshold (2 + 2) / sqrt(3.8) = 2.052 m between the aligned circle centres
    s = _side_by_side(gap)
    ccr = CrossCollisionRate()
    ccr.update(s["pred"], s["target"], batch=s["batch"], yaw=s["yaw"], length=s["length"], width=s["width"])
    assert ccr.compute().item() == expected


def test_collision_rate_counts_modes_and_excludes_the_ego() -> None:
    s = _side_by_side(3.0)
    s["pred"][1, 0, 2, 1] = 1.0  # mode 0, step 2: the second car swerves into the first
    ccr = CrossCollisionRate()
    ccr.update(s["pred"], s["target"], batch=s["batch"], yaw=s["yaw"], length=s["length"], width=s["width"])
    assert ccr.compute().item() == pytest.approx(1 / 6)
    ego = CrossCollisionRate()
    ego.update(
        s["pred"],
        s["target"],
        batch=s["batch"],
        yaw=s["yaw"],
        length=s["length"],
        width=s["width"],
        exclude_mask=torch.tensor([False, True]),
    )
    assert ego.compute().item() == 0.0  # one counted agent left: nothing can collide, scene still counted
    assert int(ego.count) == 1


def test_collision_circles_match_the_official_helper() -> None:
    generator = torch.Generator().manual_seed(2)
    n, k, f = 6, 3, 5
    position = 5.0 * torch.rand(n, k, f, 2, generator=generator, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(n, k, f, generator=generator, dtype=torch.float64)
    sizes = [(3.0, 1.5), (3.9, 1.8), (4.0, 1.8), (6.0, 2.0), (8.0, 2.5), (12.0, 2.5)]
    length, width = torch.tensor(sizes, dtype=torch.float64).T
    pairs = scene_pairs(torch.zeros(n, dtype=torch.long))
    assert pairs.size(1) == n * (n - 1) // 2
    for t in range(f):  # one step at a time, to compare booleans per step
        ours = pair_collisions(position[:, :, t : t + 1], yaw[:, :, t : t + 1], length, width, pairs)  # [P, K]
        for p, (i, j) in enumerate(pairs.T.tolist()):
            for m in range(k):
                official = _official_collide(
                    position[i, m, t].numpy(),
                    float(yaw[i, m, t]),
                    sizes[i],
                    position[j, m, t].numpy(),
                    float(yaw[j, m, t]),
                    sizes[j],
                )
                assert bool(ours[p, m]) == official, (i, j, m, t)


def test_scene_pairs_equal_brute_force() -> None:
    scene = torch.tensor([2, 0, 1, 2, 0, 2, 3, 0])
    pairs = {tuple(sorted(p)) for p in scene_pairs(scene).T.tolist()}
    brute = {(i, j) for i in range(8) for j in range(i + 1, 8) if scene[i] == scene[j]}
    assert pairs == brute and scene_pairs(scene).size(1) == len(brute)


def test_longitudinal_threshold_uses_the_corrected_formula() -> None:
    speed = torch.tensor([0.0, 1.4, 6.2, 11.0, 20.0])
    assert torch.allclose(longitudinal_threshold(speed), torch.tensor([1.0, 1.0, 1.5, 2.0, 2.0]))


def _one_car(offset: tuple[float, float], speed: float, heading: float = math.pi / 2) -> dict:
    """A car heading ``heading`` whose only mode ends ``offset`` (world x, y) away from the truth."""
    target = torch.zeros(1, 2, 2, dtype=torch.float64)
    pred = target[:, None].clone()
    pred[0, 0, -1] = torch.tensor(offset, dtype=torch.float64)
    direction = torch.tensor([math.cos(heading), math.sin(heading)], dtype=torch.float64)
    return {
        "pred": pred,
        "target": target,
        "batch": torch.zeros(1, dtype=torch.long),
        "target_heading": torch.full((1, 2), heading, dtype=torch.float64),
        "target_velocity": (speed * direction).expand(1, 2, 2),
    }


@pytest.mark.parametrize(
    ("offset", "speed", "missed"),
    [
        ((1.2, 0.0), 0.0, True),  # heading +y: an x offset is lateral, 1.2 > 1
        ((0.9, 0.0), 20.0, False),
        ((0.0, 1.2), 0.0, True),  # longitudinal 1.2 > 1 at low speed
        ((0.0, 1.2), 11.0, False),  # ... but within 2 m at 11 m/s
        ((0.0, 1.21), 3.32, True),  # threshold 1 + (3.32 - 1.4) / 9.6 = 1.2
        ((0.0, 1.19), 3.32, False),
        ((-1.19, -1.21), 3.32, True),  # |.| on both axes
    ],
)
def test_miss_rule_in_ground_truth_yaw_frame(offset, speed, missed) -> None:
    car = _one_car(offset, speed)
    mr = MinJointMR()
    mr.update(
        car["pred"],
        car["target"],
        batch=car["batch"],
        target_heading=car["target_heading"],
        target_velocity=car["target_velocity"],
    )
    assert mr.compute().item() == float(missed)


def test_consistent_min_joint_mr_skips_colliding_modes() -> None:
    s = _side_by_side(3.0, k=2)
    s["pred"][1, 0, 1, 1] = 0.5  # mode 0: perfect at the end, but the cars touch at step 1
    s["pred"][1, 1, -1, 1] += 1.5  # mode 1: collision free, car 2 misses laterally (heading +x)
    rule = {
        "target_heading": torch.zeros(2, 4, dtype=torch.float64),
        "target_velocity": torch.zeros(2, 4, 2, dtype=torch.float64),
    }
    args = (s["pred"], s["target"])
    shape = {"batch": s["batch"], "yaw": s["yaw"], "length": s["length"], "width": s["width"]}
    plain, consistent = MinJointMR(), ConsistentMinJointMR()
    plain.update(*args, batch=s["batch"], **rule)
    consistent.update(*args, **shape, **rule)
    assert plain.compute().item() == 0.0
    assert consistent.compute().item() == 0.5
    s["pred"][1, 1, 1, 1] = 0.5  # now both modes collide
    every = ConsistentMinJointMR()
    every.update(*args, **shape, **rule)
    assert every.compute().item() == 1.0


def test_joint_topk_uses_the_scene_mean_probability() -> None:
    s = _side_by_side(3.0, k=3)
    s["pred"][:, 1, :, 0] += 1.0  # mode 1 is worse (error 1 for both cars), mode 0 and 2 are perfect
    prob = torch.tensor([[0.1, 0.8, 0.1], [0.5, 0.2, 0.3]])  # scene means: 0.3, 0.5, 0.2
    top1, top2 = MinJointFDE(max_guesses=1), MinJointFDE(max_guesses=2)
    for metric in (top1, top2):
        metric.update(s["pred"], s["target"], prob, batch=s["batch"])
    assert top1.compute().item() == pytest.approx(1.0) and top2.compute().item() == 0.0


def test_ddp_style_merge_and_reset() -> None:
    generator = torch.Generator().manual_seed(9)
    parts = [_random_scenes(generator) for _ in range(2)]
    rank0, rank1, whole = _collection(), _collection(), _collection()
    _update(rank0, parts[0])
    _update(rank1, parts[1])
    for scenes in parts:
        _update(whole, scenes)
    expected = whole.compute()
    for name in expected:
        rank0[name].merge_state(rank1[name])
        assert rank0[name].compute().item() == pytest.approx(expected[name].item(), rel=1e-12), name
    whole.reset()
    _update(whole, parts[0])
    fresh = _collection()
    _update(fresh, parts[0])
    for name, value in fresh.compute().items():
        assert whole[name].compute().item() == pytest.approx(value.item(), nan_ok=True)


def test_bad_joint_inputs_are_named() -> None:
    s = _side_by_side(3.0)
    with pytest.raises(ValueError, match="batch"):
        MinJointADE().update(s["pred"], s["target"], batch=torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="yaw"):
        CrossCollisionRate().update(
            s["pred"], s["target"], batch=s["batch"], yaw=s["yaw"][:, :, :1], length=s["length"], width=s["width"]
        )
    with pytest.raises(ValueError, match="finite length"):
        CrossCollisionRate().update(
            s["pred"],
            s["target"],
            batch=s["batch"],
            yaw=s["yaw"],
            length=torch.tensor([4.5, float("nan")]),
            width=s["width"],
        )
    with pytest.raises(ValueError, match="target_heading"):
        MinJointMR().update(
            s["pred"],
            s["target"],
            batch=s["batch"],
            target_heading=torch.zeros(2),
            target_velocity=torch.zeros(2, 4, 2),
        )


def test_complete_scenes_equal_av2_world_metrics() -> None:
    av2_metrics = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    generator = torch.Generator().manual_seed(4)
    scenes = _random_scenes(generator)
    pred, batch = scenes["pred"], scenes["batch"]
    target = torch.cumsum(torch.randn(len(batch), 8, 2, generator=generator, dtype=torch.float64), 1)  # all valid
    ade, fde = MinJointADE(), MinJointFDE()
    for metric in (ade, fde):
        metric.update(pred, target, batch=batch)
    worlds = [(pred[batch == b].numpy(), target[batch == b].numpy()) for b in batch.unique()]
    expected_ade = np.mean([av2_metrics.compute_world_ade(p, t).min() for p, t in worlds])
    expected_fde = np.mean([av2_metrics.compute_world_fde(p, t).min() for p, t in worlds])
    assert ade.compute().item() == pytest.approx(expected_ade, rel=1e-12)
    assert fde.compute().item() == pytest.approx(expected_fde, rel=1e-12)


def test_ego_collision_rate_needs_a_collision_in_every_mode() -> None:
    s = _side_by_side(1.0)  # the ego (row 0) and a car 1 m beside it: every mode collides
    ego = torch.tensor([True, False])
    heading = torch.zeros(2, 4, dtype=torch.float64)
    shape = {"batch": s["batch"], "yaw": s["yaw"], "length": s["length"], "width": s["width"]}
    every = EgoCollisionRate()
    every.update(s["pred"], s["target"], exclude_mask=ego, target_heading=heading, **shape)
    assert every.compute().item() == 1.0
    s["pred"][1, 3, :, 1] += 5.0  # mode 3 keeps clear of the ego
    s["pred"][0] += 100.0  # the ego's own predictions are never used, only its ground truth
    one_free = EgoCollisionRate()
    one_free.update(s["pred"], s["target"], exclude_mask=ego, target_heading=heading, **shape)
    assert one_free.compute().item() == 0.0
    no_ego = EgoCollisionRate()
    no_ego.update(
        s["pred"], s["target"], exclude_mask=torch.zeros(2, dtype=torch.bool), target_heading=heading, **shape
    )
    assert int(no_ego.count) == 0  # a scene without an ego is not counted


def test_batches_without_counted_agents_add_nothing() -> None:
    generator = torch.Generator().manual_seed(8)
    scenes = _random_scenes(generator)
    scenes["valid_mask"] = torch.zeros_like(scenes["valid_mask"])
    metrics = _collection()
    _update(metrics, scenes)
    for name, metric in metrics.items():
        assert int(metric.count) == 0, name
        assert math.isnan(metric.compute().item()), name
