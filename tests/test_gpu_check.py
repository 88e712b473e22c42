"""benchmarks/gpu_check.py, the GPU check of issue 28, on its CPU path (``--device cpu --tiny``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from benchmarks.gpu_check import CHECKS, SCHEMA, build_module, check_compile, main, relative_error, scene_graphs
from datamodules.memory_sizes import SIZES, MemoryModel, scene_sizes
from gamdtp import memory_model

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_cpu_path_runs_every_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every check passes on the CPU (compile: skipped, CUDA only), the memory rows within 25 % of the memory model
    (for the tiny configuration: one fit on the check's scenes); the JSON holds a record per check."""
    assert main(["--out", str(tmp_path), "--device", "cpu", "--tiny"]) == 0
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["schema"] == SCHEMA and report["tiny"] and report["device"] == "cpu"
    assert list(report["checks"]) == list(CHECKS)
    checks = report["checks"]
    assert all(checks[name]["ok"] is True for name in ("ssd_scan", "mamba2", "train_step", "memory")), checks
    assert checks["compile"] == {"ok": None, "skipped": "CUDA only", "seconds": checks["compile"]["seconds"]}
    assert checks["ssd_scan"]["relative_errors"]["y"] < 1e-4 and "grad_B" in checks["ssd_scan"]["relative_errors"]
    assert checks["train_step"]["fp32"]["finite"] and checks["train_step"]["bf16"]["finite"]
    (row,) = checks["memory"]["rows"]
    assert row["batch_size"] == 2 and row["peak_bytes"] >= row["kept_bytes"] > 0
    assert row["prediction"] == checks["memory"]["prediction"] == "a model fit now on the check's 2 scenes on cpu"
    out = capsys.readouterr().out
    assert "ssd_scan    ok" in out and "compile     skipped  CUDA only" in out
    assert "5 of 5 checks passed or skipped" in out and str(tmp_path / "gpu_check.json") in out


def test_a_memory_model_far_from_the_measured_peak_fails_the_check(tmp_path: Path) -> None:
    """A given predictor is called with the network and each batch; 1 MiB for a batch that peaks higher fails."""
    calls = []

    def predict(network: torch.nn.Module, batch: object) -> float:
        calls.append(batch.num_graphs)
        return 2.0**20

    args = ["--out", str(tmp_path), "--device", "cpu", "--tiny", "--only", "memory", "--batch-sizes", "1"]
    assert main(args, predictor=predict) == 1
    memory = json.loads((tmp_path / "gpu_check.json").read_text())["checks"]["memory"]
    (row,) = memory["rows"]
    assert calls == [1] and not memory["ok"] and row["predicted_bytes"] == 2.0**20
    assert row["peak_over_predicted"] == row["peak_bytes"] / 2**20 > 1.25


@pytest.mark.slow
def test_the_paper_configuration_is_predicted_by_its_stored_model() -> None:
    """The check's AV2 module (dropout 0) is predicted by ``benchmarks/results/memory_models/av2.json`` (fit with
    dropout 0.1), not by the HPNet configuration's model; the tiny one has none stored."""
    found = memory_model.stored_model(build_module(tiny=False))
    assert found is not None and Path(found[1]).name == "av2.json"
    assert found[0].identity["config"] == ["configs/av2.yaml"]
    assert memory_model.stored_model(build_module(tiny=True)) is None
    hpnet = memory_model.module_from_configs([str(ROOT / c) for c in memory_model.PAPER_CONFIGS["av2_hpnet"]])[0]
    assert Path(memory_model.stored_model(hpnet)[1]).name == "av2_hpnet.json"


def test_predicted_peak_is_the_peak_factor_times_the_kept_bytes_plus_the_gradients() -> None:
    """A hand-set model on a batch of two scenes: ``PEAK_FACTOR * margin * (intercept + w . (sizes_1 + sizes_2))
    + 4 bytes per parameter``, the sizes read scene by scene."""
    module = build_module(tiny=True)
    spec = memory_model.size_spec(module)
    weights = {name: float(i + 1) for i, name in enumerate(SIZES)}
    model = MemoryModel(spec=spec, coefficients=weights, intercept=1000.0, margin=1.5)
    scenes, _ = scene_graphs(tiny=True, data_root=None, count=2)
    sizes = [scene_sizes(scene, spec) for scene in scenes]
    kept = 1.5 * (1000.0 + sum(float(np.dot(row, [weights[name] for name in SIZES])) for row in sizes))
    parameters = sum(p.numel() for p in module.parameters())
    expected = memory_model.PEAK_FACTOR * kept + 4 * parameters
    assert memory_model.predicted_peak(model, module, Batch.from_data_list(scenes)) == pytest.approx(expected)


def test_relative_error_is_over_the_largest_reference_value() -> None:
    reference = torch.tensor([1.0, -4.0], dtype=torch.float64)
    assert relative_error(torch.tensor([1.5, -4.0]), reference) == pytest.approx(0.125)
    assert relative_error(torch.zeros(0), torch.zeros(0)) == 0.0


@pytest.mark.slow
def test_the_compile_check_compares_with_eager() -> None:
    """The compile check's code path on a CPU with dynamo's ``eager`` backend (the GPU run uses inductor)."""
    record = check_compile(torch.device("cpu"), {"d_state": 4, "head_dim": 8, "expand": 1}, 8, "eager", (4, 6), 2)
    assert record["ok"] and record["relative_error_output"] == 0.0
    assert record["warmup_s"] > 0 and set(record["steady_ms"]) == {"eager", "compiled"}
