"""Export for onboard inference: ONNX (onnxruntime) and PT2 (AOTInductor) equal eager PyTorch.

One tiny network is traced once per module (exports are slow); the exported files run on scenes of
other sizes than the traced one, on one agent and on no lanes, and on the real samples of the three
datasets. A module the exporters cannot carry is named in the error.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from gamdtp.export.exporter import ExportError, Runner, export_program, save
from gamdtp.export.prepare import INPUT_NAMES, prepare
from gamdtp.network import GAMDTP, GAMDTPConfig
from tests.test_network import TINY, graph, make_raw

pytest.importorskip(
    "onnxruntime",
    reason="the export tests need the `export` extra (onnx, onnxscript, onnxruntime)",
)
pytest.importorskip(
    "onnxscript",
    reason="the export tests need the `export` extra (onnx, onnxscript, onnxruntime)",
)

ATOL = 1e-4  # metres (trajectories) and logits / scores
OTHER_SIZES = [
    (5, 9, 7),
    (6, 2, 3),
    (8, 4, 1),
]  # (seed, agents, lanes): none is the traced scene's size


def _scene(seed: int, agents: int, lanes: int) -> Batch:
    raw = make_raw(seed, num_agents=agents, num_lanes=lanes)
    if agents == 1:  # make_raw's AV is the second agent; a one-agent scene has none
        raw.av_index = -1
    return Batch.from_data_list([graph(raw)])


def assert_matches_eager(model: GAMDTP, run, data: Batch, where: str = "") -> int:
    """The exported outputs equal eager ``model(data)`` at every pair; returns the number of pairs."""
    inputs = prepare(model, data)
    with torch.no_grad():
        full = model(data)
    out = run(inputs)
    n, t = inputs["pair_agent"], inputs["pair_step"]
    assert torch.equal(full.valid_mask.nonzero(), torch.stack([n, t], dim=1)), where
    for name in (
        "proposal",
        "refinement",
        "logits",
        "score",
        "frame_position",
        "frame_heading",
    ):
        expected = getattr(full, name)
        if expected is None:
            assert name not in out, where
            continue
        error = (out[name] - expected[n, t]).abs().max().item() if n.numel() else 0.0
        assert error <= ATOL, f"{where} {name}: max |exported - eager| = {error:.2e}"
    return int(n.numel())


@pytest.fixture(scope="module")
def tiny() -> tuple[GAMDTP, torch.export.ExportedProgram]:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).eval()
    return model, export_program(model, prepare(model, _scene(3, 6, 5)))


@pytest.fixture(scope="module")
def onnx_file(tiny, tmp_path_factory) -> Path:
    model, program = tiny
    return save(program, model, tmp_path_factory.mktemp("onnx") / "tiny.onnx", "onnx")


@pytest.fixture(scope="module")
def pt2_file(tiny, tmp_path_factory) -> Path:
    model, program = tiny
    return save(program, model, tmp_path_factory.mktemp("pt2") / "tiny.pt2", "pt2")


def test_the_exported_program_equals_eager_on_other_scene_sizes(tiny) -> None:
    model, program = tiny
    module = program.module()
    for size in OTHER_SIZES:
        assert_matches_eager(
            model,
            lambda x: dict(zip(_names(model), module(*x.values()))),
            _scene(*size),
            str(size),
        )


def test_onnx_equals_eager_on_other_scene_sizes(tiny, onnx_file) -> None:
    model, _ = tiny
    runner = Runner(onnx_file, threads=1)
    assert runner.output_names == _names(model)
    assert sum(assert_matches_eager(model, runner, _scene(*size), f"onnx {size}") for size in OTHER_SIZES) > 0


def test_onnx_one_agent_and_no_lanes(tiny, onnx_file) -> None:
    model, _ = tiny
    runner = Runner(onnx_file, threads=1)
    one_agent = _scene(7, 1, 3)
    no_lanes = _scene(9, 4, 0)
    assert one_agent["agent"].num_nodes == 1 and no_lanes["lane"].num_nodes == 0
    assert assert_matches_eager(model, runner, one_agent, "onnx one agent") > 0
    assert assert_matches_eager(model, runner, no_lanes, "onnx no lanes") > 0
    assert assert_matches_eager(model, runner, _scene(11, 1, 0), "onnx one agent, no lanes") > 0


@pytest.mark.slow
def test_pt2_equals_eager_on_other_sizes_one_agent_and_no_lanes(tiny, pt2_file) -> None:
    model, _ = tiny
    runner = Runner(pt2_file, threads=1)
    for size in [*OTHER_SIZES, (7, 1, 3), (9, 4, 0), (11, 1, 0)]:
        assert_matches_eager(model, runner, _scene(*size), f"pt2 {size}")


@pytest.mark.slow
def test_pt2_runs_without_the_package(tiny, pt2_file, tmp_path) -> None:
    """The AOTInductor package needs torch only: gamdtp and datamodules cannot even be imported."""
    model, _ = tiny
    inputs = prepare(model, _scene(5, 9, 7))
    torch.save(inputs, tmp_path / "inputs.pt")
    expected = Runner(pt2_file)(inputs)["refinement"]
    script = (
        "import sys, torch; sys.modules['gamdtp'] = sys.modules['datamodules'] = None; "
        f"x = torch.load({str(tmp_path / 'inputs.pt')!r}, weights_only=True); "
        f"package = torch._inductor.aoti_load_package({str(pt2_file)!r}); "
        "import json; names = json.loads(package.get_metadata()['inputs']); "
        f"torch.save(package(*(x[n] for n in names))[1], {str(tmp_path / 'out.pt')!r})"
    )
    subprocess.run([sys.executable, "-c", script], check=True, cwd=tmp_path)
    assert torch.equal(torch.load(tmp_path / "out.pt", weights_only=True), expected)


def _real_scenes(root: Path) -> list[tuple[str, Batch]]:
    """Two or three real scenes of each dataset, as one-scene batches (sizes straight from the files)."""
    from datamodules.graph import build_graph
    from datamodules.readers.argoverse1 import read_argoverse1_scenario
    from datamodules.readers.av2 import read_av2_scenario
    from datamodules.readers.interaction import read_interaction_cases

    raws = [
        read_av2_scenario(folder, split=split)
        for split in ("train", "val")
        for folder in (root / "av2" / split).iterdir()
    ]
    raws += [
        read_argoverse1_scenario(path, split="val")
        for path in sorted((root / "argoverse1" / "val" / "data").glob("*.csv"))[:2]
    ]
    for path in sorted((root / "interaction" / "train").glob("*_train.csv"))[:2]:
        raws += read_interaction_cases(path)[:1]
    return [(f"{raw.dataset} {raw.scenario_id}", Batch.from_data_list([build_graph(raw)])) for raw in raws]


@pytest.mark.sample_data
def test_onnx_equals_eager_on_the_real_samples(tiny, onnx_file, sample_data) -> None:
    """The tiny network reads the first H = 6 steps of each real scene (its agents, lanes, maps)."""
    model, _ = tiny
    runner = Runner(onnx_file, threads=1)
    scenes = _real_scenes(sample_data)
    assert {name.split()[0] for name, _ in scenes} == {"av2", "argoverse1", "interaction"}
    for name, data in scenes:
        assert assert_matches_eager(model, runner, data, name) > 0


@pytest.mark.slow
@pytest.mark.sample_data
def test_pt2_equals_eager_on_the_real_samples(tiny, pt2_file, sample_data) -> None:
    model, _ = tiny
    runner = Runner(pt2_file, threads=1)
    for name, data in _real_scenes(sample_data):
        assert assert_matches_eager(model, runner, data, name) > 0


def test_the_cli_refuses_bad_arguments_in_one_line(tmp_path, capsys) -> None:
    from gamdtp.cli import main

    config = str(Path(__file__).resolve().parents[1] / "configs" / "argoverse1.yaml")
    missing = ["export", "--ckpt_path", str(tmp_path / "none.ckpt"), "--config", config]
    assert main([*missing, "--format", "onnx", "--output", str(tmp_path / "m.onnx")]) == 2
    assert "none.ckpt does not exist" in capsys.readouterr().err
    (tmp_path / "m.ckpt").write_bytes(b"")
    wrong = ["export", "--ckpt_path", str(tmp_path / "m.ckpt"), "--config", config, "--format", "pt2"]
    assert main([*wrong, "--output", str(tmp_path / "m.onnx")]) == 2
    assert "a pt2 export is written to a .pt2 file" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.sample_data
def test_the_cli_exports_a_checkpoint(sample_data, tmp_path) -> None:
    """`gamdtp export` on a checkpoint of the Argoverse 1 config (tiny), traced on a real scene."""
    from datamodules.graph import build_graph
    from datamodules.readers.argoverse1 import read_argoverse1_scenario
    from gamdtp.cli import main
    from gamdtp.lightning_cli import build

    root = Path(__file__).resolve().parents[1] / "configs"
    configs = ["--config", str(root / "argoverse1.yaml"), "--config", str(root / "cpu_tiny.yaml")]
    data = ["--data.root", str(sample_data / "argoverse1"), "--data.cache_dir", str(tmp_path / "cache")]
    module = build([*configs, *data]).model
    torch.save({"state_dict": module.state_dict()}, tmp_path / "tiny.ckpt")
    output = tmp_path / "gamdtp.onnx"
    argv = ["export", "--ckpt_path", str(tmp_path / "tiny.ckpt"), *configs, *data, "--format", "onnx"]
    assert main([*argv, "--output", str(output)]) == 0
    net = module.net.eval()
    for path in sorted((sample_data / "argoverse1" / "train" / "data").glob("*.csv"))[:2]:
        scene = Batch.from_data_list([build_graph(read_argoverse1_scenario(path, split="train"))])
        assert assert_matches_eager(net, Runner(output, threads=1), scene, path.name) > 0


def _names(model: GAMDTP) -> tuple[str, ...]:
    from gamdtp.export.graph import output_names

    return output_names(model)


@torch.library.custom_op("gamdtp_test::opaque", mutates_args=())
def _opaque(x: Tensor) -> Tensor:
    """An operator no exporter knows (and, without a fake kernel, that torch.export cannot trace)."""
    return x.clone()


@torch.library.custom_op("gamdtp_test::traceable", mutates_args=())
def _traceable(x: Tensor) -> Tensor:
    """An operator torch.export can trace (it has a fake kernel) but ONNX has no translation for."""
    return x.clone()


@_traceable.register_fake
def _(x: Tensor) -> Tensor:
    return torch.empty_like(x)


class _Wrapped(nn.Module):
    def __init__(self, inner: nn.Module, op) -> None:
        super().__init__()
        self.inner, self.op = inner, op

    def forward(self, x: Tensor) -> Tensor:
        return self.op(self.inner(x))


def test_an_operator_torch_export_cannot_trace_names_the_module() -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).eval()
    model.agent_encoder.mlp = _Wrapped(model.agent_encoder.mlp, _opaque)  # the first module traced: fails fast
    with pytest.raises(ExportError, match=r"torch\.export cannot export module agent_encoder\.mlp \(_Wrapped\)"):
        export_program(model, prepare(model, _scene(3, 3, 2)))


def test_an_operator_onnx_lacks_names_the_module_and_leaves_no_file(tmp_path) -> None:
    """The same path as a network export (save of an exported program), on a small module: ONNX has no
    translation of the operator, which torch.export traced."""

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = nn.Linear(3, 3)
            self.head = _Wrapped(nn.Linear(3, 3), _traceable)

        def forward(self, x: Tensor) -> Tensor:
            return self.head(self.encoder(x))

    program = torch.export.export(Net(), (torch.randn(4, 3),))
    with pytest.raises(
        ExportError, match=r"ONNX exporter cannot export module head \(_Wrapped\), operator gamdtp_test"
    ):
        save(program, GAMDTP(GAMDTPConfig(**TINY)), tmp_path / "model.onnx", "onnx")
    assert not list(tmp_path.iterdir()), "a failed export left a file behind"


def test_a_missing_extra_is_named(monkeypatch, tmp_path) -> None:
    from gamdtp._optional import MissingExtraError

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    (tmp_path / "m.onnx").write_bytes(b"")
    with pytest.raises(MissingExtraError, match=r"gamdtp\[export\]"):
        Runner(tmp_path / "m.onnx")


def test_inputs_are_named_in_order() -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).eval()
    assert tuple(prepare(model, _scene(3, 3, 2))) == INPUT_NAMES


def test_the_traceable_radius_search_finds_the_package_s_edges() -> None:
    from gamdtp.export.search import dense_grouped_radius, dense_grouped_radius_graph
    from gamdtp.modules.edges import grouped_radius, grouped_radius_graph

    def edge_set(edges: Tensor) -> set[tuple[int, int]]:
        assert edges.size(1) == len(set(map(tuple, edges.T.tolist()))), "duplicate edges"
        return set(map(tuple, edges.T.tolist()))

    generator = torch.Generator().manual_seed(0)
    for sources, targets in ((0, 5), (1, 1), (17, 9), (40, 33)):
        source, target = (
            torch.randn(sources, 2, generator=generator) * 5,
            torch.randn(targets, 2, generator=generator) * 5,
        )
        source_group = torch.randint(0, 4, (sources,), generator=generator)
        target_group = torch.randint(0, 4, (targets,), generator=generator)
        expected = grouped_radius(source, source_group, target, target_group, 4.0)
        found = dense_grouped_radius(source, source_group, target, target_group, 4.0, num_groups=4)
        assert edge_set(found) == edge_set(expected)
        expected = grouped_radius_graph(target, target_group, 4.0)
        found = dense_grouped_radius_graph(target, target_group, 4.0, num_groups=4, width=targets)
        assert edge_set(found) == edge_set(expected)


def test_prepare_follows_the_model_s_mamba_orders() -> None:
    """``prepare`` builds the agent sequences of the model's ``agent_order`` (the network's own
    :func:`mamba_orders`), and a ``neighbourhood`` order, which cannot be exported, is refused by name."""
    from gamdtp.export.exporter import ExportError
    from gamdtp.modules.edges import QueryLayout, mamba_orders

    data = _scene(5, 5, 3)
    for order in ("forward", "reverse", "bidirectional"):
        model = GAMDTP(GAMDTPConfig(**{**TINY, "agent_order": order, "mode_order": order})).eval()
        inputs = prepare(model, data)
        agent = data["agent"]
        h = model.config.num_historical_steps
        layout = QueryLayout.from_visibility(agent.visible_mask[:, :h], agent.batch, model.config.num_modes, 1)
        n = layout.agent
        expected, _ = mamba_orders(layout, agent.position[n, layout.step], agent.focal_mask[n], order, order)
        assert torch.equal(inputs["agent_sequences"], expected), order
    for name in ("agent_order", "mode_order"):
        model = GAMDTP(GAMDTPConfig(**{**TINY, name: "neighbourhood"})).eval()
        with pytest.raises(ExportError, match=f"{name}='neighbourhood'"):
            prepare(model, data)


@pytest.mark.parametrize("order", ["forward", "reverse", "bidirectional"])
def test_the_export_code_paths_equal_eager_in_every_exportable_order(order: str, monkeypatch) -> None:
    """The branches taken under ``torch.compiler.is_exporting()`` (one padded Mamba call per layer, no
    mask compaction; the backward scan reads left-padded rows) run eagerly give the eager network's
    outputs, for each Mamba order that exports."""
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**{**TINY, "agent_order": order, "mode_order": order})).double().eval()
    data = _scene(4, 6, 3)
    for store in data.stores:
        for key, value in store.items():
            if torch.is_tensor(value) and value.is_floating_point():
                store[key] = value.double()
    with torch.no_grad():
        eager = model(data)
        monkeypatch.setattr(torch.compiler, "is_exporting", lambda: True)
        exporting = model(data)
    for name in ("proposal", "refinement", "logits", "score"):
        assert torch.allclose(getattr(exporting, name), getattr(eager, name), atol=1e-9), (order, name)
