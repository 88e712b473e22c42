"""The prediction record that the model's ``predict_step`` returns and the submission writers read.

One :class:`Predictions` holds the predicted agents of one batch of scenarios, already in **world
coordinates** (the scene origin added back), so writers never need the model or the graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from datamodules.graph import node_scenes
from gamdtp.yaw import yaw_from_current_step

if TYPE_CHECKING:
    from torch_geometric.data import HeteroData

    from gamdtp.network import GAMDTPOutput


@dataclass
class Predictions:
    """Predicted trajectories of the agents of one batch.

    Shapes: ``B`` scenarios, ``A`` predicted agents, ``K`` modes, ``F`` future steps.
    """

    dataset: str  # "av2" | "argoverse1" | "interaction"
    scenario_ids: list[str]  # [B]
    case_ids: list[int]  # [B] (INTERACTION case id; -1 elsewhere)
    track_ids: list[str]  # [A] raw track ids of the predicted agents
    batch: Tensor  # [A] int64 scenario index in 0..B-1
    trajectories: Tensor  # [A, K, F, 2] float64 world coordinates
    probabilities: Tensor  # [A, K] float64, each row sums to 1
    focal_mask: Tensor  # [A] bool: the focal agent (AV2 focal track, AV1 AGENT)
    ego_mask: Tensor  # [A] bool: the ego / AV / INTERACTION interesting_agent
    yaw: Tensor | None = None  # [A, K, F] float64 radians (INTERACTION submissions)

    def __post_init__(self) -> None:
        a, k, f, two = self.trajectories.shape
        if two != 2:
            raise ValueError(f"trajectories must be [A, K, F, 2], got {tuple(self.trajectories.shape)}")
        if len(self.track_ids) != a or self.batch.shape != (a,):
            raise ValueError(
                f"track_ids ({len(self.track_ids)}) and batch {tuple(self.batch.shape)} must have {a} rows"
            )
        if self.probabilities.shape != (a, k):
            raise ValueError(f"probabilities must be [{a}, {k}], got {tuple(self.probabilities.shape)}")
        if self.focal_mask.shape != (a,) or self.ego_mask.shape != (a,):
            raise ValueError(f"focal_mask and ego_mask must be [{a}]")
        if self.yaw is not None and self.yaw.shape != (a, k, f):
            raise ValueError(f"yaw must be [{a}, {k}, {f}], got {tuple(self.yaw.shape)}")
        if len(self.case_ids) != len(self.scenario_ids):
            raise ValueError("case_ids and scenario_ids must have one entry per scenario")
        if a and int(self.batch.max()) >= len(self.scenario_ids):
            raise ValueError("batch points past the last scenario")

    def scenario(self, index: int) -> "Predictions":
        """The predictions of scenario ``index`` of the batch alone."""
        rows = (self.batch == index).nonzero().flatten()  # [A_i]
        return Predictions(
            dataset=self.dataset,
            scenario_ids=[self.scenario_ids[index]],
            case_ids=[self.case_ids[index]],
            track_ids=[self.track_ids[i] for i in rows.tolist()],
            batch=torch.zeros(len(rows), dtype=torch.long),
            trajectories=self.trajectories[rows],
            probabilities=self.probabilities[rows],
            focal_mask=self.focal_mask[rows],
            ego_mask=self.ego_mask[rows],
            yaw=None if self.yaw is None else self.yaw[rows],
        )


def _as_list(value: Any) -> list[Any]:
    if isinstance(value, Tensor):
        return value.flatten().tolist()
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _flatten(values: Any) -> list[Any]:
    """A batched per-agent list attribute is a list of per-scenario lists; flatten it."""
    values = list(values)
    if values and isinstance(values[0], (list, tuple)):
        return [v for sub in values for v in sub]
    return values


def predictions_at_step(
    data: HeteroData,
    trajectories: Tensor,
    probabilities: Tensor,
    agent_mask: Tensor,
    step: int,
    yaw: str | None = "smoothed",
    dataset: str | None = None,
) -> Predictions:
    """World-frame :class:`Predictions` of the agents in ``agent_mask [N]`` of a batch ``data``.

    ``trajectories [N, K, F, 2]`` are predicted from historical step ``step`` in the origin frame of
    ``data`` (the frame of ``agent.position``); ``probabilities [N, K]`` are renormalised to sum to one
    in float64. ``yaw``: the rule of :func:`gamdtp.yaw.yaw_from_current_step` (``"smoothed"``,
    ``"diff"``, or ``None`` for no yaw), from the agent's position and heading at ``step``.
    """
    agent = data["agent"]
    rows = agent_mask.nonzero().flatten()  # [A]
    batch = node_scenes(agent)[rows]  # [A]
    origin = data.origin.view(-1, 2).to(torch.float64)  # [B, 2]
    local = trajectories[rows].detach().to(torch.float64)  # [A, K, F, 2]
    yaw_values = None
    if yaw is not None:
        yaw_values = yaw_from_current_step(local, agent.position[rows, step], agent.heading[rows, step], yaw).cpu()
    probabilities = probabilities[rows].detach().to(torch.float64).clamp_min(0)  # [A, K]
    probabilities = probabilities / probabilities.sum(-1, keepdim=True).clamp_min(1e-12)
    track_ids = _flatten(agent.track_id)
    return Predictions(
        dataset=dataset if dataset is not None else str(_as_list(data.dataset)[0]),
        scenario_ids=[str(s) for s in _as_list(data.scenario_id)],
        case_ids=[int(c) for c in _as_list(data.case_id)],
        track_ids=[str(track_ids[i]) for i in rows.tolist()],
        batch=batch.cpu(),
        trajectories=(local + origin[batch].view(-1, 1, 1, 2)).cpu(),
        probabilities=probabilities.cpu(),
        focal_mask=agent.focal_mask[rows].cpu(),
        ego_mask=agent.av_mask[rows].cpu(),
        yaw=yaw_values,
    )


def output_predictions(
    output: GAMDTPOutput,
    data: HeteroData,
    agent_mask: Tensor | None = None,
    keep_proposal_below: float | None = None,
    yaw: str | None = None,
) -> Predictions:
    """The last-step predictions of a :class:`~gamdtp.network.GAMDTPOutput` in **world coordinates**
    (relative + ``data.origin``), for a network used without the LightningModule.

    ``agent_mask [N]`` selects the agents (default: scored agents visible at the current step).
    Probabilities are the softmax of the logits, in float64. ``yaw``: as :func:`predictions_at_step`
    (default: no yaw).
    """
    agent = data["agent"]
    last = output.valid_mask.size(1) - 1
    if agent_mask is None:
        agent_mask = agent.scored_mask & output.valid_mask[:, last]
    return predictions_at_step(
        data,
        output.trajectories(keep_proposal_below)[:, last],
        torch.softmax(output.logits[:, last].detach().to(torch.float64), dim=-1),
        agent_mask,
        last,
        yaw=yaw,
    )
