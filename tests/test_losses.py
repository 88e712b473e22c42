"""Each loss term of gamdtp/losses.py (eq. 10-15) and the score target of eq. 9 / Algorithm 1
against plain-Python references."""

from __future__ import annotations

import math

import pytest
import torch

from gamdtp.losses import (
    GAMDTPLoss,
    average_displacement,
    huber_per_pair,
    joint_wta_mode,
    last_valid_step,
    wta_mode,
)
from gamdtp.modules.quality import quality_score_target
from gamdtp.network import GAMDTPOutput

N, H, K, F = 5, 3, 4, 6


def random_case(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    target_mask = torch.rand(N, H, F, generator=g) > 0.25
    target_mask[0, 0] = False  # a pair with no valid future step
    target_mask[1, 1, -2:] = False  # a pair whose final step is missing
    return {
        "proposal": torch.randn(N, H, K, F, 2, generator=g) * 3,
        "refinement": torch.randn(N, H, K, F, 2, generator=g) * 3,
        "target": torch.randn(N, H, F, 2, generator=g) * 3,
        "target_mask": target_mask,
        "predict_mask": torch.rand(N, H, generator=g) > 0.2,
        "logits": torch.randn(N, H, K, generator=g),
        "score": torch.rand(N, H, K, generator=g),
        "heading": (torch.rand(N, H, generator=g) - 0.5) * 6,
        "batch": torch.tensor([0, 0, 1, 1, 1]),
    }


def naive_end(mask_row: list[bool]) -> int:
    valid = [f for f, m in enumerate(mask_row) if m]
    return valid[-1] if valid else 0


def naive_wta(c: dict) -> list[list[int]]:
    best = [[0] * H for _ in range(N)]
    for n in range(N):
        for t in range(H):
            f = naive_end(c["target_mask"][n, t].tolist())
            errors = [math.dist(c["proposal"][n, t, k, f].tolist(), c["target"][n, t, f].tolist()) for k in range(K)]
            best[n][t] = min(range(K), key=lambda k: errors[k])
    return best


def naive_smooth_l1(x: float) -> float:
    return 0.5 * x * x if abs(x) < 1.0 else abs(x) - 0.5


def naive_huber(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, heading: float) -> float:
    """Mean over valid steps of the summed smooth-L1 of the error rotated by -heading."""
    c, s = math.cos(heading), math.sin(heading)
    terms = []
    for f in range(F):
        if mask[f]:
            ex, ey = (pred[f] - target[f]).tolist()
            terms.append(naive_smooth_l1(c * ex + s * ey) + naive_smooth_l1(-s * ex + c * ey))
    return sum(terms) / len(terms) if terms else 0.0


def naive_ade(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    d = [math.dist(pred[f].tolist(), target[f].tolist()) for f in range(F) if mask[f]]
    return sum(d) / len(d) if d else 0.0


def algorithm_1(d_p: list[list[float]], d_r: list[list[float]], valid: list[list[bool]], scenes: list[int], eps: float):
    """Algorithm 1 of the paper, literally: for t, for n (within each scenario, in row order),
    reset d_max at the scenario's first agent, d_max = max(d_r, d_max), q = Q(d_max, d_p, d_r)."""
    q = [[0.0] * len(d_p[0]) for _ in d_p]
    for t in range(len(d_p[0])):
        for scene in sorted(set(scenes)):
            d_max = None
            for n in [i for i, s in enumerate(scenes) if s == scene]:
                if not valid[n][t]:
                    continue
                if d_max is None:  # n == 1 (first agent of the step)
                    d_max = 0.0
                d_max = max(d_r[n][t], d_max)
                q[n][t] = abs(d_p[n][t] - d_r[n][t]) / (abs(d_max - d_r[n][t]) + eps)
    return q


def test_last_valid_step_and_wta_selection() -> None:
    c = random_case()
    end = last_valid_step(c["target_mask"])
    assert end.tolist() == [[naive_end(c["target_mask"][n, t].tolist()) for t in range(H)] for n in range(N)]
    assert wta_mode(c["proposal"], c["target"], c["target_mask"]).tolist() == naive_wta(c)


def test_joint_wta_selects_one_mode_per_scene_and_step() -> None:
    c = random_case(1)
    mask = c["predict_mask"]
    got = joint_wta_mode(c["proposal"], c["target"], c["target_mask"], mask, c["batch"])
    for t in range(H):
        for scene in (0, 1):
            rows = [n for n in range(N) if c["batch"][n] == scene]
            totals = []
            for k in range(K):
                total = 0.0
                for n in rows:
                    if mask[n, t]:
                        f = naive_end(c["target_mask"][n, t].tolist())
                        total += math.dist(c["proposal"][n, t, k, f].tolist(), c["target"][n, t, f].tolist())
                totals.append(total)
            best = min(range(K), key=lambda k: totals[k])
            assert all(int(got[n, t]) == best for n in rows)


def test_huber_in_the_agent_frame() -> None:
    c = random_case(2)
    pred, target, mask = c["proposal"][:, :, 0], c["target"], c["target_mask"]
    got = huber_per_pair(pred, target, mask, c["heading"])
    for n in range(N):
        for t in range(H):
            expected = naive_huber(pred[n, t], target[n, t], mask[n, t], float(c["heading"][n, t]))
            assert got[n, t].item() == pytest.approx(expected, rel=1e-5, abs=1e-6)
    # world axes (heading 0) differ from the agent frame in general
    assert not torch.allclose(huber_per_pair(pred, target, mask), got)


def test_score_target_matches_algorithm_1_loop() -> None:
    g = torch.Generator().manual_seed(3)
    n, h = 7, 4
    d_p, d_r = torch.rand(n, h, generator=g) * 4, torch.rand(n, h, generator=g) * 4
    valid = torch.rand(n, h, generator=g) > 0.3
    batch = torch.tensor([1, 0, 0, 1, 2, 0, 1])  # unsorted scenes: row order inside each scene counts
    eps = 1e-3
    got = quality_score_target(d_p, d_r, valid, batch, eps=eps)
    expected = algorithm_1(d_p.tolist(), d_r.tolist(), valid.tolist(), batch.tolist(), eps)
    assert torch.allclose(got, torch.tensor(expected), rtol=1e-5, atol=1e-6)
    # the first supervised agent of each step is its own running maximum: q = |d_p - d_r| / eps
    first = next(i for i in range(n) if batch[i] == 0 and valid[i, 0])
    assert got[first, 0].item() == pytest.approx(abs(d_p[first, 0] - d_r[first, 0]).item() / eps, rel=1e-4)
    clipped = quality_score_target(d_p, d_r, valid, batch, eps=eps, max_target=2.0)
    assert clipped.max() <= 2.0 and torch.equal(clipped, got.clamp(max=2.0))


def make_output(c: dict, with_score: bool = True) -> GAMDTPOutput:
    return GAMDTPOutput(
        proposal=c["proposal"].clone().requires_grad_(),
        refinement=c["refinement"].clone().requires_grad_(),
        logits=c["logits"].clone().requires_grad_(),
        score=c["score"].clone().requires_grad_() if with_score else None,
        valid_mask=torch.ones(N, H, dtype=torch.bool),
        frame_position=torch.zeros(N, H, 2),
        frame_heading=c["heading"],
    )


def test_total_loss_against_a_naive_loop() -> None:
    c = random_case(4)
    weight, eps = 0.5, 1e-2
    loss = GAMDTPLoss(score_weight=weight, score_eps=eps)(
        make_output(c), c["target"], c["target_mask"], c["predict_mask"], c["batch"]
    )
    best = naive_wta(c)
    pairs = [(n, t) for n in range(N) for t in range(H) if c["predict_mask"][n, t] and c["target_mask"][n, t].any()]
    reg_p = reg_r = ce = 0.0
    d_p = [[0.0] * H for _ in range(N)]
    d_r = [[0.0] * H for _ in range(N)]
    for n, t in pairs:
        k, m = best[n][t], c["target_mask"][n, t]
        reg_p += naive_huber(c["proposal"][n, t, k], c["target"][n, t], m, float(c["heading"][n, t]))
        reg_r += naive_huber(c["refinement"][n, t, k], c["target"][n, t], m, float(c["heading"][n, t]))
        logits = c["logits"][n, t].double().tolist()
        ce += math.log(sum(math.exp(v) for v in logits)) - logits[k]
        d_p[n][t] = naive_ade(c["proposal"][n, t, k], c["target"][n, t], m)
        d_r[n][t] = naive_ade(c["refinement"][n, t, k], c["target"][n, t], m)
    valid = [[(n, t) in pairs for t in range(H)] for n in range(N)]
    q = algorithm_1(d_p, d_r, valid, c["batch"].tolist(), eps)
    score = sum(abs(float(c["score"][n, t, best[n][t]]) - q[n][t]) for n, t in pairs)
    count = len(pairs)
    assert loss.num_pairs == count
    assert loss.proposal.item() == pytest.approx(reg_p / count, rel=1e-5)
    assert loss.refinement.item() == pytest.approx(reg_r / count, rel=1e-5)
    assert loss.classification.item() == pytest.approx(ce / count, rel=1e-5)
    assert loss.score.item() == pytest.approx(score / count, rel=1e-4)
    expected_total = (reg_p + reg_r + ce + weight * score) / count
    assert loss.total.item() == pytest.approx(expected_total, rel=1e-4)


def test_gradients_flow_to_each_output_and_not_through_the_selection() -> None:
    c = random_case(5)
    out = make_output(c)
    GAMDTPLoss()(out, c["target"], c["target_mask"], c["predict_mask"], c["batch"]).total.backward()
    for tensor in (out.proposal, out.refinement, out.logits, out.score):
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all() and tensor.grad.abs().sum() > 0
    # only the selected mode of each supervised pair gets a regression gradient
    touched = (out.proposal.grad.abs().sum(dim=(-1, -2)) > 0).sum(-1)  # [N, H]
    assert touched.max() <= 1


def test_classification_from_logits_stays_finite_for_extreme_logits() -> None:
    c = random_case(6)
    c["logits"] = torch.zeros(N, H, K)
    c["logits"][..., 0] = 1e4  # softmax underflows to exactly 0 for the other modes
    out = make_output(c, with_score=False)
    loss = GAMDTPLoss()(out, c["target"], c["target_mask"], c["predict_mask"], c["batch"])
    assert math.isfinite(loss.classification.item()) and loss.score.item() == 0.0
    best = naive_wta(c)
    pairs = [(n, t) for n in range(N) for t in range(H) if c["predict_mask"][n, t] and c["target_mask"][n, t].any()]
    expected = sum(0.0 if best[n][t] == 0 else 1e4 for n, t in pairs) / len(pairs)
    assert loss.classification.item() == pytest.approx(expected, rel=1e-5)


def test_average_displacement() -> None:
    c = random_case(7)
    got = average_displacement(c["refinement"][:, :, 1], c["target"], c["target_mask"])
    for n in range(N):
        for t in range(H):
            expected = naive_ade(c["refinement"][n, t, 1], c["target"][n, t], c["target_mask"][n, t])
            assert got[n, t].item() == pytest.approx(expected, rel=1e-5, abs=1e-6)


def test_joint_loss_uses_the_scene_mode_and_empty_masks_give_zero() -> None:
    c = random_case(8)
    out = make_output(c)
    joint = GAMDTPLoss(joint=True)(out, c["target"], c["target_mask"], c["predict_mask"], c["batch"])
    pairs = [(n, t) for n in range(N) for t in range(H) if c["predict_mask"][n, t] and c["target_mask"][n, t].any()]
    mask = torch.zeros(N, H, dtype=torch.bool)
    for n, t in pairs:
        mask[n, t] = True
    mode = joint_wta_mode(c["proposal"], c["target"], c["target_mask"], mask, c["batch"])
    expected = sum(
        naive_huber(
            c["proposal"][n, t, mode[n, t]], c["target"][n, t], c["target_mask"][n, t], float(c["heading"][n, t])
        )
        for n, t in pairs
    ) / len(pairs)
    assert joint.proposal.item() == pytest.approx(expected, rel=1e-5)
    marginal = GAMDTPLoss()(out, c["target"], c["target_mask"], c["predict_mask"], c["batch"])
    assert joint.proposal.item() != pytest.approx(marginal.proposal.item(), rel=1e-3)
    empty = GAMDTPLoss()(out, c["target"], c["target_mask"], torch.zeros(N, H, dtype=torch.bool), c["batch"])
    assert empty.total.item() == 0.0 and empty.num_pairs == 0
