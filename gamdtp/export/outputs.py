"""The outputs of an exported GAMDTP in world coordinates.

An exported graph (:class:`~gamdtp.export.formats.ExportedGAMDTP`) returns what
:meth:`GAMDTP.forward <gamdtp.network.GAMDTP.forward>` returns, as named tensors: ``proposal`` and
``refinement`` ``[N, H, K, F, 2]`` in the scene's **origin frame** (world coordinates minus
``data.origin``, not rotated), ``logits`` ``[N, H, K]`` and, with the quality-score head, ``score``.
:func:`world_predictions` turns them into the :class:`~gamdtp.prediction.Predictions` record that
``gamdtp predict`` writes (world coordinates, probabilities, track ids), with the same rule as
:func:`gamdtp.prediction.output_predictions` for the eager network; :func:`world_trajectories` only
adds each scene's origin back.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from datamodules.graph import node_scenes
from gamdtp.prediction import Predictions, predictions_at_step


def world_trajectories(trajectories: Tensor, data: HeteroData) -> Tensor:
    """``trajectories [N, ...,  2]`` of the agents of ``data`` (one scene or a batch) in the origin frame
    -> float64 world coordinates (each agent's scene origin added). Entries of pairs without a query
    (zeros in the exported outputs) become the origin."""
    agent = data["agent"]
    if trajectories.size(0) != agent.num_nodes or trajectories.size(-1) != 2:
        raise ValueError(
            f"trajectories must be [N={agent.num_nodes}, ..., 2] (one row per agent of the scene), "
            f"got {list(trajectories.shape)}"
        )
    origin = data.origin.view(-1, 2).to(device=trajectories.device, dtype=torch.float64)  # [B, 2]
    shift = origin[node_scenes(agent).to(trajectories.device)]  # [N, 2]
    return trajectories.to(torch.float64) + shift.view(-1, *([1] * (trajectories.dim() - 2)), 2)


def world_predictions(
    outputs: Mapping[str, Tensor],
    data: HeteroData,
    agent_mask: Tensor | None = None,
    keep_proposal_below: float | None = None,
    yaw: str | None = None,
) -> Predictions:
    """The last-step predictions of an exported graph's ``outputs`` for ``data`` in world coordinates.

    Args:
        outputs: what :class:`~gamdtp.export.formats.ExportedGAMDTP` returned for ``data`` (``refinement``
            ``[N, H, K, F, 2]`` and ``logits`` ``[N, H, K]``; ``proposal`` and ``score`` with
            ``keep_proposal_below``).
        data: the scene (or batch) the outputs are of.
        agent_mask: ``[N]`` the agents to return (default: the scored agents visible at the current step).
        keep_proposal_below: the proposal instead of the refinement where the predicted quality score is
            below this (as :meth:`gamdtp.network.GAMDTPOutput.trajectories`).
        yaw: as :func:`gamdtp.prediction.predictions_at_step` (default: no yaw).

    Returns:
        :class:`~gamdtp.prediction.Predictions`: ``trajectories [A, K, F, 2]`` float64 world
        coordinates, ``probabilities [A, K]`` (softmax of the logits), the agents' track ids.
    """
    missing = [name for name in ("refinement", "logits") if name not in outputs]
    if missing:
        raise ValueError(f"outputs lack {missing}: pass the dict ExportedGAMDTP returned for this scene")
    refinement = outputs["refinement"]  # [N, H, K, F, 2]
    agent = data["agent"]
    if refinement.dim() != 5 or refinement.size(0) != agent.num_nodes:
        raise ValueError(
            f"outputs['refinement'] must be [N={agent.num_nodes}, H, K, F, 2] for this scene, got {list(refinement.shape)}"
        )
    last = refinement.size(1) - 1
    trajectories = refinement[:, last]  # [N, K, F, 2]
    if keep_proposal_below is not None and "score" in outputs:
        keep = (outputs["score"][:, last] < keep_proposal_below)[..., None, None]  # [N, K, 1, 1]
        trajectories = torch.where(keep, outputs["proposal"][:, last], trajectories)
    if agent_mask is None:
        agent_mask = agent.scored_mask & agent.visible_mask[:, last]
    probabilities = torch.softmax(outputs["logits"][:, last].to(torch.float64), dim=-1)  # [N, K]
    return predictions_at_step(data, trajectories, probabilities, agent_mask, last, yaw=yaw)
