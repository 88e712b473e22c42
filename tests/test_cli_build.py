"""`gamdtp.lightning_cli.build`: the CLI's objects from configs, without running (the notebook path)."""

from __future__ import annotations

from pathlib import Path

from gamdtp.lightning_cli import build
from gamdtp.model import GAMDTPModule

ROOT = Path(__file__).resolve().parents[1]


def test_build_links_data_values_into_the_model(tmp_path: Path) -> None:
    cli = build(
        [
            "--config",
            str(ROOT / "configs" / "interaction.yaml"),
            "--config",
            str(ROOT / "configs" / "cpu_tiny.yaml"),
            "--data.root",
            str(tmp_path),
            "--data.num_historical_steps",
            "7",
        ]
    )
    assert isinstance(cli.model, GAMDTPModule)
    assert cli.model.dataset == cli.datamodule.dataset == "interaction"
    assert cli.model.num_historical_steps == 7 and cli.model.hparams.hidden_dim == 16


def test_build_takes_a_baseline_model(tmp_path: Path) -> None:
    cli = build(
        [
            "--config",
            str(ROOT / "configs" / "av2.yaml"),
            "--data.root",
            str(tmp_path),
            "--model",
            "gamdtp.baselines.ConstantVelocity",
        ]
    )
    assert type(cli.model).__name__ == "ConstantVelocity" and cli.model.num_future_steps == 60
