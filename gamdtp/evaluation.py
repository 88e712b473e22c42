"""Which metrics each benchmark reports, and which agents they are computed on.

Every predictor (GAMDTP, the physics baselines) hands the same thing to an :class:`Evaluator`: the
``K`` trajectories it predicts from the **current step** for every agent, in the origin frame of the
batch, with their probabilities. The evaluator picks the agents the benchmark scores and updates
the official metrics of :mod:`gamdtp.metrics`:

* Argoverse 1 / Argoverse 2 (single-agent): the focal agent of each scenario; minADE, minFDE, MR
  (2 m) and brier-minFDE for K = 6 and minADE, minFDE, MR for K = 1 (``..._k1``).
* INTERACTION (multi-agent, joint): the scored agents (``track_to_predict``, every car in train/val)
  visible at the current step (or, ``eval_agents="fully_visible"``, HPNet's rule: visible at all
  ``H + F`` steps; :data:`EVAL_AGENTS`), one joint prediction per scenario, the ego (``interesting_agent``)
  excluded from the scores as in the official evaluation; minJointADE, minJointFDE, minJointMR, CCR
  and consistent-minJointMR (the leaderboard's ranking metric; predicted yaw by the rule that the
  submission uses, :func:`gamdtp.yaw.yaw_from_current_step`, the module's ``submission_yaw``).

Metric names are ``<stage>_<metric>`` (``val_minFDE``): no "/" so that checkpoint file names that
include a monitored metric stay flat.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData
from torchmetrics import Metric, MetricCollection

from datamodules.graph import node_scenes
from gamdtp.benchmarks import benchmark, load
from gamdtp.metrics import (
    BrierMinFDE,
    ConsistentMinJointMR,
    CrossCollisionRate,
    MinADE,
    MinFDE,
    MinJointADE,
    MinJointFDE,
    MinJointMR,
    MissRate,
)
from gamdtp.yaw import YAW_RULES, yaw_from_current_step


def joint_metrics() -> dict[str, Metric]:
    """The metrics of a joint benchmark (INTERACTION multi-agent): six joint modes per scene."""
    return {
        "minJointADE": MinJointADE(max_guesses=6),
        "minJointFDE": MinJointFDE(max_guesses=6),
        "minJointMR": MinJointMR(max_guesses=6),
        "CCR": CrossCollisionRate(max_guesses=6),
        "consistent_minJointMR": ConsistentMinJointMR(max_guesses=6),
    }


def single_agent_metrics() -> dict[str, Metric]:
    """The metrics of a single-agent benchmark (Argoverse 1 / 2): K = 6 and K = 1."""
    return {
        "minADE": MinADE(max_guesses=6),
        "minFDE": MinFDE(max_guesses=6),
        "MR": MissRate(max_guesses=6),
        "brier_minFDE": BrierMinFDE(max_guesses=6),
        "minADE_k1": MinADE(max_guesses=1),
        "minFDE_k1": MinFDE(max_guesses=1),
        "MR_k1": MissRate(max_guesses=1),
    }


EVAL_AGENTS = ("current", "fully_visible")
"""Which of the scored agents the metrics read (``eval_agents``):

* ``"current"``: every scored agent (INTERACTION: every car in train/val, ``track_to_predict`` in
  test; Argoverse: the focal agent) visible at the current step with at least one future step;
* ``"fully_visible"``: HPNet's INTERACTION validation rule, the scored agents visible at every one of
  the ``H + F`` steps. The official test set's targets are such agents (``track_to_predict`` cars are
  fully observed over the 4 s), so on INTERACTION train/val cases this is the rule closest to the
  leaderboard's; ``"current"`` also scores cars that leave or enter the scene.
"""


def evaluated_agents(data: HeteroData, dataset: str, rule: str = "current") -> Tensor:
    """``[N]`` bool: the agents the benchmark of ``dataset`` scores, among those with a target,
    under ``rule`` (:data:`EVAL_AGENTS`)."""
    if rule not in EVAL_AGENTS:
        raise ValueError(f"eval_agents must be one of {EVAL_AGENTS}, got {rule!r}")
    agent = data["agent"]
    h = int(agent.target_mask.size(1)) if "target_mask" in agent else None
    current = agent.visible_mask[:, (h or agent.visible_mask.size(1)) - 1]  # [N]
    chosen = agent[benchmark(dataset).scored_agents]  # [N]
    has_target = agent.target_mask[:, -1].any(-1) if "target_mask" in agent else torch.zeros_like(current)
    if rule == "fully_visible":
        return chosen & agent.visible_mask.all(dim=1) & has_target
    return chosen & current & has_target


class Evaluator(nn.Module):
    """The metrics of one dataset and stage, fed with current-step predictions.

    ``update(data, trajectories [N, K, F, 2], probabilities [N, K])``: trajectories in the origin
    frame of ``data`` (the frame of ``agent.target``), one row per agent of the batch. ``yaw``: the
    rule (:data:`gamdtp.yaw.YAW_RULES`) of the predicted yaw that CCR's boxes use.
    """

    def __init__(self, dataset: str, prefix: str, agents: str = "current", yaw: str = "smoothed") -> None:
        super().__init__()
        if agents not in EVAL_AGENTS:
            raise ValueError(f"eval_agents must be one of {EVAL_AGENTS}, got {agents!r}")
        if yaw not in YAW_RULES:
            raise ValueError(f"submission_yaw must be one of {YAW_RULES}, got {yaw!r}")
        self.yaw = yaw  # the rule of the predicted yaw in the collision metrics (the submission's)
        self.dataset = dataset
        self.joint = benchmark(dataset).joint
        self.agents = agents
        self.num_updates = 0  # batches with at least one evaluated agent since the last reset
        self.metrics = MetricCollection(load(benchmark(dataset).metrics)(), prefix=f"{prefix}_", compute_groups=False)

    def update(self, data: HeteroData, trajectories: Tensor, probabilities: Tensor) -> int:
        """Update with one batch; returns the number of evaluated agents (0: nothing to score)."""
        agent = data["agent"]
        rows = evaluated_agents(data, self.dataset, self.agents).nonzero().flatten()  # [A]
        if rows.numel() == 0:
            return 0
        self.num_updates += 1
        current = agent.target.size(1) - 1
        pred = trajectories[rows].float()  # [A, K, F, 2]
        prob = probabilities[rows].float()  # [A, K]
        target = agent.target[rows, current]  # [A, F, 2]
        valid = agent.target_mask[rows, current]  # [A, F]
        if not self.joint:
            self.metrics.update(pred, target, prob, valid)
            return int(rows.numel())
        batch = node_scenes(agent)[rows]  # [A]
        h = current + 1
        start = agent.position[rows, current]  # [A, 2]
        yaw = yaw_from_current_step(pred, start, agent.heading[rows, current], self.yaw)  # [A, K, F]
        ground_truth = dict(
            target_heading=agent.heading[rows, h : h + pred.size(2)],
            target_velocity=agent.velocity[rows, h : h + pred.size(2)],
        )
        shape = dict(yaw=yaw, length=agent.length[rows], width=agent.width[rows])
        extra = {"minJointMR": ground_truth, "CCR": shape, "consistent_minJointMR": {**ground_truth, **shape}}
        for name, metric in self.metrics.items(keep_base=True):
            metric.update(
                pred, target, prob, valid, batch=batch, exclude_mask=agent.av_mask[rows], **extra.get(name, {})
            )
        return int(rows.numel())

    def compute(self) -> dict[str, Tensor]:
        return self.metrics.compute()

    def reset(self) -> None:
        self.metrics.reset()
        self.num_updates = 0
