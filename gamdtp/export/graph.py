"""The exported part of GAMDTP: :class:`SceneGraph`, the network's forward pass on :func:`prepare`'s tensors.

It runs the network's own modules (:meth:`GAMDTP.encode_states`, :meth:`MapEncoder.embed`,
:meth:`GAMDTP.decode`) on a :class:`~gamdtp.modules.stage.StageContext` built from the inputs, with
the radius searches of :mod:`gamdtp.export.search`. Under ``torch.export`` the network's Mamba2
layers take their export path (one chunk, no compaction of masks: the sequences from
:func:`prepare` are right-padded and cover every query).

Outputs, per pair ``p = (pair_agent[p], pair_step[p])`` (``K`` modes, ``F`` future steps, origin frame):
``proposal [P, K, F, 2]``, ``refinement [P, K, F, 2]``, ``logits [P, K]``, ``score [P, K]`` (only with
the score head), ``frame_position [P, 2]``, ``frame_heading [P]``.
"""

from __future__ import annotations

from functools import partial

import torch
from torch import Tensor, nn

from gamdtp.export.prepare import INPUT_NAMES
from gamdtp.export.search import dense_grouped_radius, dense_grouped_radius_graph
from gamdtp.modules.edges import QueryLayout
from gamdtp.modules.stage import StageContext
from gamdtp.network import GAMDTP


class Fields:
    """The inputs of one prefix (``agent_``, ``lane_``, ``piece_``) as attributes, like a PyG store."""

    def __init__(self, inputs: dict[str, Tensor], prefix: str, **extra: Tensor) -> None:
        self._values = {name[len(prefix) :]: value for name, value in inputs.items() if name.startswith(prefix)}
        self._values.update(extra)

    def __getattr__(self, name: str) -> Tensor:
        try:
            return self.__dict__["_values"][name]
        except KeyError:
            raise AttributeError(name) from None

    def get(self, name: str, default: Tensor) -> Tensor:
        return self._values.get(name, default)


def output_names(model: GAMDTP) -> tuple[str, ...]:
    """The names of :class:`SceneGraph`'s outputs, in order."""
    score = ("score",) if model.quality_score is not None else ()
    return (
        "proposal",
        "refinement",
        "logits",
        *score,
        "frame_position",
        "frame_heading",
    )


class SceneGraph(nn.Module):
    """``forward(*inputs)`` in the order of :data:`INPUT_NAMES` -> the outputs of :func:`output_names`."""

    def __init__(self, model: GAMDTP) -> None:
        super().__init__()
        if model.config.max_num_neighbors is not None:
            raise ValueError(
                f"max_num_neighbors={model.config.max_num_neighbors}: the exported network supports only None "
                "(no cap on the neighbours of a radius search)"
            )
        self.model = model.eval()

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        x = dict(zip(INPUT_NAMES, inputs, strict=True))
        model, c = self.model, self.model.config
        n, t = x["pair_agent"], x["pair_step"]
        # visible_mask: only the default of the masks encode_states reads, which are all given
        agent = Fields(x, "agent_", visible_mask=x["agent_velocity_mask"])
        embedding, position, heading = model.encode_states(agent, n, t)  # [P, D], [P, 2], [P]
        time = x["timestamps"][t]  # [P]
        lane = Fields(x, "lane_")
        lanes = model.map_encoder.embed(
            lane,
            Fields(x, "piece_"),
            x["piece_edges"],
            x["lane_edges"],
            x["lane_relation"],
            x["lane_hop"],
        )  # [M, D]
        keep = x["lane_keep"]  # [M']
        num_agents = x["agent_type"].size(0)
        layout = QueryLayout(
            pair_index=torch.full((num_agents, c.num_historical_steps), -1, dtype=torch.long),
            agent=n,
            step=t,
            scene=torch.zeros_like(n),
            num_steps=c.num_historical_steps,
            num_modes=c.num_modes,
            num_scenes=1,
        )
        ctx = StageContext(
            layout=layout,
            pair_position=position,
            pair_heading=heading,
            pair_time=time,
            state_embedding=embedding,
            state_position=position,
            state_heading=heading,
            state_time=time,
            lane_embedding=lanes[keep],
            lane_position=lane.position[keep],
            lane_heading=lane.heading[keep],
            lane_scene=torch.zeros_like(keep),
            history_edges=x["history_edges"],
            historical_edges=x["historical_edges"],
            temporal_sequences=x["temporal_sequences"],
            agent_sequences=x["agent_sequences"],
            mode_sequences=_mode_sequences(n.size(0), c.num_modes, c.mode_order),
            # one scene: lanes all in group 0; agents grouped by step (proposal) or by step and mode
            radius=partial(dense_grouped_radius, num_groups=1),
            radius_graph=partial(
                dense_grouped_radius_graph, num_groups=c.num_historical_steps * c.num_modes, width=num_agents
            ),
        )
        proposal, refinement, logits, score = model.decode(ctx)
        pairs = (n.size(0), c.num_modes)
        per_pair = [
            proposal.view(*pairs, -1, 2),
            refinement.view(*pairs, -1, 2),
            logits.view(pairs),
        ]
        if score is not None:
            per_pair.append(score.view(pairs))
        return (*per_pair, position, heading)


def _mode_sequences(num_pairs: Tensor | int, num_modes: int, order: str) -> Tensor:
    """The Mode GAM's sequences ``[P, K]`` by index arithmetic (as :func:`gamdtp.modules.edges.mamba_orders`)."""
    modes = torch.arange(num_pairs * num_modes).view(-1, num_modes)  # [P, K]
    return modes.flip(1) if order == "reverse" else modes
