"""Every config the package ships builds through the CLI (model, data module, trainer callbacks),
alone or with each ablation overlay on top, so a typo or a renamed argument in a config fails here
rather than at the start of somebody's training run."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import pytest
import torch
import yaml
from lightning.pytorch.callbacks import ModelCheckpoint

from gamdtp.cli import main
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.lightning_cli import build
from gamdtp.model import GAMDTPModule

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
OVERLAYS = ("cpu_tiny.yaml", "slurm_requeue.yaml")  # layered after a dataset config
DATASET_CONFIGS = sorted(p for p in CONFIGS.glob("*.yaml") if p.name not in OVERLAYS)
ABLATIONS = sorted((CONFIGS / "ablation").glob("*.yaml"))


def _build(configs: list[Path], root: Path):
    args = [item for config in configs for item in ("--config", str(config))]
    return build([*args, "--data.root", str(root), "--trainer.default_root_dir", str(root / "run")])


def _mamba_layers(model: torch.nn.Module) -> list[str]:
    return [name for name, module in model.named_modules() if isinstance(module, Mamba2)]


OVERLAYS_BUILT = pytest.mark.xdist_group("shipped_overlays")
"""The overlay tests share one worker, so each config combination is built once (:func:`_built`)."""


@functools.cache
def _built(configs: tuple[Path, ...]) -> tuple[dict, list[str]]:
    """The hyper-parameters and the Mamba2 module names of the model that ``configs`` build (once per worker)."""
    with tempfile.TemporaryDirectory() as root:
        model = _build(list(configs), Path(root)).model
    return dict(model.hparams), _mamba_layers(model)


def test_the_configs_are_found() -> None:
    assert len(DATASET_CONFIGS) >= 4 and len(ABLATIONS) >= 3


@pytest.mark.parametrize("config", DATASET_CONFIGS, ids=lambda p: p.name)
def test_dataset_config_builds(config: Path, tmp_path: Path) -> None:
    cli = _build([config], tmp_path)
    assert isinstance(cli.model, GAMDTPModule)
    assert cli.model.dataset == cli.datamodule.dataset
    assert cli.model.num_historical_steps == cli.datamodule.num_historical_steps


def test_slurm_requeue_overlay_builds(tmp_path: Path) -> None:
    """``configs/slurm_requeue.yaml`` gives the trainer Lightning's SLURM environment with requeue on SIGUSR1
    (the requeue itself runs in ``tests/test_resume.py``)."""
    import signal

    from lightning.fabric.plugins.environments import SLURMEnvironment

    cli = _build([CONFIGS / "av2.yaml", CONFIGS / "slurm_requeue.yaml"], tmp_path)
    environment = cli.trainer._accelerator_connector.cluster_environment
    assert isinstance(environment, SLURMEnvironment)
    assert environment.auto_requeue and environment.requeue_signal == signal.SIGUSR1


@pytest.mark.slow
@OVERLAYS_BUILT
@pytest.mark.parametrize("base", ["interaction.yaml", "interaction_ep0_cpu.yaml"])
@pytest.mark.parametrize("ablation", ABLATIONS, ids=lambda p: p.name)
def test_ablation_overlay_builds(base: str, ablation: Path) -> None:
    plain, _ = _built((CONFIGS / base,))
    ablated, _ = _built((CONFIGS / base, ablation))
    changed = {key for key in plain if plain[key] != ablated.get(key)}
    assert changed, f"{ablation.name} changes nothing on top of {base}"
    declared = yaml.safe_load(ablation.read_text())["model"]["init_args"]
    assert changed == set(declared), f"{ablation.name} changes {sorted(changed)}, its file says {sorted(declared)}"
    assert all(ablated[key] == value for key, value in declared.items())


@pytest.mark.slow
@OVERLAYS_BUILT
@pytest.mark.parametrize("base", ["interaction.yaml", "interaction_ep0_cpu.yaml", "argoverse1.yaml"])
def test_hpnet_baseline_holds_no_mamba(base: str, tmp_path: Path) -> None:
    """The HPNet config is attention everywhere: no Mamba2 module anywhere in the network (GAM branches,
    Mamba block, quality score), while the plain GAMDTP config and every other ablation keep some."""
    hpnet = _build([CONFIGS / base, CONFIGS / "ablation" / "hpnet.yaml"], tmp_path).model
    assert _mamba_layers(hpnet) == []
    assert hpnet.net.quality_score is None and len(hpnet.net.proposal.backbone.mamba_block.layers) == 0
    for overlay in [None, *(p for p in ABLATIONS if p.name != "hpnet.yaml")]:
        configs = (CONFIGS / base,) if overlay is None else (CONFIGS / base, overlay)
        assert _built(configs)[1], overlay


@pytest.mark.slow
@pytest.mark.parametrize("config", DATASET_CONFIGS, ids=lambda p: p.name)
def test_last_checkpoint_is_the_latest_state(config: Path, tmp_path: Path) -> None:
    """``last.ckpt`` holds the final step, not the best one (``ModelCheckpoint(save_last=True)`` next
    to a monitored top-k writes ``last`` only when the top-k saves, since Lightning 2.6). With
    ``lr: 0`` the monitored metric never changes, so the top 3 are the first three validations and a
    ``last.ckpt`` that followed them would hold step 3 of 5."""
    from synthetic_av2 import write_av2_scenario

    if "av2" not in config.name:
        cli = _build([config], tmp_path)
        callbacks = [c for c in cli.trainer.callbacks if isinstance(c, ModelCheckpoint)]
        assert [c.monitor is None for c in callbacks] == [False, True]
        assert callbacks[1].filename == "last" and not callbacks[1].save_last and callbacks[1].save_top_k == 1
        return
    for split in ("train", "val"):
        write_av2_scenario(
            tmp_path / "av2" / split, scenario_id=f"{split}0", seed=3, num_other_agents=1, num_lanes_across=1
        )
    args = [
        "--config", str(config), "--config", str(CONFIGS / "cpu_tiny.yaml"),
        "--data.root", str(tmp_path / "av2"), "--data.cache_dir", str(tmp_path / "cache"),
        "--trainer.default_root_dir", str(tmp_path / "run"), "--trainer.max_epochs", "5",
        "--trainer.enable_progress_bar", "false", "--model.init_args.lr", "0.0",
        "--data.train_batch_size", "1", "--data.val_batch_size", "1",
    ]  # fmt: skip
    assert main(["fit", *args]) == 0
    checkpoints = tmp_path / "run" / "lightning_logs" / "version_0" / "checkpoints"
    last = torch.load(checkpoints / "last.ckpt", weights_only=True)
    best = [path for path in checkpoints.glob("*.ckpt") if path.name != "last.ckpt"]
    assert last["global_step"] == 5 and last["epoch"] == 4
    assert sorted(torch.load(path, weights_only=True)["global_step"] for path in best) == [1, 2, 3]


def test_the_benchmarks_hpnet_is_the_shipped_hpnet_config() -> None:
    """bench_model.py's ``hpnet`` row sets exactly what configs/ablation/hpnet.yaml sets, and its breakdown
    rows each add one of GAMDTP's parts to it (so every row is what its name says)."""
    from benchmarks.bench_model import BREAKDOWN, CONFIGURATIONS

    shipped = yaml.safe_load((ROOT / "configs" / "ablation" / "hpnet.yaml").read_text())["model"]["init_args"]
    assert CONFIGURATIONS["hpnet"] == shipped
    differences = {
        name: {k for k in shipped if overrides.get(k) != shipped[k]} for name, overrides in BREAKDOWN.items()
    }
    assert differences == {
        "gam_mamba_only": {"fusion"}, "block_only": {"num_mamba_layers"}, "score_only": {"use_score"}
    }  # fmt: skip
