"""``GAMDTPProgram``: the GAMDTP network as one function of the plain tensors of :func:`~gamdtp.export.prepare`.

This is the module that ``torch.export`` traces (and the ONNX exporter after it). Its forward holds
every learned operation of :class:`~gamdtp.network.GAMDTP` and both stages' radius searches
(:func:`~gamdtp.modules.edges.candidate_radius` over the prepared candidate tables) and no step whose
shapes depend on the values of its inputs other than those searches' edge counts, so one exported
graph serves scenes of every size. Run eagerly it equals ``GAMDTP.forward`` on the same scene (the
tests check both).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from gamdtp.export.inputs import OUTPUTS, check_exportable
from gamdtp.layers.gam import SequenceLayout
from gamdtp.modules.edges import QueryLayout, RadiusCandidates
from gamdtp.modules.stage import AgentStates, LaneNodes, StageContext, TimedPoses
from gamdtp.network import GAMDTP, _to_dense


class _Store(dict):
    """A dict read as attributes, standing in for a PyG node store (``store.position``, ``store.get``)."""

    def __getattr__(self, name: str) -> Tensor:
        try:
            return self[name]
        except KeyError as missing:
            raise AttributeError(name) from missing


class GAMDTPProgram(nn.Module):
    """``network`` as a function of the tensors named ``input_names`` (the keys of a prepared dict, in
    that order) returning :data:`~gamdtp.export.inputs.OUTPUTS` (without ``score`` when the network has
    no quality-score head), in the network's dtype."""

    def __init__(self, network: GAMDTP, input_names: Sequence[str]) -> None:
        super().__init__()
        check_exportable(network.config)
        self.network = network
        self.input_names = tuple(input_names)
        self.output_names = OUTPUTS if network.quality_score is not None else OUTPUTS[:3]

    def forward(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        x = named_inputs(self, tensors)
        net, c = self.network, self.network.config
        layout = QueryLayout(
            pair_index=x["pair.index"],
            agent=x["pair.agent"],
            step=x["pair.step"],
            scene=x["pair.scene"],
            num_steps=c.num_historical_steps,
            num_modes=c.num_modes,
            num_scenes=x["candidates.lanes"].size(0),
        )
        agent = _Store({name[len("agent.") :]: value for name, value in x.items() if name.startswith("agent.")})
        embedding, position, heading = net.encode_states(agent, layout.agent, layout.step)  # [P, D], [P, 2], [P]
        pairs = TimedPoses(position, heading, x["pair.time"])
        lane = _Store({name[len("lane.") :]: value for name, value in x.items() if name.startswith("lane.")})
        piece = _Store({name[len("piece.") :]: value for name, value in x.items() if name.startswith("piece.")})
        lane_embedding = net.map_encoder.embed(
            lane, piece, x["piece.edges"], (x["lane.edges"], x["lane.edges.relation"], x["lane.edges.hop"])
        )  # [M, D]
        visible = x["lane.visible"]  # [M']
        lanes = LaneNodes(
            lane_embedding.index_select(0, visible),
            lane.position.index_select(0, visible),
            lane.heading.index_select(0, visible),
            x["lane.scene"],
        )
        ctx = StageContext(
            layout=layout,
            pairs=pairs,
            states=AgentStates(embedding, *pairs),
            lanes=lanes,
            history_edges=x["history.edges"],
            historical_edges=x["historical.edges"],
            temporal_sequences=_layout(x, "temporal"),
            agent_sequences=_layout(x, "agent_sequences"),
            mode_sequences=_layout(x, "mode_sequences"),
            candidates=RadiusCandidates(x["candidates.lanes"], x["candidates.groups"], x["candidates.pair_group"]),
        )
        proposal, refinement, logits, score = net.decode(ctx)  # [Q, F, 2] x 2, [Q], [Q] | None
        outputs = (_to_dense(proposal, layout), _to_dense(refinement, layout), _to_dense(logits, layout))
        if score is not None:
            outputs += (_to_dense(score, layout),)
        return outputs


def named_inputs(program: nn.Module, tensors: Sequence[Tensor]) -> dict[str, Tensor]:
    """A program's positional ``tensors`` by its ``input_names``."""
    if len(tensors) != len(program.input_names):
        raise ValueError(f"{type(program).__name__} takes {len(program.input_names)} tensors, got {len(tensors)}")
    return dict(zip(program.input_names, tensors))


def _layout(x: dict[str, Tensor], name: str) -> SequenceLayout:
    prefix = f"{name}."
    return SequenceLayout.from_tensors(
        {key[len(prefix) :]: value for key, value in x.items() if key.startswith(prefix)}
    )
