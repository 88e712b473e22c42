"""The exported streaming step (issue 18, item 2) equals :class:`~gamdtp.streaming.StreamingPredictor` frame by frame.

Fast tests run the step program eagerly (float64, exact) against the streaming predictor, check that its fixed cache
keys are the predictor's, and check the traceable forms it adds. The export tests export the step and the map encoder
once per format (``gamdtp export --streaming``) and stream generated scenes of other sizes (one agent, no lanes, frames
with nobody visible, more frames than the history) and one real scene of each dataset through them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from gamdtp.export import MapProgram, ProgramStreamingPredictor, StreamingProgram, StreamingSpec
from gamdtp.export.formats import ExportedGAMDTP, ExportedStreaming, ExportTraces, export_network
from gamdtp.export.streaming import eager_streaming, example_step_inputs
from gamdtp.layers.gam import SequenceLayout
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.network import GAMDTP, GAMDTPConfig
from gamdtp.streaming import Frame, FramePrediction, StreamingPredictor
from tests.test_export import AOTI, EXPORT_NET, EXPORTED, TOLERANCE, _eager, _scene
from tests.test_network import real_samples
from tests.test_streaming import _double

FIELDS = ("proposal", "refinement", "logits", "score", "frame_position", "frame_heading")


def _frames(data, steps: int | None = None) -> list[Frame]:
    """Every step of ``data`` (history and future: more frames than H), with nobody visible at frame 2 and only the
    first visible agent at frame 4."""
    frames = []
    for t in range(data["agent"].position.size(1) if steps is None else steps):
        frame = Frame.from_data(data, t)
        if t == 2:
            frame.visible = torch.zeros_like(frame.visible)
        elif t == 4 and frame.visible.any():
            only = torch.zeros_like(frame.visible)
            only[frame.visible.nonzero()[0]] = True
            frame.visible = only
        frames.append(frame)
    return frames


def _assert_equal(expected: FramePrediction, got: FramePrediction, atol: float, where: object) -> int:
    assert torch.equal(expected.agent, got.agent), where
    for name in FIELDS:
        a, b = getattr(expected, name), getattr(got, name)
        if a is None:
            assert b is None, (name, where)
            continue
        assert a.shape == b.shape, (name, where)
        assert torch.allclose(a, b.to(a.dtype), atol=atol, rtol=0), (name, where, float((a - b).abs().max()))
    return expected.agent.numel()


def _stream_both(network: GAMDTP, data, predictor: ProgramStreamingPredictor, atol: float, steps: int | None = None):
    reference = StreamingPredictor(network, data)
    compared = 0
    for t, frame in enumerate(_frames(data, steps)):
        compared += _assert_equal(reference.step(frame), predictor.step(frame), atol, t)
    return compared


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"agent_order": "reverse", "mode_order": "reverse"},
        {"agent_order": "bidirectional", "mode_order": "bidirectional", "num_rep": 2, "num_mamba_layers": 2},
        {"history_window": 2, "prediction_window": 3},
        {"fusion": "attention", "num_mamba_layers": 0, "use_score": False},  # the HPNet configuration
    ],
)
def test_the_step_program_equals_the_streaming_predictor_float64(overrides: dict) -> None:
    torch.manual_seed(0)
    network = GAMDTP(GAMDTPConfig(**{**EXPORT_NET, **overrides})).double().eval()
    for data in (_scene(3, 6), _scene(4, 1), _scene(5, 3, num_lanes=0)):
        data = _double(Batch.from_data_list([data]))
        assert _stream_both(network, data, eager_streaming(network, data), atol=1e-9) > 0


def test_the_spec_holds_every_cache_key_of_the_streaming_predictor() -> None:
    torch.manual_seed(0)
    network = GAMDTP(GAMDTPConfig(**{**EXPORT_NET, "num_rep": 2, "num_mamba_layers": 2})).eval()
    data = Batch.from_data_list([_scene(3, 6)])
    predictor = StreamingPredictor(network, data)
    for frame in _frames(data, 4):
        predictor.step(frame)
    spec = StreamingSpec.discover(network)
    recorded = set().union(*predictor.frames) - {"agent_rows"}
    assert set(spec.records) == {key for key in recorded if not key.startswith("state.")}
    assert set(spec.states) == set(predictor.states)
    for key, (conv, ssm) in predictor.states.items():
        assert spec.states[key] == (list(conv.shape[1:]), "float32", list(ssm.shape[1:]), "float32")
    assert StreamingSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec
    names = spec.output_names(network.config)
    assert len(names) == len(set(names)) == 4 + 3 + len(spec.records) + 2 * len(spec.states)


def test_the_step_example_has_no_dynamic_dimension_below_two() -> None:
    """The streaming step's only size-1 dimensions are the ones it always has: one step, one scene, one group."""
    spec, map_inputs, step_inputs = example_step_inputs(GAMDTP(GAMDTPConfig(**EXPORT_NET)).eval())
    always_one = {(name, 1) for name in step_inputs if name.startswith("agent.") or name == "pair.index"}
    always_one |= {("candidates.lanes", 0), ("candidates.groups", 0)}
    for name, value in {**map_inputs, **step_inputs}.items():
        for dim, size in enumerate(value.shape):
            assert size >= 2 or (name, dim) in always_one, (name, tuple(value.shape))
    assert all(f"earlier.{key}" in step_inputs for key in spec.records)


def test_one_step_layout_is_one_mamba_step_per_node() -> None:
    """``SequenceLayout.steps`` in a GAM layer: each node one Mamba2 step from its own caches, as a length-1 scan."""
    torch.manual_seed(0)
    mamba = Mamba2(16, d_state=8, head_dim=8, expand=1).double().eval()
    h = torch.randn(5, 16, dtype=torch.float64)
    state = mamba.allocate_state(5, dtype=torch.float64)
    state = (torch.randn_like(state[0]), torch.randn_like(state[1]))
    layout = SequenceLayout.steps(5)
    assert layout.one_step and torch.equal(layout.sequences, torch.arange(5).view(-1, 1))
    y, new = mamba.step(h, state)
    scan, scanned_state = mamba(h.unsqueeze(1), initial_state=state, return_state=True)
    assert torch.allclose(y, scan.squeeze(1), atol=1e-12) and torch.allclose(new[1], scanned_state[1], atol=1e-12)


@pytest.mark.parametrize("readout", ["each", "last"])
def test_a_length_one_layout_is_padded_to_two_steps_with_the_same_outputs(readout: str) -> None:
    torch.manual_seed(0)
    mamba = Mamba2(16, d_state=8, head_dim=8, expand=1).double().eval()
    h = torch.randn(4, 16, dtype=torch.float64)
    rows = torch.tensor([[2], [0], [3]])  # length 1; node 1 in no row
    layout = SequenceLayout(rows, 4, readout, one_call=True)
    tensors = layout.to_tensors()
    assert tuple(tensors["mask"].shape) == (4, 2) and not tensors["mask"][:, 1].any()
    rebuilt = SequenceLayout.from_tensors(tensors, readout)
    expected = torch.stack([mamba(h[i].view(1, 1, -1)).view(-1) for i in range(4)])  # every node alone
    assert torch.allclose(rebuilt.run(mamba, h), expected, atol=1e-12)
    assert torch.allclose(layout.run(mamba, h), expected, atol=1e-12)


# -- exported step graphs --------------------------------------------------------------------------------------


FORMATS = ["onnx", "torch.export", pytest.param("pt2", marks=AOTI)]


def _traced(network: GAMDTP, traces: ExportTraces) -> Callable[[object], ProgramStreamingPredictor]:
    """The ``torch.export`` graphs that the pt2 format compiles with AOTInductor (and the onnx format converts), run
    as modules."""
    spec, map_inputs, step_inputs = example_step_inputs(network)
    map_program = MapProgram(network).eval()
    step_program = StreamingProgram(network, spec, list(step_inputs)).eval()
    traces.get("map", map_program, map_inputs)
    traces.get("step", step_program, step_inputs)
    map_module, step_module = traces.module("map"), traces.module("step")

    def run(module: torch.nn.Module, program: torch.nn.Module) -> Callable:
        return lambda x: dict(zip(program.output_names, module(*(x[name] for name in program.input_names))))

    return lambda data: ProgramStreamingPredictor(
        network.config, spec, data, run(map_module, map_program), run(step_module, step_program)
    )


@pytest.fixture(scope="module")
def streaming(checkpoint: Path) -> Callable[[str], Callable[[object], ProgramStreamingPredictor]]:
    """The checkpoint's streaming export, loaded, per format (on first use): scene -> predictor; the formats share
    one trace of each program (an :class:`ExportTraces`; ``gamdtp export --streaming`` runs the same
    :func:`export_network`, its command line is tested in tests/test_export_messages.py)."""
    cache: dict[str, Callable[[object], ProgramStreamingPredictor]] = {}
    network = _eager(checkpoint)
    traces = ExportTraces(network)

    def get(format: str) -> Callable[[object], ProgramStreamingPredictor]:
        if format not in cache:
            if format == "torch.export":
                cache[format] = _traced(network, traces)
            else:
                path = export_network(network, format, checkpoint.with_name(f"step.{format}"), True, traces=traces)
                assert path.is_file() and path.with_name(f"step.map.{format}").is_file()
                meta = json.loads(path.with_name(path.name + ".json").read_text())
                assert meta["program"] == "streaming" and meta["map"]["file"] == f"step.map.{format}"
                cache[format] = ExportedStreaming(path).predictor
        return cache[format]

    return get


@pytest.mark.slow
@EXPORTED
@pytest.mark.parametrize("format", FORMATS)
def test_exported_step_equals_eager_streaming_on_scenes_of_other_sizes(
    streaming, checkpoint: Path, format: str
) -> None:
    network = _eager(checkpoint)
    with torch.no_grad():
        for data in (_scene(3, 6), _scene(4, 1), _scene(5, 3, num_lanes=0), _scene(6, 9, num_lanes=6)):
            data = Batch.from_data_list([data])
            assert _stream_both(network, data, streaming(format)(data), atol=TOLERANCE) > 0


@pytest.mark.slow
@EXPORTED
@pytest.mark.sample_data
@pytest.mark.parametrize("format", FORMATS)
def test_exported_step_equals_eager_streaming_on_the_real_samples(
    streaming,
    checkpoint: Path,
    format: str,
    sample_data,
) -> None:
    """One scene of each dataset's real sample, streamed over its first H steps."""
    network = _eager(checkpoint)
    with torch.no_grad():
        for raw in real_samples(sample_data):
            data = Batch.from_data_list([build_graph(raw)])
            steps = raw.num_historical_steps
            compared = _stream_both(network, data, streaming(format)(data), atol=TOLERANCE, steps=steps)
            assert compared > 0, raw.dataset


def test_a_scene_export_and_a_streaming_export_are_not_confused(tmp_path: Path) -> None:
    for program, loader, other in (
        ("streaming", ExportedGAMDTP, "ExportedStreaming"),
        ("scene", ExportedStreaming, "ExportedGAMDTP"),
    ):
        path = tmp_path / f"{program}.onnx"
        path.with_name(path.name + ".json").write_text(json.dumps({"program": program}))
        with pytest.raises(ValueError, match=f"{program} export .*{other}"):
            loader(path)
