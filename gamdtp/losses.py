r"""Training objective of GAMDTP (paper eq. 10-15).

For every supervised pair (agent ``n``, historical step ``t``; ``predict_mask`` and a query there):

* winner-takes-all mode (eq. 10): :math:`k_{t,n} = \arg\min_k \lVert l_{t+F,n,k} - p^{gt}_{t+F,n}\rVert`,
  the endpoint displacement of the **proposal** (as HPNet, which selects on the proposal), measured
  at the last valid future step when the final one is missing;
  with ``joint=True`` (INTERACTION), one mode per scenario and step: the argmin over ``k`` of the sum
  of the endpoint displacements of all supervised agents of the scenario (HPNet's joint WTA);
* Huber losses (eq. 11-12) on the proposal and the refinement of mode :math:`k_{t,n}`:
  ``SmoothL1(beta)`` summed over x and y and averaged over the valid future steps. The error vector
  is expressed in the agent's frame at ``t`` (``agent_frame=True``), so the loss does not depend on
  how the scene is rotated (HPNet applies it on world axes);
* cross-entropy (eq. 13) of the mode logits against :math:`k_{t,n}`, computed from the logits
  (``F.cross_entropy``), never as the log of a softmax;
* :math:`\lambda \cdot L_1` (eq. 14) between the predicted quality score of mode :math:`k_{t,n}` and
  the target of eq. 9 / Algorithm 1 (:func:`gamdtp.modules.quality.quality_score_target`), where
  :math:`d_p`, :math:`d_r` are the average displacements of that mode's proposal and refinement.

Eq. 15: every term is averaged over the supervised pairs (``1/(TN) sum_{t,n}``) and
``total = reg_proposal + reg_refinement + classification + lambda * score``. The paper gives no value
for :math:`\lambda`; the default 0.01 is SmartRefine's weight of its score loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gamdtp.modules.geometry import rotate
from gamdtp.modules.quality import quality_score_target
from gamdtp.network import GAMDTPOutput


@dataclass
class LossOutput:
    """Scalar loss terms (already averaged over the supervised pairs)."""

    total: Tensor
    proposal: Tensor
    refinement: Tensor
    classification: Tensor
    score: Tensor
    num_pairs: int

    def as_dict(self) -> dict[str, Tensor]:
        return {
            "loss": self.total,
            "reg_loss_propose": self.proposal,
            "reg_loss_refine": self.refinement,
            "cls_loss": self.classification,
            "score_loss": self.score,
        }


def last_valid_step(target_mask: Tensor) -> Tensor:
    """Index ``[N, H]`` of the last valid future step of each pair (0 where none is valid)."""
    steps = torch.arange(target_mask.size(-1), device=target_mask.device)  # [F]
    return torch.where(target_mask, steps, torch.zeros_like(steps)).amax(dim=-1)  # [N, H]


def endpoint_displacement(trajectories: Tensor, target: Tensor, target_mask: Tensor) -> Tensor:
    """``||l_end - p_end||`` per mode at the last valid future step: ``[N, H, K, F, 2] -> [N, H, K]``."""
    end = last_valid_step(target_mask)  # [N, H]
    k = trajectories.size(2)
    index = end[:, :, None, None, None].expand(-1, -1, k, 1, 2)  # [N, H, K, 1, 2]
    pred_end = trajectories.gather(3, index).squeeze(3)  # [N, H, K, 2]
    target_end = target.gather(2, end[:, :, None, None].expand(-1, -1, 1, 2))  # [N, H, 1, 2]
    return torch.linalg.vector_norm(pred_end - target_end, dim=-1)  # [N, H, K]


def wta_mode(trajectories: Tensor, target: Tensor, target_mask: Tensor) -> Tensor:
    """Eq. 10: the mode ``[N, H]`` with the smallest endpoint displacement."""
    return endpoint_displacement(trajectories, target, target_mask).argmin(dim=-1)


def joint_wta_mode(trajectories: Tensor, target: Tensor, target_mask: Tensor, mask: Tensor, batch: Tensor) -> Tensor:
    """Joint variant: per (scenario, step) the mode minimising the summed endpoint displacement of
    the agents in ``mask [N, H]``; broadcast back to the agents, ``[N, H]``."""
    error = endpoint_displacement(trajectories, target, target_mask) * mask.unsqueeze(-1)  # [N, H, K]
    num_scenes = int(batch.max()) + 1 if batch.numel() else 1
    per_scene = error.new_zeros(num_scenes, *error.shape[1:]).index_add_(0, batch, error)  # [B, H, K]
    return per_scene.argmin(dim=-1)[batch]  # [N, H]


def select_mode(values: Tensor, mode: Tensor) -> Tensor:
    """``values [N, H, K, ...]`` at ``mode [N, H]`` -> ``[N, H, ...]``."""
    index = mode.view(*mode.shape, 1, *([1] * (values.dim() - 3))).expand(*mode.shape, 1, *values.shape[3:])
    return values.gather(2, index).squeeze(2)


def huber_per_pair(
    prediction: Tensor, target: Tensor, target_mask: Tensor, heading: Tensor | None = None, beta: float = 1.0
) -> Tensor:
    """Smooth-L1 summed over (x, y), averaged over the valid future steps: ``[N, H, F, 2] -> [N, H]``.

    With ``heading [N, H]`` the error is first rotated by ``-heading`` (into the agent's frame).
    """
    error = prediction - target  # [N, H, F, 2]
    if heading is not None:
        error = rotate(error, -heading.unsqueeze(-1))  # [N, H, F, 2]
    per_step = F.smooth_l1_loss(error, torch.zeros_like(error), beta=beta, reduction="none").sum(-1)  # [N, H, F]
    valid = target_mask.to(per_step.dtype)  # [N, H, F]
    return (per_step * valid).sum(-1) / valid.sum(-1).clamp(min=1)  # [N, H]


def average_displacement(prediction: Tensor, target: Tensor, target_mask: Tensor) -> Tensor:
    """Mean L2 error over the valid future steps: ``[N, H, F, 2] -> [N, H]`` (the ``Dis`` of Algorithm 1)."""
    valid = target_mask.to(prediction.dtype)  # [N, H, F]
    distance = torch.linalg.vector_norm(prediction - target, dim=-1)  # [N, H, F]
    return (distance * valid).sum(-1) / valid.sum(-1).clamp(min=1)  # [N, H]


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    return (values * mask.to(values.dtype)).sum() / mask.sum().clamp(min=1)


class GAMDTPLoss(nn.Module):
    """Eq. 10-15; see the module docstring.

    Args:
        joint: one winner-takes-all mode per scenario and step (INTERACTION's joint prediction).
        score_weight: :math:`\\lambda` of the score term.
        beta: transition point of the Huber (smooth-L1) loss.
        agent_frame: measure the Huber loss in the agent's frame at ``t``.
        score_eps: :math:`\\epsilon` of eq. 9; score_target_max: optional clip of the score target.
    """

    def __init__(
        self,
        joint: bool = False,
        score_weight: float = 0.01,
        beta: float = 1.0,
        agent_frame: bool = True,
        score_eps: float = 1e-6,
        score_target_max: float | None = None,
    ) -> None:
        super().__init__()
        self.joint = joint
        self.score_weight = score_weight
        self.beta = beta
        self.agent_frame = agent_frame
        self.score_eps = score_eps
        self.score_target_max = score_target_max

    def forward(
        self,
        output: GAMDTPOutput,
        target: Tensor,
        target_mask: Tensor,
        predict_mask: Tensor,
        batch: Tensor | None = None,
    ) -> LossOutput:
        """``target [N, H, F, 2]`` (origin frame), ``target_mask [N, H, F]``, ``predict_mask [N, H]``,
        ``batch [N]`` scenario of each agent (default: one scenario)."""
        if batch is None:
            batch = torch.zeros(target.size(0), dtype=torch.long, device=target.device)
        mask = predict_mask & output.valid_mask & target_mask.any(-1)  # [N, H]
        proposal = output.proposal.detach()  # [N, H, K, F, 2]
        if self.joint:
            mode = joint_wta_mode(proposal, target, target_mask, mask, batch)  # [N, H]
        else:
            mode = wta_mode(proposal, target, target_mask)  # [N, H]
        heading = output.frame_heading if self.agent_frame else None
        best_proposal = select_mode(output.proposal, mode)  # [N, H, F, 2]
        best_refinement = select_mode(output.refinement, mode)  # [N, H, F, 2]
        reg_p = _masked_mean(huber_per_pair(best_proposal, target, target_mask, heading, self.beta), mask)
        reg_r = _masked_mean(huber_per_pair(best_refinement, target, target_mask, heading, self.beta), mask)
        k = output.logits.size(-1)
        ce = F.cross_entropy(output.logits.reshape(-1, k), mode.reshape(-1), reduction="none").view_as(mask)  # [N, H]
        cls = _masked_mean(ce, mask)
        score = self._score_loss(
            output, best_proposal.detach(), best_refinement.detach(), target, target_mask, mask, mode, batch
        )
        total = reg_p + reg_r + cls + self.score_weight * score
        return LossOutput(total, reg_p, reg_r, cls, score, int(mask.sum()))

    def _score_loss(
        self,
        output: GAMDTPOutput,
        proposal: Tensor,
        refinement: Tensor,
        target: Tensor,
        target_mask: Tensor,
        mask: Tensor,
        mode: Tensor,
        batch: Tensor,
    ) -> Tensor:
        if output.score is None:
            return output.logits.new_zeros(())
        d_p = average_displacement(proposal, target, target_mask)  # [N, H]
        d_r = average_displacement(refinement, target, target_mask)  # [N, H]
        q = quality_score_target(d_p, d_r, mask, batch, self.score_eps, self.score_target_max)  # [N, H]
        predicted = select_mode(output.score, mode)  # [N, H]
        return _masked_mean((predicted - q).abs(), mask)
