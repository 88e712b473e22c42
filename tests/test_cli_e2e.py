"""`gamdtp fit -> validate -> test -> predict` through the Lightning CLI on each dataset's real sample.

Each run uses the dataset's own config with ``configs/cpu_tiny.yaml`` layered on top, a cache in a
temporary folder (the samples may be read-only), and a couple of batches. The submission file that
``predict`` writes must pass ``gamdtp validate-submission``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from gamdtp.benchmarks import benchmark
from gamdtp.cli import main
from gamdtp.lightning_cli import run

ROOT = Path(__file__).resolve().parents[1]

# dataset -> (config, sample folder, extra data options): the samples have no separate validation
# split for INTERACTION and no ground truth in the AV1 / AV2 test splits, so test runs on `val`.
CASES = {
    "argoverse1": ("argoverse1.yaml", "argoverse1", ["--data.test_split", "val"]),
    "av2": ("av2.yaml", "av2", ["--data.test_split", "val", "--data.predict_split", "test"]),
    "interaction": ("interaction.yaml", "interaction", ["--data.val_split", "train", "--data.test_split", "train"]),
}


def _metrics(run_dir: Path) -> list[dict[str, str]]:
    files = sorted(run_dir.glob("lightning_logs/version_*/metrics.csv"))
    assert files, f"no metrics.csv under {run_dir}"
    with files[0].open() as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
@pytest.mark.parametrize("dataset", sorted(CASES))
def test_fit_validate_test_predict(dataset: str, sample_data: Path, tmp_path: Path) -> None:
    config, folder, extra = CASES[dataset]
    common = [
        "--config",
        str(ROOT / "configs" / config),
        "--config",
        str(ROOT / "configs" / "cpu_tiny.yaml"),
        "--data.root",
        str(sample_data / folder),
        "--data.cache_dir",
        str(tmp_path / "cache"),
        "--trainer.default_root_dir",
        str(tmp_path / "run"),
        *extra,
    ]
    limits = ["--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1", "--trainer.max_epochs", "1"]
    assert main(["fit", *common, *limits]) == 0
    rows = _metrics(tmp_path / "run")
    assert any(row.get("train_loss") for row in rows), "fit logged no training loss"
    checkpoint = tmp_path / "run" / "lightning_logs" / "version_0" / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()

    for stage, limit in (("validate", "--trainer.limit_val_batches"), ("test", "--trainer.limit_test_batches")):
        cli = run(stage, [*common, limit, "1", "--ckpt_path", str(checkpoint)])
        prefix = "val" if stage == "validate" else "test"
        ranking = f"{prefix}_minJointFDE" if dataset == "interaction" else f"{prefix}_brier_minFDE"
        value = cli.trainer.callback_metrics[ranking]
        assert torch.isfinite(value) and value > 0, f"{stage}: {ranking}={value}"
    assert main(["predict", *common, "--ckpt_path", str(checkpoint)]) == 0
    submission = tmp_path / "run" / "submission" / benchmark(dataset).submission_file
    assert submission.is_file()
    assert main(["validate-submission", str(submission)]) == 0
