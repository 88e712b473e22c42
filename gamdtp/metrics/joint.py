"""Joint (scene-level) metrics of the INTERACTION multi-agent track.

Mode ``k`` of every agent of a scene is one joint future. Every metric takes the agents of a batch
of scenes with a ``batch`` [N] scene index (keyword argument) and averages **one value per scene**.

Which agents count: every agent given, except those in ``exclude_mask`` (the ego,
``interesting_agent``, which the official evaluation excludes from every metric) and those without
any valid step. A scene without a counted agent is skipped (not counted). Values at invalid steps
are never read. Top-K uses the joint rule of :func:`~gamdtp.metrics.utils.joint_topk_order`
(K = 6 = all modes on the leaderboard).

Per scene with counted agents ``n = 1..N`` and modes ``k = 1..K``:

* ``minJointADE = min_k mean_{(n, t) valid} ||ŷ^k_nt - y_nt||`` (the official ``1/(N·T) Σ`` when
  every step is valid);
* ``minJointFDE = min_k mean_n ||ŷ^k_nT - y_nT||`` at each agent's last valid step ``T``;
* ``minJointMR = min_k mean_n miss^k_n`` with the official lateral / longitudinal rule
  (:func:`interaction_miss`);
* ``CCR = #{k : some pair of counted agents collides in mode k} / K`` (:mod:`gamdtp.metrics.collision`;
  the README divides by 6, which equals K on the leaderboard);
* ``Consistent-minJointMR``: the minJointMR minimum over the modes without cross collision, 1 if
  every mode collides;
* ``EgoCollisionRate``: 1 if in **every** mode some counted agent's prediction collides with the
  ego's ground truth (its positions and yaw), else 0. Only scenes with a valid ego count.

ADE and FDE are minimised over ``k`` independently, as in the official formulas.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gamdtp.metrics.base import AverageMetric
from gamdtp.metrics.collision import pair_collisions, scene_pairs
from gamdtp.metrics.utils import (
    check_inputs,
    displacement_errors,
    final_values,
    gather_modes,
    joint_topk_order,
    scene_index,
    scene_sum,
)

LATERAL_THRESHOLD = 1.0


def longitudinal_threshold(speed: Tensor) -> Tensor:
    """INTERACTION longitudinal miss threshold: 1 m below 1.4 m/s, 2 m above 11 m/s, linear between.

    ``1 + (v - 1.4) / (11 - 1.4)`` (the corrected formula of the single-agent README; the
    multi-agent README prints ``(v - 1.4) / (v - 11)``, a typo).
    """
    return 1.0 + ((speed - 1.4) / (11.0 - 1.4)).clamp(0.0, 1.0)


def interaction_miss(
    pred_final: Tensor,
    target_final: Tensor,
    heading_final: Tensor,
    speed_final: Tensor,
    lateral_threshold: float = LATERAL_THRESHOLD,
) -> Tensor:
    """Miss test in the frame of the ground-truth yaw at the final step.

    Args:
        pred_final: [N, K, 2] predicted final positions; target_final: [N, 2] ground truth.
        heading_final: [N] ground-truth yaw; speed_final: [N] ground-truth speed (each agent's own,
            as FJMP does; the README says "the ego agent's", which no public evaluator implements).

    Returns:
        [N, K] bool: ``|Δlat| > lateral_threshold`` or ``|Δlon| > longitudinal_threshold(v)``.
    """
    delta = pred_final - target_final[:, None]  # [N, K, 2]
    cos, sin = torch.cos(heading_final)[:, None], torch.sin(heading_final)[:, None]  # [N, 1]
    longitudinal = delta[..., 0] * cos + delta[..., 1] * sin  # [N, K]
    lateral = -delta[..., 0] * sin + delta[..., 1] * cos  # [N, K]
    return (lateral.abs() > lateral_threshold) | (longitudinal.abs() > longitudinal_threshold(speed_final)[:, None])


@dataclass
class _Scenes:
    """The counted agents of a batch, their modes after joint top-K and their dense scene index."""

    pred: Tensor  # [N, K', F, 2]
    target: Tensor  # [N, F, 2]
    valid_mask: Tensor  # [N, F]
    keep: Tensor  # [N_in] bool rows of the input that count
    order: Tensor  # [N, K'] mode index per counted agent
    scene: Tensor  # [N]
    num_scenes: int
    num_modes: int  # K of the input
    scene_values: Tensor  # [S] the input ``batch`` value of each scene

    def select(self, values: Tensor) -> Tensor:
        """Per-agent input ``values`` [N_in, ...] restricted to the counted agents."""
        return values[self.keep]

    def select_modes(self, values: Tensor) -> Tensor:
        """Per-agent per-mode input ``values`` [N_in, K, ...] restricted and reordered like ``pred``."""
        return gather_modes(values[self.keep], self.order)

    def scene_mean(self, values: Tensor) -> Tensor:
        """Mean of per-agent ``values`` [N, ...] over the counted agents of each scene: [S, ...]."""
        counts = scene_sum(torch.ones_like(self.scene, dtype=values.dtype), self.scene, self.num_scenes)  # [S]
        return scene_sum(values, self.scene, self.num_scenes) / counts.view(-1, *([1] * (values.dim() - 1)))


class JointMetric(AverageMetric):
    """Base class: one value per scene, averaged over scenes."""

    def _scenes(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None,
        valid_mask: Tensor | None,
        batch: Tensor,
        exclude_mask: Tensor | None,
    ) -> _Scenes:
        pred, target, prob, valid_mask = check_inputs(pred, target, prob, valid_mask)
        n = pred.size(0)
        if batch.shape != (n,):
            raise ValueError(f"batch must be [{n}] (scene index per agent), got {tuple(batch.shape)}")
        keep = valid_mask.any(-1)  # [N_in]
        if exclude_mask is not None:
            if exclude_mask.shape != (n,):
                raise ValueError(f"exclude_mask must be [{n}], got {tuple(exclude_mask.shape)}")
            keep = keep & ~exclude_mask.bool()
        scene, scene_values = scene_index(batch, keep)  # [N], [S]
        num_scenes = scene_values.numel()
        order, _ = joint_topk_order(
            self.max_guesses, pred.size(1), None if prob is None else prob[keep], scene, num_scenes
        )  # [N, K']
        return _Scenes(
            pred=gather_modes(pred[keep], order),
            target=target[keep],
            valid_mask=valid_mask[keep],
            keep=keep,
            order=order,
            scene=scene,
            num_scenes=num_scenes,
            num_modes=pred.size(1),
            scene_values=scene_values,
        )


class MinJointADE(JointMetric):
    """minJointADE: per scene ``min_k`` of the mean error over all valid agent-steps."""

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        exclude_mask: Tensor | None = None,
    ) -> None:
        """Shapes: pred [N, K, F, 2], target [N, F, 2], prob [N, K], valid_mask [N, F], batch / exclude_mask [N]."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        ade, _ = displacement_errors(s.pred, s.target, s.valid_mask)  # [N, K']
        steps = s.valid_mask.sum(-1, keepdim=True).double()  # [N, 1]
        per_step = scene_sum(ade * steps, s.scene, s.num_scenes) / scene_sum(steps, s.scene, s.num_scenes)  # [S, K']
        self._add(per_step.min(-1).values)


class MinJointFDE(JointMetric):
    """minJointFDE: per scene ``min_k`` of the mean final (last valid step) error over agents."""

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        exclude_mask: Tensor | None = None,
    ) -> None:
        """Shapes: pred [N, K, F, 2], target [N, F, 2], prob [N, K], valid_mask [N, F], batch / exclude_mask [N]."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        _, fde = displacement_errors(s.pred, s.target, s.valid_mask)  # [N, K']
        self._add(s.scene_mean(fde).min(-1).values)


def _scene_miss_fraction(
    s: _Scenes, target_heading: Tensor, target_velocity: Tensor, lateral_threshold: float
) -> Tensor:
    """Per scene and mode, the fraction of counted agents that miss: [S, K']."""
    n = s.keep.numel()
    if target_heading.shape != s.keep.shape + s.valid_mask.shape[1:]:
        raise ValueError(f"target_heading must be [{n}, F] (ground-truth yaw), got {tuple(target_heading.shape)}")
    if target_velocity.shape != target_heading.shape + (2,):
        raise ValueError(f"target_velocity must be [{n}, F, 2], got {tuple(target_velocity.shape)}")
    heading = final_values(s.select(target_heading).double(), s.valid_mask)  # [N]
    speed = torch.linalg.vector_norm(final_values(s.select(target_velocity).double(), s.valid_mask), dim=-1)  # [N]
    pred_final = final_values(s.pred.transpose(1, 2), s.valid_mask)  # [N, K', 2]
    target_final = final_values(s.target, s.valid_mask)  # [N, 2]
    miss = interaction_miss(pred_final, target_final, heading, speed, lateral_threshold)  # [N, K']
    return s.scene_mean(miss.double())  # [S, K']


def _vehicle_sizes(s: _Scenes, yaw: Tensor, length: Tensor, width: Tensor) -> None:
    """Check the shapes of the predicted ``yaw`` and the sizes, and that counted agents have a size."""
    n = s.keep.numel()
    if yaw.shape != (n, s.num_modes, s.pred.size(2)):
        raise ValueError(
            f"yaw must be [{n}, {s.num_modes}, {s.pred.size(2)}] (predicted yaw per mode), got {tuple(yaw.shape)}"
        )
    if length.shape != (n,) or width.shape != (n,):
        raise ValueError(f"length and width must be [{n}], got {tuple(length.shape)} and {tuple(width.shape)}")
    if not (torch.isfinite(s.select(length)).all() and torch.isfinite(s.select(width)).all()):
        raise ValueError("collision metrics need a finite length and width for every counted agent (vehicles only)")


def _scene_mode_collisions(s: _Scenes, yaw: Tensor, length: Tensor, width: Tensor) -> Tensor:
    """Per scene and mode, whether any pair of counted agents collides at a step both are valid: [S, K']."""
    _vehicle_sizes(s, yaw, length, width)
    pairs = scene_pairs(s.scene)  # [2, P]
    collide = pair_collisions(
        s.pred, s.select_modes(yaw).double(), s.select(length).double(), s.select(width).double(), pairs, s.valid_mask
    )  # [P, K']
    counts = torch.zeros(s.num_scenes, collide.size(1), dtype=torch.long, device=collide.device)
    counts.index_add_(0, s.scene[pairs[0]], collide.long())
    return counts > 0  # [S, K']


class MinJointMR(JointMetric):
    """minJointMR: per scene ``min_k`` of the fraction of agents that miss (INTERACTION rule)."""

    def __init__(self, max_guesses: int = 6, lateral_threshold: float = LATERAL_THRESHOLD, **kwargs) -> None:
        super().__init__(max_guesses=max_guesses, **kwargs)
        self.lateral_threshold = lateral_threshold

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        target_heading: Tensor,
        target_velocity: Tensor,
        exclude_mask: Tensor | None = None,
    ) -> None:
        """Shapes as :class:`MinJointADE`, plus the ground-truth yaw ``target_heading`` [N, F] and
        velocity ``target_velocity`` [N, F, 2]."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        self._add(_scene_miss_fraction(s, target_heading, target_velocity, self.lateral_threshold).min(-1).values)


class CrossCollisionRate(JointMetric):
    """CCR: per scene the fraction of modes in which two counted agents collide (official circle model).

    Collisions are checked between the predicted positions and predicted yaw of every pair of
    counted agents of a scene, at the steps where both have ground truth (all steps on the test
    split, whose target agents are fully observed).
    """

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        yaw: Tensor,
        length: Tensor,
        width: Tensor,
        exclude_mask: Tensor | None = None,
    ) -> None:
        """Shapes as :class:`MinJointADE`, plus predicted ``yaw`` [N, K, F] and ``length`` / ``width`` [N]."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        self._add(_scene_mode_collisions(s, yaw, length, width).double().mean(-1))


class ConsistentMinJointMR(JointMetric):
    """Consistent-minJointMR (the INTERACTION ranking metric): minJointMR over collision-free modes, else 1."""

    def __init__(self, max_guesses: int = 6, lateral_threshold: float = LATERAL_THRESHOLD, **kwargs) -> None:
        super().__init__(max_guesses=max_guesses, **kwargs)
        self.lateral_threshold = lateral_threshold

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        target_heading: Tensor,
        target_velocity: Tensor,
        yaw: Tensor,
        length: Tensor,
        width: Tensor,
        exclude_mask: Tensor | None = None,
    ) -> None:
        """Shapes as :class:`MinJointMR` and :class:`CrossCollisionRate`."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        miss = _scene_miss_fraction(s, target_heading, target_velocity, self.lateral_threshold)  # [S, K']
        collide = _scene_mode_collisions(s, yaw, length, width)  # [S, K']
        consistent = torch.where(collide, torch.ones_like(miss), miss)  # [S, K'] a colliding mode counts as 1
        self._add(consistent.min(-1).values)


class EgoCollisionRate(JointMetric):
    """EgoCollisionRate: per scene 1 if every mode has a counted agent colliding with the ego's ground truth.

    The ego is the agent in ``exclude_mask`` (one per scene; a scene without a valid ego is skipped).
    Its ground-truth positions (``target``) and yaw (``target_heading``) are tested against the
    predicted positions and yaw of the scene's counted agents, at the steps where both are valid.
    """

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        prob: Tensor | None = None,
        valid_mask: Tensor | None = None,
        *,
        batch: Tensor,
        exclude_mask: Tensor,
        target_heading: Tensor,
        yaw: Tensor,
        length: Tensor,
        width: Tensor,
    ) -> None:
        """Shapes as :class:`CrossCollisionRate`, plus the ground-truth yaw ``target_heading`` [N, F]."""
        s = self._scenes(pred, target, prob, valid_mask, batch, exclude_mask)
        _vehicle_sizes(s, yaw, length, width)
        n = s.keep.numel()
        if target_heading.shape != (n, s.pred.size(2)):
            raise ValueError(f"target_heading must be [{n}, {s.pred.size(2)}], got {tuple(target_heading.shape)}")
        valid = s.keep.new_ones(n, s.pred.size(2)) if valid_mask is None else valid_mask.bool()  # [N_in, F]
        ego = (exclude_mask.bool() & valid.any(-1)).nonzero().flatten()  # [E]
        match = batch[ego][:, None] == s.scene_values[None]  # [E, S]
        has_scene = match.any(-1)  # [E] the ego's scene has counted agents
        ego, match = ego[has_scene], match[has_scene]  # [E'], [E', S]
        ego_scene = match.nonzero()[:, 1]  # [E'] (rows of match have exactly one True)
        if torch.unique(ego_scene).numel() != ego_scene.numel():
            raise ValueError("EgoCollisionRate needs at most one ego (exclude_mask) per scene")
        ego_row = torch.full((s.num_scenes,), -1, dtype=torch.long, device=ego.device)
        ego_row[ego_scene] = torch.arange(ego.numel(), device=ego.device)
        agents = (ego_row[s.scene] >= 0).nonzero().flatten()  # [P] counted agents of scenes with an ego
        k = s.pred.size(1)
        position = torch.cat([s.pred, target[ego].double()[:, None].expand(-1, k, -1, -1)])  # [N + E, K', F, 2]
        heading = torch.cat([s.select_modes(yaw).double(), target_heading[ego].double()[:, None].expand(-1, k, -1)])
        sizes = [torch.cat([s.select(v), v[ego]]).double() for v in (length, width)]
        steps = torch.cat([s.valid_mask, valid[ego]])  # [N + E, F]
        pairs = torch.stack([agents, s.pred.size(0) + ego_row[s.scene[agents]]])  # [2, P]
        collide = pair_collisions(position, heading, sizes[0], sizes[1], pairs, steps)  # [P, K']
        counts = torch.zeros(s.num_scenes, k, dtype=torch.long, device=collide.device)
        counts.index_add_(0, s.scene[agents], collide.long())
        self._add((counts > 0).all(-1)[ego_scene].double())
