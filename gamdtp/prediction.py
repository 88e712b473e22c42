"""The prediction record that the model's ``predict_step`` returns and the submission writers read.

One :class:`Predictions` holds the predicted agents of one batch of scenarios, already in **world
coordinates** (the scene origin added back), so writers never need the model or the graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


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
            raise ValueError(f"track_ids ({len(self.track_ids)}) and batch {tuple(self.batch.shape)} must have {a} rows")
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
