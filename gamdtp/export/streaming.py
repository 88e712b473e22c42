"""The streaming step of :class:`~gamdtp.streaming.StreamingPredictor` as a function of named tensors.

:class:`~gamdtp.streaming.StreamingPredictor` keeps its caches in dicts whose keys and row counts change
from frame to frame. Exported, the step is one graph with a **fixed list of named inputs and outputs**
(:class:`StreamingProgram`), and the window bookkeeping stays outside it, in plain PyTorch
(:class:`ProgramStreamingPredictor`):

===============================================  ================================================
input                                            what it holds
===============================================  ================================================
``agent.*`` ``[N, 1, ...]``, static ``[N]``      the frame (one step) and the agents' sizes, types
``pair.*``                                       the visible agents' pairs (``P``) and the time
``lanes.*`` ``[M', ...]``                        the lane embeddings (:class:`MapProgram`, once
                                                 per scene), positions, headings, scenes
``history.*`` ``[S', ...]``                      the agent states of the last ``W_h`` frames
``history.edges``, ``historical.edges``          the temporal edges of this frame's pairs
``agent_sequences.*``, ``mode_sequences.*``      the Mamba orders (one-call sequence layouts)
``candidates.*``                                 the radius searches' candidate tables
``earlier.<key>`` ``[R', ...]``                  each Historical Prediction layer's inputs of the
                                                 last ``W_p`` frames, concatenated, oldest first
``mamba.<key>.conv``, ``mamba.<key>.ssm``        the Mamba2 caches of this frame's queries' slots
===============================================  ================================================

The outputs are the predictions (``proposal``, ``refinement`` ``[Q, F, 2]`` in the origin frame,
``logits`` ``[Q]``, ``score``), this frame's agent states (``state.*``), its records
(``record.<key>``, the rows later frames read as ``earlier.<key>``) and the new Mamba2 caches
(``next.mamba.<key>.*``). The keys (a :class:`StreamingSpec`) depend on the config only; they are found
by one eager step on the export example and written to the export's ``.json``. Run eagerly, the
program equals :class:`~gamdtp.streaming.StreamingPredictor` frame by frame (``tests/test_export.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

from gamdtp.export.example import example_scene
from gamdtp.export.inputs import (
    AGENT_FIELDS,
    AGENT_STATIC,
    LANE_FIELDS,
    OUTPUTS,
    PIECE_FIELDS,
    candidate_tensors,
    check_exportable,
    map_tensors,
    order_tensors,
)
from gamdtp.export.program import _layout, _Store, named_inputs
from gamdtp.layers.gam import SequenceLayout
from gamdtp.modules.edges import QueryLayout, RadiusCandidates
from gamdtp.modules.memory import StreamMemory
from gamdtp.modules.stage import AgentStates, LaneNodes, StageContext, TimedPoses
from gamdtp.network import GAMDTP, GAMDTPConfig
from gamdtp.streaming import Frame, FramePrediction, StreamingPredictor, window_edges

MAP_INPUTS: tuple[str, ...] = (
    *(f"lane.{name}" for name in LANE_FIELDS),
    *(f"piece.{name}" for name in PIECE_FIELDS),
    *("piece.edges", "lane.edges", "lane.edges.relation", "lane.edges.hop", "lane.visible"),
)
"""The inputs of :class:`MapProgram` (the ``lane.*`` / ``piece.*`` tensors of :func:`~gamdtp.export.inputs.map_tensors`)."""

STATE_FIELDS: tuple[str, ...] = ("embedding", "position", "heading")
"""The agent-state outputs ``state.*`` of a step (their time is the frame's)."""


@dataclass
class StreamingSpec:
    """The cache keys of a network's streaming step (they depend on its config only).

    Attributes:
        records: ``key -> (trailing shape, dtype)`` of each Historical Prediction input the step records.
        states: ``key -> (conv shape, conv dtype, ssm shape, ssm dtype)`` of each Mamba2 cache, per slot.
    """

    records: dict[str, tuple[list[int], str]]
    states: dict[str, tuple[list[int], str, list[int], str]]

    @classmethod
    def discover(cls, network: GAMDTP) -> StreamingSpec:
        """The keys of one eager :class:`~gamdtp.streaming.StreamingPredictor` step on the export example."""
        c, dtype = network.config, next(network.parameters()).dtype
        scene = _cast(example_scene(c.num_historical_steps, c.num_future_steps), dtype)
        predictor = StreamingPredictor(network, scene)
        predictor.step(Frame.from_data(scene, 0))
        (record,) = predictor.frames
        records = {
            key: _shape_dtype(value)
            for key, value in record.items()
            if key != "agent_rows" and not key.startswith("state.")
        }
        states = {key: (*_shape_dtype(conv), *_shape_dtype(ssm)) for key, (conv, ssm) in predictor.states.items()}
        return cls(dict(sorted(records.items())), dict(sorted(states.items())))

    def to_json(self) -> dict[str, Any]:
        return {"records": self.records, "states": self.states}

    @classmethod
    def from_json(cls, value: dict[str, Any]) -> StreamingSpec:
        records = {key: (list(shape), dtype) for key, (shape, dtype) in value["records"].items()}
        states = {key: (list(conv), cd, list(ssm), sd) for key, (conv, cd, ssm, sd) in value["states"].items()}
        return cls(records, states)

    def output_names(self, config: GAMDTPConfig) -> tuple[str, ...]:
        """The step's outputs: predictions, ``state.*``, ``record.<key>``, ``next.mamba.<key>.conv / .ssm``
        (an ONNX graph's names are unique: the new caches are not named as the inputs)."""
        predictions = OUTPUTS if config.use_score else OUTPUTS[:3]
        return (
            predictions
            + tuple(f"state.{name}" for name in STATE_FIELDS)
            + tuple(f"record.{key}" for key in self.records)
            + tuple(f"next.mamba.{key}.{part}" for key in self.states for part in ("conv", "ssm"))
        )


class MapProgram(nn.Module):
    """The map encoder as a function of :data:`MAP_INPUTS`: embeddings ``[M', D]`` of the visible lanes."""

    output_names: tuple[str, ...] = ("lanes.embedding",)

    def __init__(self, network: GAMDTP) -> None:
        super().__init__()
        self.network = network
        self.input_names = MAP_INPUTS

    def forward(self, *tensors: Tensor) -> tuple[Tensor]:
        x = named_inputs(self, tensors)
        lane = _Store({name[len("lane.") :]: value for name, value in x.items() if name.startswith("lane.")})
        piece = _Store({name[len("piece.") :]: value for name, value in x.items() if name.startswith("piece.")})
        embedding = self.network.map_encoder.embed(
            lane, piece, x["piece.edges"], (x["lane.edges"], x["lane.edges.relation"], x["lane.edges.hop"])
        )  # [M, D]
        return (embedding.index_select(0, x["lane.visible"]),)  # [M', D]


class StreamingProgram(nn.Module):
    """One streaming frame of ``network`` as a function of the tensors ``input_names`` (see the module
    docstring), returning :meth:`StreamingSpec.output_names`."""

    def __init__(self, network: GAMDTP, spec: StreamingSpec, input_names: Sequence[str]) -> None:
        super().__init__()
        check_exportable(network.config)
        self.network, self.spec = network, spec
        self.input_names = tuple(input_names)
        self.output_names = spec.output_names(network.config)

    def forward(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        x = named_inputs(self, tensors)
        net, c = self.network, self.network.config
        layout = QueryLayout(
            x["pair.index"], x["pair.agent"], x["pair.step"], x["pair.scene"], 1, c.num_modes, num_scenes=1
        )
        agent = _Store({name[len("agent.") :]: value for name, value in x.items() if name.startswith("agent.")})
        embedding, position, heading = net.encode_states(agent, layout.agent, layout.step)  # [P, D], [P, 2], [P]
        pairs = TimedPoses(position, heading, x["pair.time"])
        states = AgentStates(
            *(torch.cat([x[f"history.{name}"], value]) for name, value in zip(AgentStates._fields, (embedding, *pairs)))
        )  # [S' + P] the last W_h frames' states, oldest first, then this frame's
        ctx = StageContext(
            layout=layout,
            pairs=pairs,
            states=states,
            lanes=LaneNodes(*(x[f"lanes.{name}"] for name in LaneNodes._fields)),
            history_edges=x["history.edges"],
            historical_edges=x["historical.edges"],
            temporal_sequences=SequenceLayout.steps(layout.num_queries, position.device),
            agent_sequences=_layout(x, "agent_sequences"),
            mode_sequences=_layout(x, "mode_sequences"),
            candidates=RadiusCandidates(x["candidates.lanes"], x["candidates.groups"], x["candidates.pair_group"]),
        )
        written: dict[str, Tensor] = {}
        proposal, refinement, logits, score = net.decode(ctx, _TensorMemory(x, written))  # [Q, F, 2] x 2, [Q] x 2
        outputs = {"proposal": proposal, "refinement": refinement, "logits": logits, "score": score}
        outputs.update({"state.embedding": embedding, "state.position": position, "state.heading": heading})
        outputs.update(written)
        return tuple(outputs[name] for name in self.output_names)


class _TensorMemory(StreamMemory):
    """A frame's caches as the program's inputs (``earlier.<key>``, ``mamba.<key>.*``, already gathered
    for the frame's queries); what the layers record and the new caches go to ``written``."""

    def __init__(self, inputs: dict[str, Tensor], written: dict[str, Tensor], prefix: str = "") -> None:
        super().__init__(num_slots=0, slots=inputs["pair.agent"], earlier=[], record=written, prefix=prefix)
        self.inputs = inputs

    def scoped(self, name: str) -> _TensorMemory:
        return _TensorMemory(self.inputs, self.record, f"{self.prefix}{name}.")

    def mamba_state(self, key: str, mamba: nn.Module, like: Tensor) -> tuple[Tensor, Tensor]:
        key = self.prefix + key
        return self.inputs[f"mamba.{key}.conv"], self.inputs[f"mamba.{key}.ssm"]

    def set_mamba_state(self, key: str, state: tuple[Tensor, Tensor]) -> None:
        key = self.prefix + key
        for part, value in zip(("conv", "ssm"), state):
            self.record[f"next.mamba.{key}.{part}"] = value.to(self.inputs[f"mamba.{key}.{part}"].dtype)

    def with_history(self, key: str, value: Tensor) -> Tensor:
        key = self.prefix + key
        self.record[f"record.{key}"] = value
        return torch.cat([self.inputs[f"earlier.{key}"], value])  # [R' + R, ...]


Runner = Callable[[dict[str, Tensor]], dict[str, Tensor]]
"""A graph run on named tensors: the eager program or an exported file."""


class ProgramStreamingPredictor:
    """:class:`~gamdtp.streaming.StreamingPredictor`'s bookkeeping around a step graph: builds each frame's
    inputs from its caches (fixed keys, :class:`StreamingSpec`), runs ``run_step`` and stores its outputs.

    Args:
        config: the network's config. spec: its cache keys.
        scene: a one-scene ``ScenarioData`` (lanes and the static agent attributes, as for
            :class:`~gamdtp.streaming.StreamingPredictor`).
        run_map: runs :class:`MapProgram` (once, here); run_step: runs :class:`StreamingProgram`.
    """

    def __init__(
        self, config: GAMDTPConfig, spec: StreamingSpec, scene: HeteroData, run_map: Runner, run_step: Runner
    ) -> None:
        check_exportable(config)
        self.config, self.spec, self.run_step = config, spec, run_step
        agent = scene["agent"]
        self.static = {f"agent.{name}": agent[name] for name in AGENT_STATIC}
        self.focal = agent.focal_mask
        self.num_agents = int(agent.type.numel())
        lane = map_tensors(config, scene)
        visible = lane["lane.visible"]
        self.lanes = {
            "lanes.embedding": run_map({name: lane[name] for name in MAP_INPUTS})["lanes.embedding"],
            "lanes.position": lane["lane.position"].index_select(0, visible),
            "lanes.heading": lane["lane.heading"].index_select(0, visible),
            "lanes.scene": lane["lane.scene"],
        }
        self.dtype = self.lanes["lanes.embedding"].dtype
        self.reset()

    def reset(self) -> None:
        """Forget every cache (a new stream of the same scene)."""
        k, device = self.config.num_modes, self.focal.device
        self.frames: list[dict[str, Tensor]] = []  # records of the last max(W_h, W_p) frames, oldest first
        slots = self.num_agents * k
        self.states = {
            key: (
                torch.zeros(slots, *conv, dtype=getattr(torch, conv_dtype), device=device),
                torch.zeros(slots, *ssm, dtype=getattr(torch, ssm_dtype), device=device),
            )
            for key, (conv, conv_dtype, ssm, ssm_dtype) in self.spec.states.items()
        }  # zeros: a slot never seen
        self.num_frames = 0

    def inputs(self, frame: Frame) -> tuple[QueryLayout, dict[str, Tensor]]:
        """The frame's pairs and the step graph's inputs (empty when no agent is visible)."""
        c, k = self.config, self.config.num_modes
        visible = frame.visible.view(-1, 1)  # [N, 1]
        layout = QueryLayout.from_visibility(visible, torch.zeros_like(frame.visible, dtype=torch.long), k, 1)
        n = layout.agent  # [P]
        if not layout.num_pairs:
            return layout, {}
        current = {"agent_rows": layout.pair_index[:, 0]}
        history = self._window(c.history_window)
        historical = self._window(c.prediction_window)
        fields = {
            "position": frame.position,
            "velocity": frame.velocity,
            "velocity_mask": frame.visible if frame.velocity_mask is None else frame.velocity_mask,
            "heading": frame.heading,
            "heading_mask": frame.visible if frame.heading_mask is None else frame.heading_mask,
        }
        x = {f"agent.{name}": fields[name].unsqueeze(1) for name in AGENT_FIELDS}  # [N, 1, ...]
        x.update(self.static)
        x.update(
            {
                "pair.index": layout.pair_index,  # [N, 1]
                "pair.agent": n,
                "pair.step": layout.step,
                "pair.scene": layout.scene,
                "pair.time": torch.full((layout.num_pairs,), frame.timestamp, dtype=self.dtype, device=n.device),
            }
        )
        x.update(self.lanes)
        for name in AgentStates._fields:
            x[f"history.{name}"] = torch.cat([r[f"state.{name}"] for r in history] + [self._empty_state(name)])
        x["history.edges"] = window_edges(history + [current], n)
        x["historical.edges"] = window_edges(historical, n)
        x.update(order_tensors(c, layout, frame.position[n], self.focal[n]))  # time: SequenceLayout.steps
        x.update(candidate_tensors(layout, self.lanes["lanes.scene"]))
        for key, (shape, dtype) in self.spec.records.items():
            empty = torch.zeros(0, *shape, dtype=getattr(torch, dtype), device=n.device)
            x[f"earlier.{key}"] = torch.cat([r[key] for r in historical if key in r] + [empty])  # empty frames: none
        slots = self._slots(n)
        for key, (conv, ssm) in self.states.items():
            x[f"mamba.{key}.conv"], x[f"mamba.{key}.ssm"] = conv[slots], ssm[slots]
        return layout, {name: value.contiguous() for name, value in x.items()}

    @torch.no_grad()
    def step(self, frame: Frame) -> FramePrediction:
        """Predict for the visible agents of ``frame`` and advance the caches."""
        c, k = self.config, self.config.num_modes
        layout, x = self.inputs(frame)
        n, p = layout.agent, layout.num_pairs
        record = {"agent_rows": layout.pair_index[:, 0]}
        if p:
            out = self.run_step(x)
            slots = self._slots(n)
            for key, (conv, ssm) in self.states.items():
                self.states[key] = (
                    conv.index_copy(0, slots, out[f"next.mamba.{key}.conv"].to(conv.dtype)),
                    ssm.index_copy(0, slots, out[f"next.mamba.{key}.ssm"].to(ssm.dtype)),
                )
            record.update({f"state.{name}": out[f"state.{name}"] for name in STATE_FIELDS})
            record.update({key: out[f"record.{key}"] for key in self.spec.records})
        else:
            empty = torch.zeros(0, c.num_future_steps, 2, dtype=self.dtype, device=n.device)
            out = {"proposal": empty, "refinement": empty, "logits": empty[:, 0, 0], "score": empty[:, 0, 0]}
            out.update({f"state.{name}": self._empty_state(name) for name in STATE_FIELDS})
            record.update({f"state.{name}": out[f"state.{name}"] for name in STATE_FIELDS})
        record["state.time"] = torch.full((p,), frame.timestamp, dtype=self.dtype, device=n.device)
        self.frames = (self.frames + [record])[-max(c.history_window, c.prediction_window, 1) :]
        self.num_frames += 1
        per_pair = (p, k)
        return FramePrediction(
            agent=n,
            proposal=out["proposal"].reshape(*per_pair, c.num_future_steps, 2),
            refinement=out["refinement"].reshape(*per_pair, c.num_future_steps, 2),
            logits=out["logits"].reshape(per_pair),
            score=out["score"].reshape(per_pair) if c.use_score else None,
            frame_position=out["state.position"],
            frame_heading=out["state.heading"],
        )

    def _window(self, size: int) -> list[dict[str, Tensor]]:
        """The records of the last ``size`` earlier frames, oldest first."""
        return self.frames[len(self.frames) - min(size, len(self.frames)) :] if size > 0 else []

    def _slots(self, agent: Tensor) -> Tensor:
        k = self.config.num_modes
        return (agent.unsqueeze(-1) * k + torch.arange(k, device=agent.device)).reshape(-1)  # [Q]

    def _empty_state(self, name: str) -> Tensor:
        trailing = {"embedding": (self.config.hidden_dim,), "position": (2,)}.get(name, ())
        return torch.zeros(0, *trailing, dtype=self.dtype, device=self.focal.device)


def eager_streaming(network: GAMDTP, scene: HeteroData) -> ProgramStreamingPredictor:
    """:class:`ProgramStreamingPredictor` running :class:`MapProgram` and :class:`StreamingProgram`
    eagerly (what an export traces)."""
    spec = StreamingSpec.discover(network)
    map_program = MapProgram(network).eval()
    programs: dict[tuple[str, ...], StreamingProgram] = {}

    def run_map(x: dict[str, Tensor]) -> dict[str, Tensor]:
        return dict(zip(map_program.output_names, map_program(*(x[name] for name in map_program.input_names))))

    def run_step(x: dict[str, Tensor]) -> dict[str, Tensor]:
        names = tuple(x)
        if names not in programs:
            programs[names] = StreamingProgram(network, spec, names).eval()
        return dict(zip(programs[names].output_names, programs[names](*x.values())))

    return ProgramStreamingPredictor(network.config, spec, scene, run_map, run_step)


def example_step_inputs(network: GAMDTP) -> tuple[StreamingSpec, dict[str, Tensor], dict[str, Tensor]]:
    """The spec and example inputs of both streaming graphs, from the export example streamed eagerly to
    its last historical frame (every dynamic size at least 2, so that ``torch.export`` specialises none)."""
    c = network.config
    scene = example_scene(c.num_historical_steps, c.num_future_steps)
    predictor = eager_streaming(network, scene)
    for t in range(c.num_historical_steps - 1):
        predictor.step(Frame.from_data(scene, t))
    _, step_inputs = predictor.inputs(Frame.from_data(scene, c.num_historical_steps - 1))
    map_inputs = {name: value for name, value in map_tensors(c, scene).items() if name in MAP_INPUTS}
    # copies, not views (see gamdtp.export.formats.example_inputs)
    map_inputs = {name: map_inputs[name].clone() for name in MAP_INPUTS}
    return predictor.spec, map_inputs, {name: value.clone() for name, value in step_inputs.items()}


def _shape_dtype(value: Tensor) -> tuple[list[int], str]:
    """The trailing shape (after the rows) and the dtype name of a cache tensor."""
    return list(value.shape[1:]), str(value.dtype).removeprefix("torch.")


def _cast(data: HeteroData, dtype: torch.dtype) -> HeteroData:
    """``data`` with its floating-point tensors in ``dtype``."""
    for store in data.stores:
        for key, value in store.items():
            if torch.is_tensor(value) and value.is_floating_point():
                store[key] = value.to(dtype)
    return data
