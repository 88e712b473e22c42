"""Export (issue 18): the exported GAMDTP graph (ONNX in onnxruntime, PT2 through AOTInductor) equals eager PyTorch.

Fast tests check the traceable forms against independent references (the grid radius search, the chunked and the
sequential SSD scan, the bucketed sequence layouts, the full forward pass). The export tests export one checkpoint per
format once (through ``gamdtp export``) and run it on generated scenes of other sizes than the example it was traced
on (one agent, no lanes, batches) and on the real samples of the three datasets.
"""

from __future__ import annotations

import gc
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from gamdtp.cli import main
from gamdtp.export import GAMDTPProgram, prepare
from gamdtp.export.formats import (
    ExportedGAMDTP,
    ExportError,
    ExportTraces,
    collection_paused,
    example_inputs,
    export_network,
    trace,
)
from gamdtp.export.inputs import check_exportable
from gamdtp.layers.causal_conv import _shifted_sum, causal_depthwise_conv1d
from gamdtp.layers.gam import SequenceLayout
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.layers.ssd import ssd_scan, ssd_scan_quadratic, ssd_scan_reference
from gamdtp.model import GAMDTPModule
from gamdtp.modules.edges import QueryLayout, RadiusCandidates, candidate_radius, grouped_radius, grouped_radius_graph
from gamdtp.network import GAMDTP, GAMDTPConfig
from tests.test_network import TINY, graph, make_raw, real_samples
from tests.test_streaming import _double

EXPORT_NET = dict(TINY)
H = EXPORT_NET["num_historical_steps"]
TOLERANCE = 1e-4  # metres (trajectories) and logits / scores


def _scene(seed: int, num_agents: int = 5, num_lanes: int = 4) -> object:
    """A generated scene (``make_raw``, the steps of ``EXPORT_NET``) with ``num_agents >= 1`` and ``num_lanes >= 0``."""
    raw = make_raw(seed, num_agents=max(num_agents, 2), num_lanes=max(num_lanes, 1))
    if num_agents == 1:
        keep = [0]
        for name in ("agent_position", "agent_heading", "agent_velocity", "agent_visible", "agent_type"):
            setattr(raw, name, getattr(raw, name)[keep])
        for name in ("agent_category", "agent_length", "agent_width", "agent_ids", "agent_scored"):
            setattr(raw, name, getattr(raw, name)[keep])
        raw.agent_track_ids, raw.av_index = raw.agent_track_ids[:1], 0
    if num_lanes == 0:
        raw.lane_ids = raw.lane_ids[:0]
        raw.lane_centerline_offsets = raw.lane_centerline_offsets[:1]
        raw.lane_centerline_points = raw.lane_centerline_points[:0]
        for name in ("lane_type", "lane_is_intersection", "lane_turn_direction", "lane_traffic_control"):
            setattr(raw, name, getattr(raw, name)[:0])
        raw.polyline_offsets, raw.polyline_points = raw.polyline_offsets[:1], raw.polyline_points[:0]
        raw.polyline_lane, raw.polyline_side = raw.polyline_lane[:0], raw.polyline_side[:0]
        empty = np.zeros((2, 0), dtype=np.int64)
        raw.lane_left = raw.lane_right = raw.lane_predecessor = raw.lane_successor = empty
    return graph(raw)


# -- the traceable forms against independent references ---------------------------------------------------------


@pytest.mark.parametrize("length", [0, 1, 5, 64, 130])
def test_ssd_scan_quadratic_equals_the_sequential_recurrence(length: int) -> None:
    torch.manual_seed(length)
    b, heads, p, groups, n = 3, 4, 5, 2, 6
    x = torch.randn(b, length, heads, p, dtype=torch.float64)
    dt = torch.rand(b, length, heads, dtype=torch.float64) * 2
    a = -torch.rand(heads, dtype=torch.float64) * 3
    bb, cc = (torch.randn(b, length, groups, n, dtype=torch.float64) for _ in range(2))
    h0 = torch.randn(b, heads, p, n, dtype=torch.float64)
    mask = torch.rand(b, length) > 0.3  # holes anywhere
    for kwargs in ({}, {"initial_state": h0, "mask": mask}):
        y, state = ssd_scan_quadratic(x, dt, a, bb, cc, **kwargs)
        y_ref, state_ref = ssd_scan_reference(x, dt, a, bb, cc, **kwargs)
        assert torch.allclose(y, y_ref, atol=1e-11) and torch.allclose(state, state_ref, atol=1e-11)
        y_chunked, _ = ssd_scan(x, dt, a, bb, cc, chunk_size=16, **kwargs)
        assert torch.allclose(y, y_chunked, atol=1e-11)


def test_shifted_sum_convolution_equals_the_custom_kernel() -> None:
    torch.manual_seed(0)
    for length in (1, 3, 9):
        x, w, bias = torch.randn(2, length, 6), torch.randn(6, 4), torch.randn(6)
        expected = torch.nn.functional.conv1d(
            torch.nn.functional.pad(x.transpose(1, 2), (3, 0)), w.unsqueeze(1), bias, groups=6
        ).transpose(1, 2)
        assert torch.allclose(_shifted_sum(x, w, bias), expected, atol=1e-6)
        assert torch.allclose(causal_depthwise_conv1d(x, w, bias), expected, atol=1e-6)


def test_candidate_radius_finds_the_grid_search_edges() -> None:
    torch.manual_seed(0)
    scenes = torch.tensor([0] * 30 + [1] * 25 + [2] * 5)
    steps = torch.randint(0, 4, (60,))
    agent = torch.arange(60)
    visible = torch.zeros(60, 4, dtype=torch.bool)
    visible[agent, steps] = True  # one pair per agent, in its own step
    layout = QueryLayout.from_visibility(visible, scenes, num_modes=2, num_scenes=4)  # scene 3 has nothing
    pairs = torch.randn(layout.num_pairs, 2) * 10
    lanes = torch.randn(40, 2) * 10
    lane_scene = torch.randint(0, 3, (40,)).sort().values
    candidates = RadiusCandidates.build(layout, lane_scene)
    assert candidates.lanes.shape[0] == 4 and bool((candidates.lanes[3] == -1).all())
    found = candidate_radius(lanes, pairs, candidates.lanes[layout.scene], 7.0)
    expected = grouped_radius(lanes, lane_scene, pairs, layout.scene, 7.0)
    brute = {
        (i, j)
        for i in range(40)
        for j in range(layout.num_pairs)
        if lane_scene[i] == layout.scene[j] and float(((lanes[i] - pairs[j]) ** 2).sum()) < 49.0
    }
    assert set(map(tuple, found.T.tolist())) == set(map(tuple, expected.T.tolist())) == brute
    assert torch.equal(found[1], found[1].sort().values)  # by destination
    table = candidates.groups[candidates.pair_group]
    own = torch.arange(layout.num_pairs).unsqueeze(-1)
    agents = candidate_radius(pairs, pairs, torch.where(table == own, -1, table), 7.0)
    expected = grouped_radius_graph(pairs, layout.group, 7.0)
    assert set(map(tuple, agents.T.tolist())) == set(map(tuple, expected.T.tolist()))
    assert agents.size(1) > 0


@pytest.mark.parametrize("readout", ["each", "last"])
def test_one_call_sequence_layout_gives_the_bucketed_outputs(readout: str) -> None:
    torch.manual_seed(0)
    mamba = Mamba2(16, head_dim=8, d_state=8, expand=1).double()
    h = torch.randn(23, 16, dtype=torch.float64)
    rows = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7], [8, -1, 9, -1, -1, -1, -1, -1], [10, 11, -1, -1, -1, -1, -1, -1]])
    if readout == "last":
        rows = torch.cat([rows, torch.tensor([[12, 0, 13, -1, -1, -1, -1, -1]])])  # context nodes repeat
    bucketed = SequenceLayout(rows, 23, readout)
    single = SequenceLayout(rows, 23, readout, one_call=True)
    assert len(single.calls) == 1 and len(bucketed.calls) > 1  # nodes in no row join the one call
    rebuilt = SequenceLayout.from_tensors(single.to_tensors(), readout)
    expected = bucketed.run(mamba, h)
    assert torch.allclose(single.run(mamba, h), expected, atol=1e-12)
    assert torch.allclose(rebuilt.run(mamba, h), expected, atol=1e-12)
    if readout == "each":
        single.flipped()
        rebuilt = SequenceLayout.from_tensors(single.to_tensors(), readout)
        assert torch.allclose(rebuilt.flipped().run(mamba, h), bucketed.flipped().run(mamba, h), atol=1e-12)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"agent_order": "reverse", "mode_order": "reverse"},
        {"agent_order": "bidirectional", "mode_order": "bidirectional", "num_mamba_layers": 2},
        {"fusion": "attention", "num_mamba_layers": 0, "use_score": False},  # the HPNet configuration
    ],
)
def test_the_program_equals_the_full_pass_float64(overrides: dict) -> None:
    torch.manual_seed(0)
    network = GAMDTP(GAMDTPConfig(**{**EXPORT_NET, **overrides})).double().eval()
    scenes = [_scene(3, 6), _scene(4, 1), _scene(5, 3, num_lanes=0), _scene(6, 7, num_lanes=6)]
    for data in [Batch.from_data_list(scenes), Batch.from_data_list(scenes[1:2]), Batch.from_data_list(scenes[2:3])]:
        data = _double(data)
        full = network(data)
        inputs = prepare(network.config, data)
        program = GAMDTPProgram(network, list(inputs))
        outputs = dict(zip(program.output_names, program(*inputs.values())))
        assert list(outputs) == ["proposal", "refinement", "logits"] + (["score"] if full.score is not None else [])
        for name, value in outputs.items():
            assert torch.allclose(value, getattr(full, name), atol=1e-9, rtol=0), name


def test_unexportable_configs_are_refused_by_name() -> None:
    for overrides, word in (({"agent_order": "neighbourhood"}, "agent_order"), ({"max_num_neighbors": 8}, "max_num")):
        with pytest.raises(ValueError, match=word):
            check_exportable(GAMDTPConfig(**{**EXPORT_NET, **overrides}))


def test_tracing_pauses_the_garbage_collector_and_restores_it_after_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    enabled_during: list[bool] = []

    def failing_export(*args: object, **kwargs: object) -> None:
        enabled_during.append(gc.isenabled())
        raise RuntimeError("stop")

    monkeypatch.setattr(torch.export, "export", failing_export)
    assert gc.isenabled()
    with pytest.raises(ExportError, match="stop"):
        trace(torch.nn.Linear(2, 2), {"x": torch.zeros(3, 2)})
    assert enabled_during == [False] and gc.isenabled()
    gc.disable()  # a caller that paused it itself keeps it paused
    try:
        with collection_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_the_export_example_has_no_dimension_below_two() -> None:
    """torch.export specialises a dimension whose example size is 0 or 1 (the graph would then fail elsewhere)."""
    for name, value in example_inputs(GAMDTPConfig(**EXPORT_NET)).items():
        assert value.dim() >= 1 and min(value.shape) >= 2, (name, tuple(value.shape))


# -- exported graphs ----------------------------------------------------------------------------------------------


SLOW = os.environ.get("GAMDTP_SLOW_TESTS") == "1"
AOTI = pytest.mark.skipif(
    not SLOW, reason="an AOTInductor compile takes 4-7 minutes on this CPU; GAMDTP_SLOW_TESTS=1 runs it"
)
FORMATS = ["onnx", "torch.export", pytest.param("pt2", marks=AOTI)]
# every test of the exported files, scene and streaming (tests/test_export_streaming.py), in one pytest-xdist group:
# each format is exported once, and the exports share one worker's warmed-up exporter (a second export of the test
# network in the same process took 52.9 s of CPU against 59.9 s for the first)
EXPORTED = pytest.mark.xdist_group("exports")


class _TracedProgram:
    """The ``torch.export`` graph that the pt2 format compiles with AOTInductor (and the onnx format converts),
    run as a module (what AOTInductor is given, checked without its minutes of C++ compilation)."""

    format = "torch.export"

    def __init__(self, network: GAMDTP, traces: ExportTraces) -> None:
        inputs = example_inputs(network.config)
        program = GAMDTPProgram(network, list(inputs)).eval()
        traces.get("network", program, inputs)
        self.module, self.input_names = traces.module("network"), list(inputs)
        self.config = network.config
        self.output_names = list(program.output_names)

    def __call__(self, data) -> dict[str, torch.Tensor]:
        inputs = prepare(self.config, data)
        return dict(zip(self.output_names, self.module(*(inputs[name] for name in self.input_names))))


@pytest.fixture(scope="module")
def exported(checkpoint: Path) -> Callable[[str], ExportedGAMDTP | _TracedProgram]:
    """The checkpoint's network exported, loaded, per format (on first use), from one ``torch.export`` trace (the
    formats share an :class:`ExportTraces`; ``gamdtp export`` runs the same :func:`export_network`, its command line
    is tested in tests/test_export_messages.py)."""
    cache: dict[str, ExportedGAMDTP | _TracedProgram] = {}
    network = _eager(checkpoint)
    traces = ExportTraces(network)

    def get(format: str) -> ExportedGAMDTP | _TracedProgram:
        if format not in cache:
            if format == "torch.export":
                cache[format] = _TracedProgram(network, traces)
            else:
                path = export_network(network, format, checkpoint.with_name(f"tiny.{format}"), traces=traces)
                meta = json.loads(path.with_name(path.name + ".json").read_text())
                assert meta["format"] == format and meta["config"]["num_historical_steps"] == H
                cache[format] = ExportedGAMDTP(path)
        return cache[format]

    return get


def _eager(ckpt: Path) -> GAMDTP:
    return GAMDTPModule.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True).net.eval()


def _compare(model: ExportedGAMDTP | _TracedProgram, network: GAMDTP, data) -> int:
    """Assert the exported and the eager outputs agree; return the number of compared queries."""
    full = network(data)
    outputs = model(data)
    for name in model.output_names:
        expected = getattr(full, name)
        assert outputs[name].shape == expected.shape, name
        assert torch.allclose(outputs[name], expected, atol=TOLERANCE, rtol=0), (name, model.format)
    return int(full.valid_mask.sum()) * network.config.num_modes


@pytest.mark.slow
@EXPORTED
@pytest.mark.parametrize("format", FORMATS)
def test_exported_graph_equals_eager_on_scenes_of_other_sizes(exported, checkpoint: Path, format: str) -> None:
    model, network = exported(format), _eager(checkpoint)
    example = {name: value.shape for name, value in example_inputs(network.config).items()}
    with torch.no_grad():
        for scenes in ([_scene(3, 6)], [_scene(4, 1)], [_scene(5, 3, num_lanes=0)], [_scene(6, 9), _scene(7, 2)]):
            data = Batch.from_data_list(scenes)
            sizes = {name: value.shape for name, value in prepare(network.config, data).items()}
            assert sum(sizes[name] != shape for name, shape in example.items()) > len(example) // 2  # most sizes differ
            assert _compare(model, network, data) > 0


@pytest.mark.slow
@EXPORTED
@pytest.mark.sample_data
@pytest.mark.parametrize("format", FORMATS)
def test_exported_graph_equals_eager_on_the_real_samples(exported, checkpoint: Path, format: str, sample_data) -> None:
    """One scene of each dataset's real sample (its first H steps as the history of the exported network)."""
    model, network = exported(format), _eager(checkpoint)
    with torch.no_grad():
        for raw in real_samples(sample_data):
            data = Batch.from_data_list([build_graph(raw)])
            expected_agents = int(raw.agent_visible[:, : raw.num_historical_steps].any(axis=1).sum())  # seen in H
            assert data["agent"].num_nodes == expected_agents, raw.dataset
            assert _compare(model, network, data) > 0, raw.dataset


def _unsupported(monkeypatch: pytest.MonkeyPatch, mlp: torch.nn.Module, operation: str) -> None:
    """Make ``mlp`` use an operation an exporter cannot carry."""
    original = mlp.forward

    def forward(x: torch.Tensor) -> torch.Tensor:
        if operation == "branch":  # a Python branch on a value: torch.export cannot trace it
            return original(x) if bool(x.sum() > 0) else original(-x)
        return original(x) + torch.sort(x, dim=0, stable=True).values[:, :1] * 0  # no ONNX function for a stable sort

    monkeypatch.setattr(mlp, "forward", forward)


@pytest.mark.slow
def test_an_untraceable_module_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    network = GAMDTP(GAMDTPConfig(**EXPORT_NET))
    _unsupported(monkeypatch, network.agent_encoder.mlp, "branch")
    with pytest.raises(
        ExportError, match=r"torch.export cannot trace module network.agent_encoder.mlp \(TwoLayerMLP\)"
    ):
        export_network(network, "pt2", tmp_path / "model.pt2")
    assert not (tmp_path / "model.pt2").exists() and not (tmp_path / "model.pt2.json").exists()


@pytest.mark.slow
def test_an_operator_onnx_lacks_is_named_with_its_module(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The failing operator sits in the lane encoder, so the streaming export fails on its first and smallest
    graph (the map program): the same conversion and naming code as a whole-network export, in seconds."""
    network = GAMDTP(GAMDTPConfig(**EXPORT_NET))
    _unsupported(monkeypatch, network.map_encoder.lane_encoder.mlp, "sort")
    with pytest.raises(
        ExportError, match=r"ONNX exporter cannot convert module network.map_encoder.lane_encoder.mlp"
    ) as error:
        export_network(network, "onnx", tmp_path / "model.onnx", streaming=True)
    assert "sort" in str(error.value) and "Traceback" not in str(error.value)
    assert not list(tmp_path.glob("*.onnx"))


def test_export_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", "--ckpt_path", str(tmp_path / "missing.ckpt"), "--format", "onnx", "--output", "x"]) == 2
    assert "missing.ckpt does not exist" in capsys.readouterr().err
    module = GAMDTPModule(dataset="interaction", **{**EXPORT_NET, "agent_order": "neighbourhood"})
    ckpt = tmp_path / "neighbourhood.ckpt"
    torch.save(
        {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "pytorch-lightning_version": "2"},
        ckpt,
    )
    assert main(["export", "--ckpt_path", str(ckpt), "--format", "pt2", "--output", str(tmp_path / "m.pt2")]) == 2
    err = capsys.readouterr().err
    assert "agent_order='neighbourhood' cannot be exported" in err and "Traceback" not in err
