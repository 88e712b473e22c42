"""Single-agent metrics against the official av2 functions, the Argoverse 1 rules and hand cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics import MetricCollection

from gamdtp.metrics import (
    BrierMinADE,
    BrierMinFDE,
    MinADE,
    MinFDE,
    MissRate,
    ProbMinADE,
    ProbMinFDE,
    ProbMissRate,
)

av2_metrics = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")


def _random_batch(n: int, k: int, f: int, generator: torch.Generator, masked: bool = True):
    target = torch.cumsum(torch.randn(n, f, 2, generator=generator, dtype=torch.float64), dim=1)  # [N, F, 2]
    pred = target[:, None] + 3.0 * torch.randn(n, k, f, 2, generator=generator, dtype=torch.float64)
    prob = torch.softmax(torch.randn(n, k, generator=generator, dtype=torch.float64), dim=-1)  # [N, K]
    valid = torch.rand(n, f, generator=generator) > 0.3 if masked else torch.ones(n, f, dtype=torch.bool)
    valid[0] = False  # an agent without any valid step: skipped
    valid[1, :] = False
    valid[1, 3] = True  # an agent with one valid step
    target = torch.where(valid[..., None], target, torch.nan)  # invalid steps are never read
    return pred, target, prob, valid


def _official(pred, target, prob, valid, max_guesses: int) -> dict[str, float]:
    """Per agent: AV1 top-K + renormalisation, av2 per-mode functions on the valid steps, FDE argmin."""
    values: dict[str, list[float]] = {"minADE": [], "minFDE": [], "MR": [], "brier-minFDE": []}
    for i in range(pred.shape[0]):
        steps = valid[i].numpy()
        if not steps.any():
            continue
        p = prob[i].numpy()
        kept = np.argsort([-x for x in p], kind="stable")[:max_guesses]
        p_kept = p[kept] / p[kept].sum()
        forecasts = pred[i].numpy()[kept][:, steps]  # [K', V, 2]
        gt = target[i].numpy()[steps]  # [V, 2]
        fde = av2_metrics.compute_fde(forecasts, gt)
        best = int(np.argmin(fde))
        values["minADE"].append(av2_metrics.compute_ade(forecasts, gt)[best])
        values["minFDE"].append(fde[best])
        values["MR"].append(float(av2_metrics.compute_is_missed_prediction(forecasts, gt)[best]))
        values["brier-minFDE"].append(av2_metrics.compute_brier_fde(forecasts, gt, p_kept)[best])
    return {name: float(np.mean(v)) for name, v in values.items()}


def _collection(max_guesses: int) -> MetricCollection:
    return MetricCollection(
        {
            "minADE": MinADE(max_guesses=max_guesses),
            "minFDE": MinFDE(max_guesses=max_guesses),
            "MR": MissRate(max_guesses=max_guesses),
            "brier-minFDE": BrierMinFDE(max_guesses=max_guesses),
        },
        compute_groups=False,
    )


@pytest.mark.parametrize("max_guesses", [1, 6])
@pytest.mark.parametrize("masked", [False, True])
def test_equals_official_av2_functions_followed_by_fde_selection(max_guesses: int, masked: bool) -> None:
    generator = torch.Generator().manual_seed(7 + max_guesses + masked)
    metrics = _collection(max_guesses)
    batches = [_random_batch(40, 8, 12, generator, masked) for _ in range(3)]
    for pred, target, prob, valid in batches:
        metrics.update(pred, target, prob=prob, valid_mask=valid)
    expected = _official(
        torch.cat([b[0] for b in batches]),
        torch.cat([b[1] for b in batches]),
        torch.cat([b[2] for b in batches]),
        torch.cat([b[3] for b in batches]),
        max_guesses,
    )
    result = metrics.compute()
    assert 0.0 < expected["MR"] < 1.0  # the cases exercise both outcomes
    for name, value in expected.items():
        assert result[name].item() == pytest.approx(value, rel=1e-12, abs=1e-12), name
    assert int(metrics["minFDE"].count) == 3 * 39  # the agent without valid steps is skipped


def _argoverse1_oracle(forecasts, gts, probabilities, max_guesses: int, miss_threshold: float = 2.0) -> dict:
    """``get_displacement_errors_and_miss_rate`` of argoverse-api, re-typed: lists and Python floats."""
    sums = dict.fromkeys(
        ["minADE", "minFDE", "MR", "p-minADE", "p-minFDE", "p-MR", "brier-minADE", "brier-minFDE"], 0.0
    )
    for forecast, gt, probs in zip(forecasts, gts, probabilities):
        kept = min(max_guesses, len(forecast))
        order = np.argsort([-x for x in probs], kind="stable")[:kept]
        pruned = [forecast[i] for i in order]
        pruned_probs = [probs[i] / sum(probs[j] for j in order) for i in order]
        fdes = [float(np.linalg.norm(p[-1] - gt[-1])) for p in pruned]
        best = min(range(kept), key=lambda j: (fdes[j], j))
        ade = float(np.mean(np.linalg.norm(pruned[best] - gt, axis=-1)))
        fde, p = fdes[best], pruned_probs[best]
        penalty = min(-np.log(p), -np.log(0.05))
        sums["minADE"] += ade
        sums["minFDE"] += fde
        sums["MR"] += float(fde > miss_threshold)
        sums["p-minADE"] += ade + penalty
        sums["p-minFDE"] += fde + penalty
        sums["p-MR"] += 1.0 if fde > miss_threshold else 1.0 - p
        sums["brier-minADE"] += ade + (1 - p) ** 2
        sums["brier-minFDE"] += fde + (1 - p) ** 2
    return {name: value / len(forecasts) for name, value in sums.items()}


@pytest.mark.parametrize("max_guesses", [1, 6])
def test_argoverse1_metrics_equal_the_official_algorithm(max_guesses: int) -> None:
    generator = torch.Generator().manual_seed(21 + max_guesses)
    pred, target, prob, _ = _random_batch(60, 9, 30, generator, masked=False)
    prob = torch.softmax(3 * torch.randn(60, 9, generator=generator, dtype=torch.float64), -1)  # many p < 0.05
    expected = _argoverse1_oracle(list(pred[2:].numpy()), list(target[2:].numpy()), prob[2:].tolist(), max_guesses)
    metrics = MetricCollection(
        {
            "minADE": MinADE(max_guesses),
            "minFDE": MinFDE(max_guesses),
            "MR": MissRate(max_guesses),
            "p-minADE": ProbMinADE(max_guesses),
            "p-minFDE": ProbMinFDE(max_guesses),
            "p-MR": ProbMissRate(max_guesses),
            "brier-minADE": BrierMinADE(max_guesses),
            "brier-minFDE": BrierMinFDE(max_guesses),
        },
        compute_groups=False,
    )
    metrics.update(pred[2:], target[2:], prob=prob[2:])
    result = metrics.compute()
    for name, value in expected.items():
        assert result[name].item() == pytest.approx(value, rel=1e-12), name


def test_worked_example_fde_selected_ade() -> None:
    gt = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    mode_1 = gt + torch.tensor([0.0, 1.0])
    mode_2 = gt + torch.tensor([0.0, 3.0])
    mode_2[-1] = torch.tensor([2.0, 0.5])
    pred, prob = torch.stack([mode_1, mode_2])[None], torch.tensor([[0.7, 0.3]])
    results = {}
    for name, metric in {
        "ade": MinADE(),
        "ade_by_ade": MinADE(min_criterion="ADE"),
        "fde": MinFDE(),
        "brier": BrierMinFDE(),
        "mr": MissRate(),
    }.items():
        metric.update(pred, gt[None], prob)
        results[name] = metric.compute().item()
    assert results["ade"] == pytest.approx((3.0 + 3.0 + 0.5) / 3)
    assert results["ade_by_ade"] == pytest.approx(1.0)
    assert results["fde"] == pytest.approx(0.5)
    assert results["brier"] == pytest.approx(0.5 + 0.7**2)
    assert results["mr"] == 0.0


def _fan(finals: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """One agent, ground truth at the origin; mode k ends at (finals[k], 0)."""
    pred = torch.zeros(1, len(finals), 2, 2)
    pred[0, :, 1, 0] = torch.tensor(finals)
    return pred, torch.zeros(1, 2, 2)


def test_argoverse1_topk_pruning_and_renormalisation() -> None:
    # the closest mode (error 0.1) is the least probable: pruned by K=6, kept by K=8
    pred, target = _fan([5.0, 4.0, 3.0, 2.5, 2.2, 1.0, 0.5, 0.1])
    prob = torch.tensor([[0.30, 0.25, 0.15, 0.10, 0.08, 0.06, 0.04, 0.02]])
    for k, fde, p_best in [(8, 0.1, 0.02), (6, 1.0, 0.06 / 0.94), (1, 5.0, 1.0)]:
        brier, mr = BrierMinFDE(max_guesses=k), MissRate(max_guesses=k)
        brier.update(pred, target, prob)
        mr.update(pred, target, prob)
        assert brier.compute().item() == pytest.approx(fde + (1 - p_best) ** 2), k
        assert mr.compute().item() == float(fde > 2.0), k


def test_topk_ties_keep_input_order_and_no_prob_keeps_first_modes() -> None:
    pred, target = _fan([3.0, 0.5, 0.2])
    tie = torch.tensor([[0.4, 0.3, 0.3]])  # modes 1 and 2 tie for the second place
    metric = MinFDE(max_guesses=2)
    metric.update(pred, target, tie)
    assert metric.compute().item() == pytest.approx(0.5)  # stable sort keeps mode 1, drops mode 2
    metric = MinFDE(max_guesses=2)
    metric.update(pred, target)
    assert metric.compute().item() == pytest.approx(0.5)


def test_final_step_is_last_valid_step() -> None:
    target = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    pred = target[:, None].clone()
    pred[0, 0, 2] += torch.tensor([0.0, 3.0])  # error 3 at step 2, the last valid step
    pred[0, 0, 3] += torch.tensor([0.0, 9.0])  # error at an invalid step: ignored
    valid = torch.tensor([[True, False, True, False]])
    fde, ade, mr = MinFDE(), MinADE(), MissRate()
    for metric in (fde, ade, mr):
        metric.update(pred, target, valid_mask=valid)
    assert fde.compute().item() == pytest.approx(3.0)
    assert ade.compute().item() == pytest.approx(1.5)
    assert mr.compute().item() == 1.0


def test_compute_groups_false_keeps_equal_looking_metrics_apart() -> None:
    # after the first batch (no misses) MR2 and MR5 have equal states; the second batch separates them
    pred1, target = _fan([1.0])
    pred2, _ = _fan([3.0])
    collection = MetricCollection(
        {"MR2": MissRate(miss_threshold=2.0), "MR5": MissRate(miss_threshold=5.0)}, compute_groups=False
    )
    collection.update(pred1, target)
    collection.update(pred2, target)
    result = collection.compute()
    assert result["MR2"].item() == 0.5 and result["MR5"].item() == 0.0


def test_reset_compute_cycle() -> None:
    generator = torch.Generator().manual_seed(3)
    first, second = _random_batch(10, 6, 5, generator), _random_batch(10, 6, 5, generator)
    metric = BrierMinFDE()
    metric.update(*first[:2], first[2], first[3])
    metric.compute()
    metric.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert math.isnan(metric.compute().item())
    metric.update(*second[:2], second[2], second[3])
    fresh = BrierMinFDE()
    fresh.update(*second[:2], second[2], second[3])
    assert metric.compute().item() == fresh.compute().item()


@pytest.mark.parametrize("cls", [MinADE, MinFDE, MissRate, BrierMinFDE])
def test_ddp_style_merge_equals_one_metric_over_all_data(cls) -> None:
    generator = torch.Generator().manual_seed(11)
    parts = [_random_batch(15, 6, 8, generator) for _ in range(2)]
    rank0, rank1, whole = cls(), cls(), cls()
    rank0.update(parts[0][0], parts[0][1], parts[0][2], parts[0][3])
    rank1.update(parts[1][0], parts[1][1], parts[1][2], parts[1][3])
    for pred, target, prob, valid in parts:
        whole.update(pred, target, prob, valid)
    summed = (rank0.sum + rank1.sum) / (rank0.count + rank1.count)  # what dist_reduce_fx="sum" computes
    rank0.merge_state(rank1)
    assert rank0.compute().item() == pytest.approx(whole.compute().item(), rel=1e-12)
    assert summed.item() == pytest.approx(whole.compute().item(), rel=1e-12)
    assert rank0.sum.dtype == torch.float64 and rank0.count.dtype == torch.int64


def test_bad_inputs_are_named() -> None:
    pred, target = _fan([1.0, 2.0])
    with pytest.raises(ValueError, match="target"):
        MinFDE().update(pred, target[:, :1])
    with pytest.raises(ValueError, match="prob"):
        MinFDE().update(pred, target, torch.ones(1, 3))
    with pytest.raises(ValueError, match="valid_mask"):
        MinFDE().update(pred, target, valid_mask=torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="needs prob"):
        BrierMinFDE().update(pred, target)
    with pytest.raises(ValueError, match="max_guesses"):
        MinFDE(max_guesses=0)
