"""GAMDTPModule takes the network's hyper-parameters as GAMDTPConfig's fields: each one reaches the
network, the CLI exposes each one with the dataclass's type and default, and checkpoints' flat hparams
rebuild the same network."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
import torch
from raw_scenarios import random_raw
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from gamdtp.lightning_cli import build
from gamdtp.model import GAMDTPModule
from gamdtp.network import GAMDTP, GAMDTPConfig
from gamdtp.yaw import yaw_from_current_step

ROOT = Path(__file__).resolve().parents[1]
H, F = 6, 8
BASE: dict[str, Any] = {
    "hidden_dim": 16,
    "num_heads": 2,
    "num_modes": 2,
    "num_rep": 1,
    "lane_hops": 1,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8, "chunk_size": 8},
}
NON_DEFAULT: dict[str, Any] = {
    "hidden_dim": 24,
    "num_heads": 4,
    "num_modes": 3,
    "num_rep": 3,
    "fusion": "sum",
    "use_score": False,
    "num_mamba_layers": 2,
    "dropout": 0.25,
    "lane_radius": 12.5,
    "agent_radius": 7.5,
    "history_window": 4,
    "prediction_window": 3,
    "lane_hops": 2,
    "max_num_neighbors": 5,
    "mamba_kwargs": {"d_state": 4, "head_dim": 8, "chunk_size": 4},
    "gam_residual": "single",
    "mode_anchor_std": 1.5,
    "agent_order": "reverse",
    "mode_order": "bidirectional",
}
"""A value other than the default (and other than BASE's) for every network field but ``H`` and ``F``."""

NETWORK_FIELDS = [
    f.name for f in dataclasses.fields(GAMDTPConfig) if f.name not in ("num_historical_steps", "num_future_steps")
]


def _shapes(net: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    return {name: tuple(value.shape) for name, value in net.state_dict().items()}


def test_every_field_has_a_non_default_value_here() -> None:
    assert sorted(NON_DEFAULT) == sorted(NETWORK_FIELDS), "add the new GAMDTPConfig field to NON_DEFAULT"
    defaults = GAMDTPConfig(num_historical_steps=H, num_future_steps=F)
    for name, value in NON_DEFAULT.items():
        assert value != getattr(defaults, name) and value != BASE.get(name, getattr(defaults, name)), name


@pytest.mark.slow
@pytest.mark.parametrize("name", NETWORK_FIELDS)
def test_every_config_field_reaches_the_network(name: str) -> None:
    fields = {**BASE, name: NON_DEFAULT[name]}
    module = GAMDTPModule(dataset="interaction", num_historical_steps=H, num_future_steps=F, **fields)
    assert getattr(module.net.config, name) == NON_DEFAULT[name]
    assert module.net.config == GAMDTPConfig(num_historical_steps=H, num_future_steps=F, **fields)
    torch.manual_seed(0)
    direct = GAMDTP(GAMDTPConfig(num_historical_steps=H, num_future_steps=F, **fields))
    assert _shapes(module.net) == _shapes(direct)
    assert module.hparams[name] == NON_DEFAULT[name]  # saved flat, as checkpoints store it
    assert GAMDTPModule(**module.hparams).net.config == module.net.config


def test_unknown_network_argument_is_an_error() -> None:
    with pytest.raises(TypeError, match="hiden_dim"):
        GAMDTPModule(dataset="interaction", hiden_dim=16)


def test_windows_are_clamped_to_the_observed_steps() -> None:
    module = GAMDTPModule(dataset="interaction", num_historical_steps=H, num_future_steps=F, **BASE)
    assert module.net.config.history_window == module.net.config.prediction_window == H  # defaults: all H
    config = GAMDTPConfig(num_historical_steps=H, num_future_steps=F, history_window=50, prediction_window=2)
    assert (config.history_window, config.prediction_window) == (H, 2)


def test_the_cli_exposes_every_field_flat(tmp_path: Path) -> None:
    values = {name: NON_DEFAULT[name] for name in ("lane_radius", "agent_order", "mamba_kwargs", "use_score")}
    args = ["--config", str(ROOT / "configs" / "interaction.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
    args += ["--data.root", str(tmp_path)]
    for name, value in values.items():
        args += [f"--model.init_args.{name}", str(value).replace("'", "")]
    cli = build(args)
    init_args = cli.config["model"]["init_args"].as_dict()
    assert set(NETWORK_FIELDS) <= set(init_args), "every GAMDTPConfig field is a model.init_args option"
    for name, value in values.items():
        assert getattr(cli.model.net.config, name) == value, name
    defaults = GAMDTPConfig()
    for name in ("fusion", "gam_residual", "mode_anchor_std", "max_num_neighbors"):
        assert init_args[name] == getattr(defaults, name), name  # cpu_tiny.yaml does not set these


def test_submission_yaw_is_one_setting_for_predictions_and_collision_metrics() -> None:
    raws = [random_raw(seed, num_historical_steps=H, num_future_steps=F) for seed in (1, 2)]
    batch = Batch.from_data_list([build_graph(raw) for raw in raws])
    module = GAMDTPModule(
        dataset="av2", num_historical_steps=H, num_future_steps=F, submission_yaw="diff", **BASE
    ).eval()
    assert module.val_metrics.yaw == module.test_metrics.yaw == "diff"
    with torch.no_grad():
        predictions = module.predict_step(batch)
    agent = batch["agent"]
    rows = module.submitted_agents(batch).nonzero().flatten()
    local = predictions.trajectories - batch.origin.view(-1, 2).double()[agent.batch[rows]].view(-1, 1, 1, 2)
    expected = yaw_from_current_step(local, agent.position[rows, H - 1], agent.heading[rows, H - 1], "diff")
    assert torch.allclose(predictions.yaw, expected)
    assert not torch.allclose(
        expected, yaw_from_current_step(local, agent.position[rows, H - 1], agent.heading[rows, H - 1])
    )
    with pytest.raises(ValueError, match="submission_yaw"):
        GAMDTPModule(dataset="interaction", submission_yaw="spline", **BASE)
