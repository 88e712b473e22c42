"""``gamdtp profile`` (gamdtp/profiling.py): hand-counted FLOPs, exact memory records, the JSON schema and the
command on generated and on the real samples of the three datasets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from raw_scenarios import random_raw
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm
from torch import nn
from torch_geometric.data import Batch

from benchmarks.bench_model import CONFIGURATIONS
from datamodules.datamodule import GAMDTPDataModule
from datamodules.graph import build_graph
from datamodules.transforms import TargetBuilder
from gamdtp.cli import main as cli_main
from gamdtp.layers.graph_attention import GraphAttention
from gamdtp.model import GAMDTPModule
from gamdtp.profiling import (
    SCENE_FIELDS,
    SCHEMA,
    TrainingStep,
    compiled_latency,
    count_operations,
    cpu_peak_flops,
    exported_latency,
    kept_bytes,
    parameter_counts,
    percentile,
    read_scenes,
    step_memory,
)

ROOT = Path(__file__).resolve().parents[1]
H, F = 6, 4
TINY = {"hidden_dim": 16, "num_heads": 2, "num_modes": 2, "num_rep": 1, "mamba_kwargs": {"d_state": 8, "head_dim": 8}}
NETWORK = {  # a network small enough for a whole profile in a second or two
    "hidden_dim": 8,
    "num_heads": 1,
    "num_modes": 2,
    "num_rep": 1,
    "history_window": 4,
    "prediction_window": 4,
    "mamba_kwargs": {"d_state": 4, "head_dim": 8},
}
NET_OPTIONS = [f"--model.init_args.{key}={json.dumps(value)}" for key, value in NETWORK.items()]
TOP_LEVEL = {
    "schema",
    "command",
    "config",
    "checkpoint",
    "model",
    "dataset",
    "device",
    "torch",
    "threads",
    "scene_splits",
    "skipped",
    "utilisation",
    "parameters",
    "state_bytes",
    "scenes",
    "summary",
    "latency_ms",
}


def _batch() -> Batch:
    return Batch.from_data_list([TargetBuilder(2)(build_graph(random_raw(seed, H, F))) for seed in (1, 2)])


def test_flops_of_a_linear_layer_equal_the_hand_count() -> None:
    """Forward ``2 N I O`` (the bias add is part of addmm), backward twice that (input and weight gradients);
    the elementwise counter sees the sum's ``N O`` inputs."""
    layer = nn.Linear(7, 5)
    x = torch.randn(11, 7, requires_grad=True)
    _, forward = count_operations(lambda: layer(x).sum())
    assert forward.flops == 2 * 11 * 7 * 5
    assert forward.elementwise == 11 * 5
    _, step = count_operations(lambda: layer(x).sum().backward())
    assert step.flops == 3 * 2 * 11 * 7 * 5


def test_flops_of_a_graph_attention_layer_equal_the_hand_count() -> None:
    """Projections: q, k, v and out on the N nodes (``4 x 2 N D D``), edge keys and values on the E edges
    (``2 x 2 E C D``); the edge scores and the weighted sum are elementwise, counted apart."""
    n, d, c, e = 6, 8, 3, 10
    layer = GraphAttention(d, num_heads=2, edge_dim=c).eval()
    x = torch.randn(n, d)
    edge_index = torch.randint(0, n, (2, e))
    edge_attr = torch.randn(e, c)
    _, count = count_operations(lambda: layer(x, edge_index, edge_attr))
    assert count.flops == 4 * 2 * n * d * d + 2 * 2 * e * c * d
    assert count.elementwise >= 3 * e * d  # at least q * k, its sum over the head width and alpha * v


def test_elementwise_count_of_pointwise_ops_and_reductions() -> None:
    x, y = torch.randn(4, 5), torch.randn(4, 5)
    _, count = count_operations(lambda: (x * y + 1).amax(dim=1))
    assert count.flops == 0
    assert count.elementwise == 20 + 20 + 20  # mul, add, the reduction's inputs
    index, source = torch.tensor([0, 2, 2, 1, 0]), torch.randn(5)
    for scatter in (
        lambda: torch.zeros(3).index_add_(0, index, source),
        lambda: torch.zeros(3).scatter_reduce(0, index, source, "amax", include_self=False),
    ):
        assert count_operations(scatter)[1].elementwise == 5  # one per source element


def test_kept_bytes_are_what_the_result_holds() -> None:
    """A temporary freed inside does not count; the result does (4000 bytes of float32)."""
    assert kept_bytes(lambda: torch.ones(1000) * 2) == 4000
    assert kept_bytes(lambda: None) == 0


class _Exp(nn.Module):
    """A "module" whose training step is ``exp(w * x).sum()`` over 250,000 floats (1 MB per tensor)."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(250_000))
        self.hparams: dict[str, float] = {}

    def training_step(self, data: torch.Tensor, batch_idx: int) -> torch.Tensor:
        return (self.weight * data).exp().sum()


def test_step_memory_is_the_hand_count_of_a_step() -> None:
    """Kept: the exp result saved for the backward (1 MB) and the loss (4 bytes), the product ``w * x`` being freed;
    peak: in the backward, the exp result, its gradient and the weight's gradient at once (3 MB)."""
    step = TrainingStep(_Exp())
    data = torch.randn(250_000)
    step(data)  # AdamW's state exists before the measured step
    memory = step_memory(step, data)
    assert memory.kept == 1_000_004
    assert 3_000_000 <= memory.peak < 4_000_000


def _module(**changes: object) -> GAMDTPModule:
    torch.manual_seed(0)
    return GAMDTPModule(dataset="av2", num_historical_steps=H, num_future_steps=F, **{**TINY, **changes})


def test_memory_orders_hpnet_below_gamdtp_as_the_benchmark_does() -> None:
    """The kept bytes of a training step: HPNet's configuration (no Mamba2) keeps less than GAMDTP, the order
    ``benchmarks/bench_model.py`` measures (``held_mib``, the same records); a step's peak is at least what it
    keeps."""
    batch = _batch()
    kept = {}
    for name in ("gamdtp", "hpnet"):
        memory = step_memory(TrainingStep(_module(**CONFIGURATIONS[name])), batch)
        assert memory.peak >= memory.kept > 0
        kept[name] = memory.kept
    assert kept["hpnet"] < kept["gamdtp"], kept


def test_compile_and_export_where_not_available_are_one_line_each() -> None:
    """``--compile`` of a network without Mamba2 (HPNet's configuration) and ``--export`` of a setting that cannot
    be exported are recorded as errors of one line, not raised."""
    hpnet = _module(**CONFIGURATIONS["hpnet"]).net
    assert compiled_latency(hpnet, [], 1, torch.device("cpu")) == {
        "error": "the network has no Mamba2 layer to compile"
    }
    record = exported_latency(_module(max_num_neighbors=4).net, [], 1, "onnx")
    assert record["error"].startswith("onnx export failed: max_num_neighbors cannot be exported")


def test_parameter_counts_per_top_level_module() -> None:
    net = _module().net
    counts = parameter_counts(net)
    assert counts["total"] == counts["trainable"] == sum(p.numel() for p in net.parameters())
    assert sum(counts["modules"].values()) == counts["total"]
    assert {"map_encoder", "proposal", "refinement"} <= set(counts["modules"])


def test_percentile_and_cpu_peak() -> None:
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentile([5.0], 99) == 5.0
    info = "model name\t: X\ncpu MHz\t\t: 2500.000\nflags\t\t: fpu sse2 avx avx2 fma avx512f\n"
    peak, how = cpu_peak_flops(2, info)
    assert peak == 2 * 2.5e9 * 64 and "AVX-512" in how
    assert cpu_peak_flops(1, info.replace("avx512f", "").replace(" fma", ""))[0] == 2.5e9 * 16


def _interaction_root(root: Path) -> Path:
    """A ``LOC`` map and two cases of three cars with futures in ``train`` (the INTERACTION layout)."""
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    cases = {
        case: [
            SyntheticTrack("1", "car", 1, 40, (1.0 + case, 1.7), (4.0, 0.0), track_to_predict=1),
            SyntheticTrack("2", "car", 1, 40, (2.0, 5.2), (3.0, 0.1), track_to_predict=1),
            SyntheticTrack("3", "car", 1, 40, (30.0, 1.7), (-2.0, 0.0), track_to_predict=1),
        ]
        for case in (1, 2)
    }
    write_case_csv(root / "train" / "LOC_train.csv", cases)
    return root


def _config(root: Path) -> list[str]:
    return [
        "--config",
        str(ROOT / "configs" / "interaction.yaml"),
        "--config",
        str(ROOT / "configs" / "cpu_tiny.yaml"),
        "--data.root",
        str(root),
        *NET_OPTIONS,
    ]


@pytest.mark.slow
def test_profile_writes_the_stable_json_schema_of_a_checkpoints_network(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The keys of the file are the schema's (a change of them is a new ``SCHEMA``); the scene is measured and
    summarised; ``--ckpt_path``: the checkpoint's network options (here 4 modes, the config 2) replace the
    config's, with a warning; the printed table names the measurements."""
    root = _interaction_root(tmp_path / "interaction")
    torch.manual_seed(0)
    trained = GAMDTPModule(
        dataset="interaction",
        num_historical_steps=10,
        num_future_steps=30,
        **{**NETWORK, "num_modes": 4},
    )
    ckpt = tmp_path / "model.ckpt"
    torch.save({"state_dict": trained.state_dict(), "hyper_parameters": dict(trained.hparams)}, ckpt)
    output = tmp_path / "profile.json"
    args = [*_config(root), "--num-scenes", "1", "--ckpt_path", str(ckpt), "--output", str(output)]
    assert cli_main(["profile", *args]) == 0
    report = json.loads(output.read_text())
    assert report["schema"] == SCHEMA == "gamdtp.profile/1"
    assert set(report) == TOP_LEVEL
    assert len(report["scenes"]) == 1 and report["scene_splits"] == {"train": 1}
    assert all(set(scene) == set(SCENE_FIELDS) for scene in report["scenes"])
    assert set(report["summary"]) == set(SCENE_FIELDS[2:])
    assert all(set(stats) == {"median", "p99", "max"} for stats in report["summary"].values())
    assert set(report["latency_ms"]) == {"eager", "compiled", "exported"}
    assert set(report["state_bytes"]) == {"parameters", "optimizer"}
    scene = report["scenes"][0]
    assert scene["agents"] == 3 and scene["flops_train"] > 2 * scene["flops_forward"] > 0
    assert scene["peak_bytes"] >= scene["kept_bytes"] > 0 and scene["train_ms"] > 0
    assert report["model"]["network"]["num_modes"] == 4
    assert report["parameters"]["total"] == sum(p.numel() for p in trained.net.parameters())
    assert report["parameters"]["total"] == sum(report["parameters"]["modules"].values())
    captured = capsys.readouterr()
    assert "num_modes 4 (config: 2)" in captured.err
    assert "kept for backward MiB" in captured.out and "training step GFLOP (matmul)" in captured.out
    assert f"wrote {output}" in captured.out


def test_a_root_without_the_split_folders_is_an_error_naming_them(tmp_path: Path) -> None:
    """(``gamdtp profile`` prints it as its one ``error:`` line, as for every FileNotFoundError.)"""
    datamodule = GAMDTPDataModule(str(tmp_path / "nowhere"), "interaction", val_split="val")
    with pytest.raises(FileNotFoundError, match="no scenario to profile in ") as error:
        read_scenes(datamodule, 4)
    assert str(tmp_path / "nowhere" / "train") in str(error.value) and "--data.root" in str(error.value)


SAMPLES = {  # dataset -> (config, sample folder)
    "argoverse1": ("argoverse1.yaml", "argoverse1"),
    "av2": ("av2.yaml", "av2"),
    "interaction": ("interaction.yaml", "interaction"),
}


@pytest.mark.slow
@pytest.mark.parametrize("dataset", sorted(SAMPLES))
def test_profile_on_the_real_samples(dataset: str, sample_data: Path, tmp_path: Path) -> None:
    """The command on one real scene of each dataset's sample, with the dataset's config (tiny network)."""
    config, folder = SAMPLES[dataset]
    output = tmp_path / "profile.json"
    args = ["--config", str(ROOT / "configs" / config), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
    args += ["--data.root", str(sample_data / folder), *NET_OPTIONS, "--num-scenes", "1", "--output", str(output)]
    assert cli_main(["profile", *args]) == 0
    report = json.loads(output.read_text())
    assert report["dataset"] == dataset and len(report["scenes"]) == 1 and not report["skipped"]
    scene = report["scenes"][0]
    assert scene["agents"] > 0 and scene["lanes"] > 0 and scene["flops_train"] > 0 and scene["kept_bytes"] > 0
