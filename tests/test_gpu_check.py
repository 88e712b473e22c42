"""benchmarks/gpu_check.py, the GPU check of issue 28, on its CPU path (``--device cpu --tiny``)."""

from __future__ import annotations

import importlib
import importlib.util
import json
from pathlib import Path

import pytest
import torch

from benchmarks.gpu_check import CHECKS, SCHEMA, check_compile, main, memory_predictor, relative_error


@pytest.mark.slow
def test_the_cpu_path_runs_every_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every check passes on the CPU (compile: skipped, CUDA only), the memory rows within 25 % of the estimate
    (``--estimate``: the scenes' kept bytes at batch 1); the JSON holds a record per check."""
    assert main(["--out", str(tmp_path), "--device", "cpu", "--tiny", "--estimate"]) == 0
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


def test_without_a_memory_model_predict_the_estimate_is_named() -> None:
    predictor, name = memory_predictor()
    spec = importlib.util.find_spec("gamdtp.memory_model")
    if spec is None or not callable(getattr(importlib.import_module("gamdtp.memory_model"), "predict", None)):
        assert predictor is None and "kept bytes at batch 1" in name
    else:
        assert callable(predictor) and "gamdtp.memory_model.predict" in name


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
