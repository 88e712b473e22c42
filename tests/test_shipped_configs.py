"""Every config the package ships builds through the CLI (model, data module, trainer callbacks),
alone or with each ablation overlay on top, so a typo or a renamed argument in a config fails here
rather than at the start of somebody's training run."""

from __future__ import annotations

from pathlib import Path

import pytest

from gamdtp.lightning_cli import build
from gamdtp.model import GAMDTPModule

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
DATASET_CONFIGS = sorted(p for p in CONFIGS.glob("*.yaml") if p.name != "cpu_tiny.yaml")
ABLATIONS = sorted((CONFIGS / "ablation").glob("*.yaml"))


def _build(configs: list[Path], root: Path):
    args = [item for config in configs for item in ("--config", str(config))]
    return build([*args, "--data.root", str(root), "--trainer.default_root_dir", str(root / "run")])


def test_the_configs_are_found() -> None:
    assert len(DATASET_CONFIGS) >= 4 and len(ABLATIONS) >= 3


@pytest.mark.parametrize("config", DATASET_CONFIGS, ids=lambda p: p.name)
def test_dataset_config_builds(config: Path, tmp_path: Path) -> None:
    cli = _build([config], tmp_path)
    assert isinstance(cli.model, GAMDTPModule)
    assert cli.model.dataset == cli.datamodule.dataset
    assert cli.model.num_historical_steps == cli.datamodule.num_historical_steps


@pytest.mark.parametrize("base", ["interaction.yaml", "interaction_ep0_cpu.yaml"])
@pytest.mark.parametrize("ablation", ABLATIONS, ids=lambda p: p.name)
def test_ablation_overlay_builds(base: str, ablation: Path, tmp_path: Path) -> None:
    plain = _build([CONFIGS / base], tmp_path).model.hparams
    ablated = _build([CONFIGS / base, ablation], tmp_path).model.hparams
    changed = {key for key in plain if plain[key] != ablated.get(key)}
    assert changed, f"{ablation.name} changes nothing on top of {base}"
