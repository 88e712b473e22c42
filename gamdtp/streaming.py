"""Streaming (online) inference: one new frame of a scene at a time, with the recurrent states reused.

A full forward pass predicts at every historical step; re-running it whenever a frame arrives costs
the whole history again. :class:`StreamingPredictor` instead processes only the queries of the new
frame and carries, from frame to frame (see :mod:`gamdtp.modules.memory` for the causality audit):

==========================================  =====================================================
cached                                      read by
==========================================  =====================================================
Mamba2 caches ``(conv, ssm)`` per agent     the temporal Mamba branch of both stages' history and
slot and mode                               lane GAM layers and Historical Prediction GAM layers,
                                            the final Mamba block, the quality score
agent-state embeddings, poses and times     the history attention (``t - W_h .. t``)
of the last ``W_h`` frames
each Historical Prediction GAM layer's      its attention over ``t - W_p .. t - 1`` (the
inputs, and the queries' poses and times,   historical predictions of earlier frames)
of the last ``W_p`` frames (both stages)
the lane embeddings (map encoder)           computed once per scene
==========================================  =====================================================

Everything else (agent GAM and its Mamba along the agents of one step, mode GAM, lane edges,
agent-agent radius graph, heads) depends on the current frame only. The predictions of frame ``t``
equal those of :class:`~gamdtp.network.GAMDTP` over the whole history at step ``t`` (the network is
causal along time; ``tests/test_streaming.py`` checks it to 1e-9 in float64), for any number of
frames (also beyond ``num_historical_steps``: nothing depends on the history length, the windows
slide).

Agents are *slots*: the scene's ``N`` agent rows (the ``agent`` store of the scene given to the
constructor supplies the static attributes: type, size, focal flag); a frame says which slots are
visible. A slot that is not visible is skipped (its caches wait, exactly as the full pass skips an
invisible step). One scene per predictor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from gamdtp.modules.edges import QueryLayout
from gamdtp.modules.memory import StreamMemory
from gamdtp.modules.stage import AgentStates, LaneNodes, TimedPoses
from gamdtp.network import GAMDTP


@dataclass
class Frame:
    """One observed frame of a scene with ``N`` agent slots, in the scene's origin frame.

    ``position [N, 2]``, ``velocity [N, 2]``, ``heading [N]``, ``visible [N]`` bool, ``timestamp``
    (seconds), optional ``heading_mask`` / ``velocity_mask`` ``[N]`` (default: ``visible``).
    """

    position: Tensor
    velocity: Tensor
    heading: Tensor
    visible: Tensor
    timestamp: float
    heading_mask: Tensor | None = None
    velocity_mask: Tensor | None = None

    @classmethod
    def from_data(cls, data: HeteroData, t: int) -> Frame:
        """Step ``t`` of a one-scene :class:`~datamodules.graph.ScenarioData`."""
        agent = data["agent"]

        def mask(name: str) -> Tensor:
            return agent.get(name, agent.visible_mask)[:, t]

        return cls(
            position=agent.position[:, t],
            velocity=agent.velocity[:, t],
            heading=agent.heading[:, t],
            visible=agent.visible_mask[:, t],
            timestamp=float(data.timestamps.view(-1)[t]),
            heading_mask=mask("heading_mask"),
            velocity_mask=mask("velocity_mask"),
        )


@dataclass
class FramePrediction:
    """Predictions of one frame for its ``P`` visible agents (``K`` modes, ``F`` steps), origin frame."""

    agent: Tensor  # [P] agent slots
    proposal: Tensor  # [P, K, F, 2]
    refinement: Tensor  # [P, K, F, 2]
    logits: Tensor  # [P, K]
    score: Tensor | None  # [P, K]
    frame_position: Tensor  # [P, 2]
    frame_heading: Tensor  # [P]


class _FrameAgent:
    """The current frame as a one-step ``agent`` store for :meth:`GAMDTP.encode_states`."""

    def __init__(self, frame: Frame, static: Any) -> None:
        self.position = frame.position.unsqueeze(1)  # [N, 1, 2]
        self.velocity = frame.velocity.unsqueeze(1)  # [N, 1, 2]
        self.heading = frame.heading.unsqueeze(1)  # [N, 1]
        self.visible_mask = frame.visible.unsqueeze(1)  # [N, 1]
        self._masks = {
            name: value.unsqueeze(1)
            for name, value in (("heading_mask", frame.heading_mask), ("velocity_mask", frame.velocity_mask))
            if value is not None
        }
        self.type, self.length, self.width, self.size_mask = static.type, static.length, static.width, static.size_mask

    def get(self, name: str, default: Tensor) -> Tensor:
        return self._masks.get(name, default)


class StreamingPredictor:
    """Online GAMDTP predictor of one scene; see the module docstring.

    Args:
        model: a trained :class:`~gamdtp.network.GAMDTP` (put in eval mode).
        scene: a one-scene :class:`~datamodules.graph.ScenarioData` (or any ``HeteroData`` with the
            same ``lane`` / ``lane_piece`` stores and the static ``agent`` attributes ``type``,
            ``length``, ``width``, ``size_mask``, ``focal_mask``); its agent trajectories are not read.
    """

    def __init__(self, model: GAMDTP, scene: HeteroData) -> None:
        self.model = model.eval()
        self.static = scene["agent"]
        self.num_agents = int(self.static.type.numel())
        with torch.no_grad():
            self.lanes = LaneNodes(*model.encode_map(scene))
        self.reset()

    def reset(self) -> None:
        """Forget every cache (a new stream of the same scene)."""
        self.frames: list[dict[str, Tensor]] = []  # records of the last max(W_h, W_p) frames, oldest first
        self.states: dict[str, tuple[Tensor, Tensor]] = {}
        self.num_frames = 0

    @torch.no_grad()
    def step(self, frame: Frame) -> FramePrediction:
        """Predict for the visible agents of ``frame`` and advance the caches."""
        c, k = self.model.config, self.model.config.num_modes
        device = frame.position.device
        visible = frame.visible.view(-1, 1)  # [N, 1]
        layout = QueryLayout.from_visibility(visible, torch.zeros_like(frame.visible, dtype=torch.long), k, 1)
        n = layout.agent  # [P]
        embedding, position, heading = self.model.encode_states(_FrameAgent(frame, self.static), n, layout.step)
        pairs = TimedPoses(position, heading, torch.full_like(heading, frame.timestamp))  # [P]
        record = {"agent_rows": layout.pair_index[:, 0]}  # this frame's cache entries
        record.update((f"state.{name}", value) for name, value in AgentStates(embedding, *pairs)._asdict().items())
        history = self._window(c.history_window, include_current=True, record=record)
        historical = self._window(c.prediction_window, include_current=False, record=record)
        states = (torch.cat([rows[f"state.{name}"] for rows in history]) for name in AgentStates._fields)
        ctx = self.model.stage_context(
            layout,
            pairs=pairs,
            focal=self.static.focal_mask[n],
            states=AgentStates(*states),  # [S] the last W_h frames' states, oldest first, then this frame's
            lanes=self.lanes,
            history_edges=window_edges(history, n),
            historical_edges=window_edges(historical, n),
            temporal_sequences=torch.arange(layout.num_queries, device=device).view(-1, 1),
        )
        slots = (n.unsqueeze(-1) * k + torch.arange(k, device=device)).reshape(-1)  # [Q]
        memory = StreamMemory(self.num_agents * k, slots, historical, record, self.states)
        if layout.num_pairs:
            proposal, refinement, logits, score = self.model.decode(ctx, memory)
        else:
            proposal = refinement = position.new_zeros(0, c.num_future_steps, 2)
            logits, score = position.new_zeros(0), None if self.model.quality_score is None else position.new_zeros(0)
        self.frames = (self.frames + [record])[-max(c.history_window, c.prediction_window, 1) :]
        self.num_frames += 1
        per_pair = (layout.num_pairs, k)
        return FramePrediction(
            agent=n,
            proposal=proposal.view(*per_pair, c.num_future_steps, 2),
            refinement=refinement.view(*per_pair, c.num_future_steps, 2),
            logits=logits.view(per_pair),
            score=None if score is None else score.view(per_pair),
            frame_position=position,
            frame_heading=heading,
        )

    def _window(self, size: int, include_current: bool, record: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        """The records of the last ``size`` earlier frames (oldest first), then ``record`` if asked."""
        earlier = self.frames[len(self.frames) - min(size, len(self.frames)) :] if size > 0 else []
        return earlier + ([record] if include_current else [])


def window_edges(records: list[dict[str, Tensor]], agent: Tensor) -> Tensor:
    """Edges from the rows of the current agents ``agent [P]`` in the concatenated rows of the frame
    ``records`` (in order) to the current pairs ``0..P-1``. ``[2, E]``."""
    sources, targets, offset = [], [], 0
    dst = torch.arange(agent.numel(), device=agent.device)  # [P]
    for record in records:
        rows = record["agent_rows"][agent]  # [P] row of each current agent in that frame, -1 if unseen
        seen = rows >= 0
        sources.append(rows[seen] + offset)
        targets.append(dst[seen])
        offset += int((record["agent_rows"] >= 0).sum())
    return torch.stack([torch.cat(sources + [dst[:0]]), torch.cat(targets + [dst[:0]])])
