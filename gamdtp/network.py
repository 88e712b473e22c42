"""The GAMDTP network (an ``nn.Module``): encoders, proposal stage, refinement stage, heads.

Pipeline for one batch of :class:`datamodules.graph.ScenarioData` (layout in ``LAYOUT.md``):

1. one prediction query per (agent ``n``, historical step ``t`` where it is visible, mode ``k``):
   predictions are made at every historical step, as in HPNet (only ``t = H - 1`` is submitted);
2. agent-state embeddings (eq. 3) and lane embeddings (eq. 4, :class:`MapEncoder`);
3. proposal stage (:class:`PredictionStage`) from learned mode tokens at the agents' poses;
4. refinement stage (same class, own weights) from the detached proposals in their anchor frame;
   it predicts offsets in that anchor frame;
5. mode logits from the refinement embeddings and, with ``use_score``, the quality score
   (:class:`QualityScore`) from the proposal embeddings.

Query-centric: the network never sees an absolute coordinate or heading (only speeds, sizes, types
and relative poses), so translating and rotating a scene moves and turns its predictions with it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch, HeteroData

from datamodules.graph import node_scenes
from datamodules.scenario import AGENT_TYPES
from gamdtp.layers.gam import FUSIONS, SequenceLayout
from gamdtp.modules.edges import (
    ORDERS,
    QueryLayout,
    mamba_orders,
    temporal_pair_edges,
    temporal_sequences,
)
from gamdtp.modules.embeddings import AgentEncoder, agent_motion_features, frame_heading
from gamdtp.modules.geometry import rotate, to_global, to_local, wrap_angle
from gamdtp.modules.heads import ProbabilityHead, ProposalEmbedding, anchor_frame
from gamdtp.modules.map_encoder import MapEncoder
from gamdtp.modules.memory import StreamMemory
from gamdtp.modules.quality import QualityScore
from gamdtp.modules.stage import AgentStates, LaneNodes, PredictionStage, QueryPoses, StageContext, TimedPoses

MAMBA_DEFAULTS: dict[str, Any] = {"expand": 1}
"""Mamba2 arguments of every GAMDTP Mamba layer unless ``GAMDTPConfig.mamba_kwargs`` overrides them."""


@dataclass
class GAMDTPConfig:
    """Hyper-parameters of :class:`GAMDTP` (defaults: the paper's / HPNet's Argoverse 1 values).

    Attributes:
        num_historical_steps: ``H`` observed steps; num_future_steps: ``F`` predicted steps.
        hidden_dim: ``D``; num_heads: attention heads; num_modes: ``K``.
        num_rep: ``N_rep`` repetitions of Agent -> Historical Prediction -> Mode GAM per stage.
        fusion: GAM fusion, ``"gate"`` (eq. 7-8), ``"attention"`` (GAT only), ``"mamba"``, ``"sum"``.
        use_score: build the quality-score head (Table 3's "Score").
        num_mamba_layers: depth of the Mamba block after the GAM modules (Table 3: 1, 3 or 5; 0 = none).
        dropout: dropout of the attention coefficients.
        lane_radius: lanes within this distance (m) of a query are its map context.
        agent_radius: agents within this distance (m) at the same step and mode interact.
        history_window: a query reads its agent's states ``t - history_window .. t`` (at most ``H``:
            a larger value is the same edges and is clamped to ``H``; default: all ``H``).
        prediction_window: the Historical Prediction GAM reads the queries of ``t - window .. t - 1``
            (at most ``H``, clamped like ``history_window``).
        lane_hops: predecessor/successor hops of the lane-lane graph.
        max_num_neighbors: optional cap of neighbours per query in the radius searches.
        mamba_kwargs: forwarded to every Mamba2 layer (``d_state``, ``head_dim``, ``expand``,
            ``recompute`` to trade training time for activation memory, ...), over
            :data:`MAMBA_DEFAULTS` (``expand=1``: the paper gives no Mamba sizes; the GAT-Mamba block it
            builds on uses ``expand=1``, which also keeps a training step at 1.2-1.4x the attention-only
            cost, against 1.5x with mamba_ssm's ``expand=2``; see the README benchmark).
        gam_residual: ``"paper"`` (eq. 8 literally, which carries ``P`` twice) or ``"single"``
            (one residual ``P``); see :class:`gamdtp.layers.GAMLayer`.
        mode_anchor_std: ``None`` (the paper, HPNet): the modes differ only by their learned tokens.
            A number: every mode also adds a learned anchor trajectory ``[F, 2]`` to its proposal (in
            the agent's frame), initialised as a straight line from 0 to an endpoint drawn from
            ``N(0, mode_anchor_std^2 I)`` metres. The winner-takes-all loss then trains each anchor on
            the futures its mode wins (an online clustering of the residuals), which keeps the modes
            apart where the tokens alone collapse to one trajectory (small training sets).
        agent_order, mode_order: the order of the Agent GAM's and the Mode GAM's Mamba sequences,
            one of :data:`~gamdtp.modules.edges.ORDERS` (``"forward"``: agents nearest the focal agent
            first, modes ``0..K-1``; ``"reverse"``; ``"bidirectional"``; ``"neighbourhood"``: each
            query's attention sources, farthest first, ending at the query). The paper fixes no order.
    """

    num_historical_steps: int = 20
    num_future_steps: int = 30
    hidden_dim: int = 128
    num_heads: int = 8
    num_modes: int = 6
    num_rep: int = 2
    fusion: str = "gate"
    use_score: bool = True
    num_mamba_layers: int = 1
    dropout: float = 0.1
    lane_radius: float = 50.0
    agent_radius: float = 50.0
    history_window: int = 50
    prediction_window: int = 50
    lane_hops: int = 4
    max_num_neighbors: int | None = None
    mamba_kwargs: dict[str, Any] | None = field(default_factory=dict)
    gam_residual: str = "paper"
    mode_anchor_std: float | None = None
    agent_order: str = "forward"
    mode_order: str = "forward"

    def __post_init__(self) -> None:
        self.mamba_kwargs = dict(self.mamba_kwargs or {})
        self.history_window = min(self.history_window, self.num_historical_steps)
        self.prediction_window = min(self.prediction_window, self.num_historical_steps)
        for name in ("agent_order", "mode_order"):
            if getattr(self, name) not in ORDERS:
                raise ValueError(f"{name} must be one of {ORDERS}, got {getattr(self, name)!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.hidden_dim % self.num_heads:
            raise ValueError(f"hidden_dim={self.hidden_dim} is not divisible by num_heads={self.num_heads}")
        for name in ("num_historical_steps", "num_future_steps", "num_modes", "num_rep"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_mamba_layers < 0:
            raise ValueError(f"num_mamba_layers must be >= 0, got {self.num_mamba_layers}")
        if self.mode_anchor_std is not None and not self.mode_anchor_std > 0:
            raise ValueError(f"mode_anchor_std must be None or > 0, got {self.mode_anchor_std}")


@dataclass
class GAMDTPOutput:
    """What :meth:`GAMDTP.forward` returns. ``N`` agents, ``H`` steps, ``K`` modes, ``F`` future steps.

    Trajectories are in the **origin frame**, the frame of ``agent.position`` and ``agent.target``
    (world coordinates minus the scene origin, not rotated). Entries of pairs without a query
    (``valid_mask`` false) are zeros.
    """

    proposal: Tensor  # [N, H, K, F, 2]
    refinement: Tensor  # [N, H, K, F, 2]
    logits: Tensor  # [N, H, K] mode logits (use softmax over K)
    score: Tensor | None  # [N, H, K] predicted quality score, None without the score head
    valid_mask: Tensor  # [N, H] bool: the agent is visible at t, so (n, t) has queries
    frame_position: Tensor  # [N, H, 2] the agent's position at t (frame of the predictions at t)
    frame_heading: Tensor  # [N, H] heading of that frame (the agent's heading, see embeddings.frame_heading)

    def trajectories(self, keep_proposal_below: float | None = None) -> Tensor:
        """The output trajectories ``[N, H, K, F, 2]``: the refinement, or, given a threshold, the
        proposal wherever the predicted quality score is below it (see :mod:`gamdtp.modules.quality`)."""
        if keep_proposal_below is None or self.score is None:
            return self.refinement
        keep = (self.score < keep_proposal_below)[..., None, None]  # [N, H, K, 1, 1]
        return torch.where(keep, self.proposal, self.refinement)


class GAMDTP(nn.Module):
    """The GAMDTP network; see the module docstring. Build with a config or its fields as kwargs."""

    def __init__(self, config: GAMDTPConfig | None = None, **kwargs: Any) -> None:
        super().__init__()
        if config is not None and kwargs:
            raise TypeError("pass either a GAMDTPConfig or keyword arguments, not both")
        self.config = config if config is not None else GAMDTPConfig(**kwargs)
        c = self.config
        self.agent_encoder = AgentEncoder(c.hidden_dim, len(AGENT_TYPES))
        self.map_encoder = MapEncoder(c.hidden_dim, c.num_heads, c.dropout, c.lane_hops)
        self.mode_tokens = nn.Embedding(c.num_modes, c.hidden_dim)
        nn.init.normal_(self.mode_tokens.weight, std=0.02)
        self.mode_anchors = None
        if c.mode_anchor_std is not None:
            endpoints = torch.randn(c.num_modes, 1, 2) * c.mode_anchor_std  # [K, 1, 2]
            ramp = torch.arange(1, c.num_future_steps + 1).view(1, -1, 1) / c.num_future_steps  # [1, F, 1]
            self.mode_anchors = nn.Parameter(endpoints * ramp)  # [K, F, 2], agent frame
            self.mode_anchors._no_weight_decay = True  # type: ignore[attr-defined]
        mamba_kwargs = {**MAMBA_DEFAULTS, **c.mamba_kwargs}
        stage = {
            "hidden_dim": c.hidden_dim,
            "num_heads": c.num_heads,
            "num_future_steps": c.num_future_steps,
            "num_rep": c.num_rep,
            "fusion": c.fusion,
            "dropout": c.dropout,
            "num_mamba_layers": c.num_mamba_layers,
            "lane_radius": c.lane_radius,
            "agent_radius": c.agent_radius,
            "max_num_neighbors": c.max_num_neighbors,
            "mamba_kwargs": mamba_kwargs,
            "gam_residual": c.gam_residual,
            "agent_order": c.agent_order,
            "mode_order": c.mode_order,
        }
        self.proposal = PredictionStage(**stage)
        self.refinement = PredictionStage(**stage)
        self.proposal_embedding = ProposalEmbedding(c.num_future_steps, c.hidden_dim)
        self.probability_head = ProbabilityHead(c.hidden_dim)
        self.quality_score = QualityScore(c.hidden_dim, mamba_kwargs) if c.use_score else None

    def hparams_dict(self) -> dict[str, Any]:
        """The config as a plain dict (for logging and checkpoints)."""
        return asdict(self.config)

    def forward(self, data: HeteroData) -> GAMDTPOutput:
        ctx = self.encode(data)
        layout = ctx.layout
        proposal, refinement, logits, score = self.decode(ctx)
        dense = partial(_to_dense, layout=layout)
        return GAMDTPOutput(
            proposal=dense(proposal),
            refinement=dense(refinement),
            logits=dense(logits),
            score=None if score is None else dense(score),
            valid_mask=layout.pair_index >= 0,
            frame_position=_pairs_to_dense(ctx.pairs.position, layout),
            frame_heading=_pairs_to_dense(ctx.pairs.heading, layout),
        )

    def decode(
        self, ctx: StageContext, memory: StreamMemory | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Both stages and the heads on the queries of ``ctx``: proposal and refinement ``[Q, F, 2]``
        in the origin frame, logits ``[Q]`` and the quality score ``[Q]`` (or None). ``memory``:
        streaming inference of one frame (:mod:`gamdtp.streaming`)."""
        layout = ctx.layout
        frame_position = layout.expand(ctx.pairs.position)  # [Q, 2]
        frame_heading = layout.expand(ctx.pairs.heading)  # [Q]
        queries = self.mode_tokens.weight.repeat(layout.num_pairs, 1)  # [Q, D]
        scoped = (lambda name: None) if memory is None else memory.scoped
        proposal_embedding, proposal = self.proposal(
            queries, QueryPoses(ctx.pairs.position, ctx.pairs.heading, shared_over_modes=True), ctx, scoped("proposal")
        )  # [Q, D], [Q, F, 2]
        if self.mode_anchors is not None:
            proposal = (proposal.view(layout.num_pairs, layout.num_modes, -1, 2) + self.mode_anchors).flatten(0, 1)
        refinement_embedding, refinement = self._refine(
            proposal.detach(), frame_position, frame_heading, ctx, scoped("refinement")
        )
        score = None
        if self.quality_score is not None:
            score = self.quality_score(proposal_embedding.detach(), ctx.temporal_sequences.sequences, memory)  # [Q]
        return (
            to_global(proposal, frame_position, frame_heading),
            to_global(refinement, frame_position, frame_heading),
            self.probability_head(refinement_embedding),
            score,
        )

    def _refine(
        self,
        proposal: Tensor,
        frame_position: Tensor,
        frame_heading: Tensor,
        ctx: StageContext,
        memory: StreamMemory | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Refinement in the anchor frame; returns embeddings ``[Q, D]`` and trajectories ``[Q, F, 2]``
        in the query (agent) frame, = proposal + offset."""
        anchor_position, anchor_heading = anchor_frame(proposal)  # [Q, 2], [Q] in the agent frame
        in_anchor = to_local(proposal, anchor_position, anchor_heading)  # [Q, F, 2]
        poses = QueryPoses(
            frame_position + rotate(anchor_position, frame_heading),
            wrap_angle(frame_heading + anchor_heading),
            shared_over_modes=False,
        )
        embedding, offset = self.refinement(self.proposal_embedding(in_anchor), poses, ctx, memory)  # [Q, D], [Q, F, 2]
        return embedding, to_global(in_anchor + offset, anchor_position, anchor_heading)

    def encode(self, data: HeteroData) -> StageContext:
        """Queries, agent-state and lane embeddings, and the stage-independent graphs and orders."""
        c, agent = self.config, data["agent"]
        h = c.num_historical_steps
        if agent.position.size(1) < h:
            raise ValueError(
                f"the model expects {h} historical steps, the data has only {agent.position.size(1)} steps"
            )
        scene = node_scenes(agent)
        layout = QueryLayout.from_visibility(agent.visible_mask[:, :h], scene, c.num_modes, _num_scenes(data))
        n, t = layout.agent, layout.step
        embedding, position, heading = self.encode_states(agent, n, t)  # [P, D], [P, 2], [P]
        pairs = TimedPoses(position, heading, data.timestamps.view(layout.num_scenes, -1)[layout.scene, t])  # [P]
        return self.stage_context(
            layout,
            pairs=pairs,
            focal=agent.focal_mask[n],
            states=AgentStates(embedding, *pairs),  # the agent-state nodes are the pairs
            lanes=LaneNodes(*self.encode_map(data)),
            history_edges=temporal_pair_edges(layout, 0, c.history_window),
            historical_edges=temporal_pair_edges(layout, 1, c.prediction_window),
            temporal_sequences=temporal_sequences(layout),
        )

    def stage_context(
        self,
        layout: QueryLayout,
        *,
        pairs: TimedPoses,
        focal: Tensor,
        states: AgentStates,
        lanes: LaneNodes,
        history_edges: Tensor,
        historical_edges: Tensor,
        temporal_sequences: Tensor,
    ) -> StageContext:
        """The :class:`StageContext` of the queries of ``layout``, with the Agent and Mode GAMs' Mamba
        orders of the config (from the pairs' positions and ``focal [P]``, the pairs' focal flags); every
        order comes with its :class:`~gamdtp.layers.gam.SequenceLayout`, built here once for all the
        layers of both stages that scan it.

        The one builder of both passes: the full pass (:meth:`encode`: every pair of the history,
        ``states`` = the pairs) and streaming (:class:`~gamdtp.streaming.StreamingPredictor`: the
        current frame's pairs, ``states`` and ``historical_edges`` over the cached frames). Shapes:
        see :class:`StageContext`."""
        c = self.config
        agent_order, mode_order = mamba_orders(layout, pairs.position, focal, c.agent_order, c.mode_order)

        def sequence_layout(sequences: Tensor | None) -> SequenceLayout | None:
            return None if sequences is None else SequenceLayout(sequences, layout.num_queries)

        return StageContext(
            layout=layout,
            pairs=pairs,
            states=states,
            lanes=lanes,
            history_edges=history_edges,
            historical_edges=historical_edges,
            temporal_sequences=SequenceLayout(temporal_sequences, layout.num_queries),
            agent_sequences=sequence_layout(agent_order),
            mode_sequences=sequence_layout(mode_order),
        )

    def encode_states(self, agent: Any, n: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. 3 for the agent states ``(n [P], t [P])`` of an ``agent`` store (any object with its
        ``[N, T]`` attributes): embeddings ``[P, D]``, positions ``[P, 2]`` and frame headings ``[P]``."""
        position, velocity = agent.position[n, t], agent.velocity[n, t]  # [P, 2], [P, 2]
        velocity_known = _mask(agent, "velocity_mask")[n, t]  # [P]
        heading = frame_heading(
            agent.heading[n, t], _mask(agent, "heading_mask")[n, t], velocity, velocity_known
        )  # [P]
        motion = agent_motion_features(
            velocity, heading, velocity_known, agent.length[n], agent.width[n], agent.size_mask[n]
        )  # [P, 7]
        return self.agent_encoder(motion, agent.type[n]), position, heading

    def encode_map(self, data: HeteroData) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Eq. 4 and the map encoder: embeddings ``[M', D]``, positions, headings and scenes of the
        visible lanes."""
        lane = data["lane"]
        device = lane.position.device
        lane_keep = lane.get("visible_mask", torch.ones(lane.num_nodes, dtype=torch.bool, device=device))  # [M]
        lane_scene = node_scenes(lane)  # [M]
        embedding = self.map_encoder(data)[lane_keep]  # [M', D]
        return embedding, lane.position[lane_keep], lane.heading[lane_keep], lane_scene[lane_keep]


def _num_scenes(data: HeteroData) -> int:
    return int(data.num_graphs) if isinstance(data, Batch) else 1


def _mask(agent: Any, name: str) -> Tensor:
    """An optional ``[N, T]`` mask of the agent store (``visible_mask`` where it is absent)."""
    value = agent.get(name, None)
    return agent.visible_mask if value is None else value


def _to_dense(values: Tensor, layout: QueryLayout) -> Tensor:
    """Query values ``[Q, ...]`` -> ``[N, H, K, ...]`` (zeros where there is no query)."""
    per_pair = values.view(layout.num_pairs, layout.num_modes, *values.shape[1:])  # [P, K, ...]
    out = values.new_zeros(layout.pair_index.size(0), layout.num_steps, *per_pair.shape[1:])  # [N, H, K, ...]
    out[layout.agent, layout.step] = per_pair
    return out


def _pairs_to_dense(values: Tensor, layout: QueryLayout) -> Tensor:
    """Pair values ``[P, ...]`` -> ``[N, H, ...]`` (zeros where there is no pair)."""
    out = values.new_zeros(layout.pair_index.size(0), layout.num_steps, *values.shape[1:])  # [N, H, ...]
    out[layout.agent, layout.step] = values
    return out
