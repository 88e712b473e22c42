"""Dataset-neutral transforms of :class:`~datamodules.graph.ScenarioData` (PyG ``BaseTransform``).

Training typically composes, in this order (HPNet's choice)::

    Compose([HorizontalFlip(0.5), AgentOcclusion(0.1), LaneOcclusion(0.2), TargetBuilder(2)])

and validation / test use ``TargetBuilder`` alone. ``TargetBuilder`` comes last, so occluded agent
steps are neither inputs nor supervision (as in HPNet). Every transform works out of place: PyG
hands ``forward`` a shallow copy of the graph, so the stored graph (for example one held in memory
by a dataset) is never modified.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch_geometric.transforms import BaseTransform

from datamodules.graph import AGENT, LANE, LANE_PIECE, LANE_RELATIONS, ScenarioData
from datamodules.scenario import POLYLINE_SIDES, TURN_DIRECTIONS

_MIRRORED_SIDE = torch.tensor(
    [POLYLINE_SIDES.index({"left": "right", "right": "left"}.get(s, s)) for s in POLYLINE_SIDES]
)
_MIRRORED_TURN = torch.tensor(
    [TURN_DIRECTIONS.index({"left": "right", "right": "left"}.get(t, t)) for t in TURN_DIRECTIONS]
)


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles wrapped to ``(-pi, pi]``."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def _mirror_points(points: Tensor) -> Tensor:
    """``(x, y) -> (-x, y)`` on the last dimension."""
    return points * torch.tensor([-1.0, 1.0], dtype=points.dtype)


def _mirror_heading(heading: Tensor, known: Tensor | None = None) -> Tensor:
    """An absolute heading ``theta`` becomes ``pi - theta``; entries not ``known`` stay 0."""
    mirrored = wrap_angle(math.pi - heading)
    return mirrored if known is None else torch.where(known, mirrored, torch.zeros_like(heading))


def _mirror_index(values: Tensor, table: Tensor) -> Tensor:
    """Map category indices through ``table``; negative (unknown) entries are kept."""
    return torch.where(values >= 0, table[values.clamp(min=0)], values)


def horizontal_flip(data: ScenarioData) -> ScenarioData:
    """Mirror the scene about the vertical axis ``x = 0`` of the world frame; returns ``data``.

    * every position (agents, lanes, pieces, targets and the origin): ``x -> -x``;
    * every velocity: ``vx -> -vx``;
    * every absolute heading: ``theta -> pi - theta`` (wrapped); where a heading is unknown it stays 0;
    * lane piece sides and lane turn directions: left <-> right;
    * the ``('lane', 'left', 'lane')`` and ``('lane', 'right', 'lane')`` edges swap.

    The layout holds no relative angle; any angle the model derives between two mirrored absolute
    directions comes out negated (``-theta``), which is the correct mirror of a relative angle.
    The stores of ``data`` get new tensors; the old tensors are never written into.
    """
    data.origin = _mirror_points(data.origin)
    agent = data[AGENT]
    heading_known = agent.heading_mask if "heading_mask" in agent else agent.visible_mask
    agent.position = _mirror_points(agent.position)
    agent.velocity = _mirror_points(agent.velocity)
    agent.heading = _mirror_heading(agent.heading, heading_known)
    if "target" in agent:
        agent.target = _mirror_points(agent.target)
    for node_type in (LANE, LANE_PIECE):
        store = data[node_type]
        store.position = _mirror_points(store.position)
        store.heading = _mirror_heading(store.heading)
    data[LANE_PIECE].side = _mirror_index(data[LANE_PIECE].side, _MIRRORED_SIDE)
    data[LANE].turn_direction = _mirror_index(data[LANE].turn_direction, _MIRRORED_TURN)
    left, right = data[LANE, "left", LANE].edge_index, data[LANE, "right", LANE].edge_index
    data[LANE, "left", LANE].edge_index, data[LANE, "right", LANE].edge_index = right, left
    return data


class HorizontalFlip(BaseTransform):
    """With probability ``p``, mirror the whole scene left-right (see :func:`horizontal_flip`).

    Args:
        p: probability of flipping a scenario.
    """

    def __init__(self, p: float = 0.5) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"HorizontalFlip: p={p} must lie in [0, 1]")
        self.p = p

    def forward(self, data: ScenarioData) -> ScenarioData:
        if torch.rand(()) < self.p:
            return horizontal_flip(data)
        return data

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(p={self.p})"


class AgentOcclusion(BaseTransform):
    """Hide a random ``ratio`` of the visible historical agent steps.

    ``int(ratio * V)`` of the ``V`` visible (agent, historical step) cells are drawn uniformly
    without replacement and made invisible: ``visible_mask``, ``heading_mask`` and ``velocity_mask``
    become False and position, heading and velocity 0 there, so the layout's invariants hold (no
    feature derived from a hidden step survives: the layout stores no per-step displacement).
    Future steps are never hidden.

    Args:
        ratio: fraction of the visible historical cells to hide, in ``[0, 1]``.
        keep_current_step: never hide the current step (``num_historical_steps - 1``), so each agent
            seen now keeps its anchor for prediction; HPNet hides any step (False).
    """

    def __init__(self, ratio: float, keep_current_step: bool = False) -> None:
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"AgentOcclusion: ratio={ratio} must lie in [0, 1]")
        self.ratio = ratio
        self.keep_current_step = keep_current_step

    def forward(self, data: ScenarioData) -> ScenarioData:
        agent = data[AGENT]
        num_historical_steps = int(data.num_historical_steps)
        candidates = agent.visible_mask.clone()  # [N, T]
        candidates[:, num_historical_steps - (1 if self.keep_current_step else 0) :] = False
        cells = candidates.flatten().nonzero().flatten()  # [V]
        hidden_cells = cells[torch.randperm(len(cells))[: int(self.ratio * len(cells))]]  # [K]
        hidden = torch.zeros_like(candidates).flatten()
        hidden[hidden_cells] = True
        hidden = hidden.view_as(candidates)  # [N, T]
        agent.visible_mask = agent.visible_mask & ~hidden
        for name in ("heading_mask", "velocity_mask"):
            if name in agent:
                agent[name] = agent[name] & ~hidden
        agent.position = agent.position.masked_fill(hidden[..., None], 0.0)  # [N, T, 2]
        agent.heading = agent.heading.masked_fill(hidden, 0.0)  # [N, T]
        agent.velocity = agent.velocity.masked_fill(hidden[..., None], 0.0)  # [N, T, 2]
        return data

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(ratio={self.ratio}, keep_current_step={self.keep_current_step})"


class LaneOcclusion(BaseTransform):
    """Occlude a random ``ratio`` of the lanes (HPNet's lane occlusion).

    ``int(ratio * M)`` lanes drawn uniformly get ``lane.visible_mask = False`` (combined with any
    earlier occlusion), and every lane -> lane edge whose **source** is occluded is removed, so an
    occluded lane stops being context for other lanes. Occluded lanes keep their nodes and still
    receive messages (from their pieces and visible neighbours); the model uses ``visible_mask``
    to keep them out of agent context. ``ratio = 0`` only adds an all-True mask if missing.

    Args:
        ratio: fraction of the lanes to occlude, in ``[0, 1]``.
    """

    def __init__(self, ratio: float) -> None:
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"LaneOcclusion: ratio={ratio} must lie in [0, 1]")
        self.ratio = ratio

    def forward(self, data: ScenarioData) -> ScenarioData:
        lane = data[LANE]
        num_lanes = lane.num_nodes
        visible = lane.visible_mask.clone() if "visible_mask" in lane else torch.ones(num_lanes, dtype=torch.bool)
        visible[torch.randperm(num_lanes)[: int(self.ratio * num_lanes)]] = False
        lane.visible_mask = visible  # [M]
        for relation in LANE_RELATIONS:
            store = data[LANE, relation, LANE]
            store.edge_index = store.edge_index[:, visible[store.edge_index[0]]]  # [2, E']
        return data

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(ratio={self.ratio})"


class TargetBuilder(BaseTransform):
    """Targets for a prediction at every historical step (HPNet's supervision), vectorised.

    For ``H`` historical and ``F`` future steps (``T = H + F``) and each historical step ``t``:

    .. math::
        \\text{target}_{i,t,k} = p_{i,t+1+k}, \\qquad
        \\text{target\\_mask}_{i,t,k} = v_{i,t+1+k}, \\qquad k = 0..F-1,

    .. math::
        \\text{predict\\_mask}_{i,t} = \\bigwedge_{j=t-n+1}^{t} v_{i,j} \\quad (t \\ge n - 1), \\qquad
        \\text{False for } t < n - 1,

    with positions ``p`` relative to the scene origin (no rotation), visibility ``v`` and
    ``n = num_visible_steps``. Adds ``agent.target`` ``[N, H, F, 2]`` (0 where not visible),
    ``agent.target_mask`` ``[N, H, F]`` and ``agent.predict_mask`` ``[N, H]``.

    Args:
        num_visible_steps: ``n``, how many consecutive visible steps ending at ``t`` a prediction
            at ``t`` needs (1 to ``H``).
    """

    def __init__(self, num_visible_steps: int) -> None:
        if num_visible_steps < 1:
            raise ValueError(f"TargetBuilder: num_visible_steps={num_visible_steps} must be at least 1")
        self.num_visible_steps = num_visible_steps

    def forward(self, data: ScenarioData) -> ScenarioData:
        h, f = int(data.num_historical_steps), int(data.num_future_steps)
        n = self.num_visible_steps
        if n > h:
            raise ValueError(f"TargetBuilder: num_visible_steps={n} exceeds the {h} historical steps")
        agent = data[AGENT]
        visible = agent.visible_mask  # [N, T]
        target_mask = visible[:, 1:].unfold(1, f, 1)  # [N, H, F]
        target = agent.position[:, 1:].unfold(1, f, 1).permute(0, 1, 3, 2)  # [N, H, F, 2]
        agent.target = target.masked_fill(~target_mask[..., None], 0.0).contiguous()  # [N, H, F, 2]
        agent.target_mask = target_mask.contiguous()  # [N, H, F]
        count = torch.nn.functional.pad(visible[:, :h].long().cumsum(dim=1), (1, 0))  # [N, H + 1]
        window = count[:, n:] - count[:, : h + 1 - n]  # [N, H - n + 1]: visible steps in t-n+1..t
        predict_mask = torch.zeros(visible.shape[0], h, dtype=torch.bool)  # [N, H]
        predict_mask[:, n - 1 :] = window == n
        agent.predict_mask = predict_mask
        return data

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(num_visible_steps={self.num_visible_steps})"
