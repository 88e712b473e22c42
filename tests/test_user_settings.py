"""What the user sets is what runs, or one line says otherwise (issue 30, items 1-6 and 10).

* a checkpoint and the config: evaluation options are the config's, the network's come from the
  checkpoint (a differing value is a warning line), a checkpoint of another setup is one error line;
* config mistakes name the key, the value and the accepted ones (the closest suggested);
* a split the command needs that is missing or holds no scene is an error before anything is converted,
  and a failed start leaves no empty run folder;
* the learning-rate schedule follows the trainer's length;
* no advertisement, deprecation or "monitored key" noise.

Everything runs in this process on generated INTERACTION files (two cases, one map) with the tiny
model of ``configs/cpu_tiny.yaml``.
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import warnings
from pathlib import Path

import lightning
import pytest
import torch
import yaml
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm

from gamdtp.checkpoint_io import CheckpointContents, reconcile_model_options
from gamdtp.cli import main
from gamdtp.lightning_cli import build, run
from gamdtp.model import DATA, EVALUATION, FROM_CONFIG, NETWORK, RUNTIME, TRAINING, ForecastingModule, GAMDTPModule
from gamdtp.network import GAMDTPConfig
from tests.test_optim import scheduled_rates

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["--config", str(ROOT / "configs" / "interaction.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
AV2_CONFIGS = ["--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
QUIET = ["--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]


def _cases() -> dict[int, list[SyntheticTrack]]:
    """Two cases of three cars; car 3 enters at frame 5, so it is visible at the current step (frame 10)
    but not at every step: ``eval_agents`` current scores it, fully_visible does not."""
    return {
        case: [
            SyntheticTrack("1", "car", 1, 40, (1.0 + case, 1.7), (4.0 + 0.3 * case, 0.0)),
            SyntheticTrack("2", "car", 1, 40, (2.0, 5.2 - 0.1 * case), (3.0, 0.1)),
            SyntheticTrack("3", "car", 5, 40, (8.0, 1.8), (2.0 + case, 0.0)),
        ]
        for case in (1, 2)
    }


@pytest.fixture(scope="module")
def interaction_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``maps/LOC.osm`` with ``train/LOC_train.csv`` and ``val/LOC_val.csv``, two cases each."""
    root = tmp_path_factory.mktemp("interaction") / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    for split in ("train", "val"):
        write_case_csv(root / split / f"LOC_{split}.csv", _cases())
    return root


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _save(module: GAMDTPModule, path: Path, hparams: bool = True) -> Path:
    """A checkpoint as ``gamdtp fit`` writes it (the CLI's ``_class_path``), weights and hyper-parameters only."""
    checkpoint = {"state_dict": module.state_dict(), "pytorch-lightning_version": lightning.__version__}
    if hparams:
        checkpoint["hyper_parameters"] = {"_class_path": "gamdtp.model.GAMDTPModule", **module.hparams}
    torch.save(checkpoint, path)
    return path


@pytest.fixture(scope="module")
def checkpoint(interaction_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint of the configured tiny INTERACTION model (random weights, ``eval_agents: current``)."""
    torch.manual_seed(0)
    module = build([*CONFIGS, "--data.root", str(interaction_root)]).model
    assert module.hparams.eval_agents == "current"
    return _save(module, tmp_path_factory.mktemp("checkpoint") / "tiny.ckpt")


def _data(root: Path, cache: Path, run_dir: Path) -> list[str]:
    return [
        "--data.root", str(root), "--data.cache_dir", str(cache), "--data.preprocess_workers", "0",
        "--trainer.default_root_dir", str(run_dir), *QUIET,
    ]  # fmt: skip


def _one_error(err: str, command: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"gamdtp {command}: error:")]
    assert len(lines) == 1, err
    return lines[0]


# --- item 1: evaluation options with a checkpoint ----------------------------------------------------


def test_every_module_argument_is_classified() -> None:
    """A new argument of the module (or field of the network) must say whose value a run from a
    checkpoint uses: the config's (evaluation), the checkpoint's (network, training) or both (data)."""
    kinds = {DATA, NETWORK, TRAINING, EVALUATION, RUNTIME}
    for module_class in (ForecastingModule, GAMDTPModule):
        arguments = [name for name in inspect.signature(module_class.__init__).parameters if name != "self"]
        if module_class is GAMDTPModule:
            arguments = [name for name in arguments if name != "network"]
            arguments += [f.name for f in dataclasses.fields(GAMDTPConfig)]
        assert sorted(module_class.OPTION_KINDS) == sorted(set(arguments)), module_class
        assert set(module_class.OPTION_KINDS.values()) <= kinds
    evaluation = {name for name, kind in GAMDTPModule.OPTION_KINDS.items() if kind in FROM_CONFIG}
    assert evaluation == {"eval_agents", "keep_proposal_below", "submission_yaw", "compile_mamba"}
    assert {name for name, kind in GAMDTPModule.OPTION_KINDS.items() if kind == DATA} == {
        "dataset", "num_historical_steps", "num_future_steps"
    }  # fmt: skip


def _validate(args: list[str]) -> dict[str, float]:
    cli = run("validate", args)
    return {key: float(value) for key, value in cli.trainer.callback_metrics.items()}


@pytest.mark.slow
def test_validate_uses_the_configured_eval_agents_not_the_checkpoints(
    interaction_root: Path, cache_dir: Path, checkpoint: Path, tmp_path: Path
) -> None:
    common = [*CONFIGS, "--ckpt_path", str(checkpoint)]
    current = _validate([*common, *_data(interaction_root, cache_dir, tmp_path / "current")])
    fully = _validate(
        [
            *common,
            *_data(interaction_root, cache_dir, tmp_path / "fully"),
            "--model.init_args.eval_agents",
            "fully_visible",
        ]
    )
    assert current["val_minJointFDE"] != fully["val_minJointFDE"]  # car 3 scored, then not
    recorded = yaml.safe_load((tmp_path / "fully" / "lightning_logs" / "version_0" / "hparams.yaml").read_text())
    assert recorded["eval_agents"] == "fully_visible"


def test_a_network_option_that_differs_is_the_checkpoints_with_a_warning(
    interaction_root: Path, cache_dir: Path, checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [*CONFIGS, "--ckpt_path", str(checkpoint), *_data(interaction_root, cache_dir, tmp_path / "run")]
    args += ["--model.init_args.lane_radius", "12.5", "--model.init_args.keep_proposal_below", "0.5"]
    cli = run("validate", [*args, "--trainer.limit_val_batches", "0"])
    assert cli.model.net.config.lane_radius == 80.0 and cli.model.hparams.keep_proposal_below == 0.5
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("gamdtp validate: warning:")]
    assert len(lines) == 1 and "lane_radius 80.0 (config: 12.5)" in lines[0] and str(checkpoint) in lines[0]


def test_training_options_are_the_checkpoints_and_only_fit_warns(checkpoint: Path) -> None:
    contents = CheckpointContents.read(checkpoint)
    config = {**contents.hparams, "lr": 0.25, "eval_agents": "fully_visible"}
    for command, warned in (("validate", False), ("fit", True)):
        reconciled = reconcile_model_options(contents, GAMDTPModule, config, command)
        assert reconciled.values["lr"] == contents.hparams["lr"]
        assert reconciled.values["eval_agents"] == "fully_visible"
        assert any("lr" in line and "(config: 0.25)" in line for line in reconciled.warnings) == warned


# --- item 2: a checkpoint of another setup ------------------------------------------------------------


def test_a_checkpoint_of_another_dataset_is_one_line(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["validate", *AV2_CONFIGS, *_data(tmp_path / "av2", tmp_path / "cache", tmp_path / "run"),
                   "--ckpt_path", str(checkpoint)])  # fmt: skip
    assert status == 2
    line = _one_error(capsys.readouterr().err, "validate")
    assert "another setup" in line and str(checkpoint) in line and "pass the config it was trained with" in line
    for difference in ("dataset 'interaction' (config: 'av2')", "num_future_steps 30 (config: 60)"):
        assert difference in line
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_a_checkpoint_without_hyper_parameters_that_does_not_fit_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    small = GAMDTPModule(
        dataset="interaction", num_historical_steps=10, num_future_steps=30, hidden_dim=8, num_heads=2, num_rep=1,
        mamba_kwargs={"d_state": 8, "head_dim": 8, "expand": 2},
    )  # fmt: skip
    path = _save(small, tmp_path / "weights.ckpt", hparams=False)
    status = main(["test", *CONFIGS, *_data(tmp_path / "none", tmp_path / "cache", tmp_path / "run"),
                   "--ckpt_path", str(path)])  # fmt: skip
    assert status == 2
    line = _one_error(capsys.readouterr().err, "test")
    assert "does not fit the configured model" in line and "differ in shape" in line and "[16, " in line
    assert not (tmp_path / "run" / "lightning_logs").exists()


# --- item 3: config mistakes name the key ---------------------------------------------------------------


CALLBACK_TYPO = """trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitr: val_minJointFDE}
"""
MISTAKES = {
    "cli-key": (
        ["--model.init_args.hiden_dim", "32"],
        ["model.init_args.hiden_dim = '32'", "model.init_args.hidden_dim?"],
    ),
    "yaml-key": (
        "model:\n  init_args:\n    lane_raduis: 30.0\n",
        ["lane_raduis = 30.0", "model.init_args.lane_radius?"],
    ),
    "choice": (
        "model:\n  init_args:\n    agent_order: backwards\n",
        ["invalid value 'backwards' for model.init_args.agent_order", "'forward', 'reverse', 'bidirectional'"],
    ),
    "close-choice": (
        ["--model.init_args.mode_order", "revrse"],
        ["'revrse' for model.init_args.mode_order", "'reverse'?"],
    ),
    "data-key": (["--data.datset", "av2"], ["unknown option 'data.datset'", "did you mean 'data.dataset'?"]),
    "literal": (["--data.on_error", "skp"], ["invalid value 'skp' for data.on_error", "'raise', 'skip'", "'skip'?"]),
    "callback-key": (CALLBACK_TYPO, ["'monitr' of lightning.pytorch.callbacks.ModelCheckpoint", "'monitor'?"]),
    "refused-value": (
        ["--model.init_args.hidden_dim", "30", "--model.init_args.num_heads", "4"],
        ["hidden_dim=30 is not divisible by num_heads=4"],
    ),
}
"""Mistake (command-line arguments, or a config file's text) -> what its one error line says."""


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_config_mistakes_are_one_line_naming_the_key(
    mistake: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    extra, expected = MISTAKES[mistake]
    if isinstance(extra, str):
        (tmp_path / "mistake.yaml").write_text(extra)
        extra = ["--config", str(tmp_path / "mistake.yaml")]
    status = main(["fit", *CONFIGS, *_data(tmp_path / "none", tmp_path / "cache", tmp_path / "run"), *extra])
    assert status == 2
    line = _one_error(capsys.readouterr().err, "fit")
    assert all(part in line for part in expected), line


# --- items 4 and 6: missing and empty splits, no empty run folder ----------------------------------------


def test_a_config_pointed_at_another_datasets_folder_is_an_error(
    interaction_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = _data(interaction_root, tmp_path / "cache", tmp_path / "run")
    status = main(["fit", *AV2_CONFIGS, *args])
    assert status == 2
    line = _one_error(capsys.readouterr().err, "fit")
    assert f"folder {interaction_root / 'train'} holds no av2 scenario" in line
    assert "scenario_<id>.parquet" in line and "data.dataset" in line
    assert not (tmp_path / "run" / "lightning_logs").exists()


def test_a_missing_val_folder_is_found_before_anything_is_converted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    write_case_csv(root / "train" / "LOC_train.csv", _cases())
    status = main(["fit", *CONFIGS, *_data(root, tmp_path / "cache", tmp_path / "run")])
    assert status == 2
    line = _one_error(capsys.readouterr().err, "fit")
    assert f"folder {root / 'val'} does not exist" in line and "data.parts.val" in line and "case_range" in line
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


@pytest.mark.slow
def test_validating_on_held_out_cases_of_the_training_split(
    interaction_root: Path, cache_dir: Path, tmp_path: Path
) -> None:
    """The README's way to validate on data without a val folder: cases of one file kept apart."""
    parts = (
        "{train: [{name: a, split: train, options: {case_range: [1, 1]}}], "
        "val: [{name: b, split: train, options: {case_range: [2, 2]}}]}"
    )
    args = [*CONFIGS, *_data(interaction_root, cache_dir, tmp_path / "run"), "--data.parts", parts]
    cli = run("fit", [*args, "--trainer.max_steps", "1", "--trainer.num_sanity_val_steps", "0"])
    assert cli.trainer.global_step == 1 and "val_minJointFDE" in cli.trainer.callback_metrics


def test_a_failed_start_leaves_no_empty_run_folder(
    interaction_root: Path, cache_dir: Path, checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(self: ForecastingModule, stage: str) -> None:
        raise RuntimeError("the model failed to set up")

    monkeypatch.setattr(ForecastingModule, "setup", fail)
    args = [*CONFIGS, "--ckpt_path", str(checkpoint), *_data(interaction_root, cache_dir, tmp_path / "run")]
    with pytest.raises(RuntimeError, match="failed to set up"):
        run("validate", args)
    assert not (tmp_path / "run" / "lightning_logs").exists()


# --- item 5: one schedule length ------------------------------------------------------------------------


def _epoch_rates(args: list[str], epochs: int) -> list[float]:
    cli = build(args)
    module = cli.model
    module.trainer = cli.trainer
    return scheduled_rates(module, epochs)[1]


def test_the_schedule_follows_the_trainers_epochs(tmp_path: Path) -> None:
    rates = _epoch_rates([*CONFIGS, "--data.root", str(tmp_path), "--trainer.max_epochs", "4"], 4)
    assert rates == pytest.approx([1.0, 1.0, 0.75, 0.25])  # a 1-epoch warm-up, then the cosine over 4 epochs


@pytest.mark.slow
def test_a_run_bounded_by_max_steps_alone_ends_its_schedule_there(
    interaction_root: Path, cache_dir: Path, tmp_path: Path
) -> None:
    """No trainer.max_epochs: the two steps (two epochs of one batch) are the schedule's length."""
    args = [*CONFIGS, *_data(interaction_root, cache_dir, tmp_path / "run"), "--trainer.max_epochs", "null"]
    cli = run("fit", [*args, "--trainer.max_steps", "2", "--trainer.limit_val_batches", "0"])
    assert cli.trainer.current_epoch == 2 and cli.trainer.optimizers[0].param_groups[0]["lr"] == 0.0


@pytest.mark.parametrize("config", ["av2.yaml", "argoverse1.yaml", "interaction.yaml"])
def test_the_shipped_schedules_are_unchanged(config: str, tmp_path: Path) -> None:
    """The dataset configs trained 4 warm-up epochs and a cosine over 64, as trainer.max_epochs says."""
    cli = build(["--config", str(ROOT / "configs" / config), "--data.root", str(tmp_path)])
    cli.model.trainer = cli.trainer
    assert cli.trainer.max_epochs == 64 and cli.model._schedule_steps("epoch", 1) == 64


def test_a_schedule_other_than_the_trainers_is_a_warning(tmp_path: Path) -> None:
    cli = build(
        [*CONFIGS, "--data.root", str(tmp_path), "--trainer.max_epochs", "4", "--model.init_args.max_epochs", "2"]
    )
    cli.model.trainer = cli.trainer
    with pytest.warns(UserWarning, match=r"model.max_epochs=2 .* trainer trains 4 .* 0 after epoch 2 of 4"):
        cli.model.on_fit_start()
    recipe = build(["--config", str(ROOT / "configs" / "interaction_ep0_cpu.yaml"), "--data.root", str(tmp_path)])
    recipe.model.trainer = recipe.trainer
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recipe.model.on_fit_start()  # the CPU recipe's 12.5 epochs under a 30-minute max_time: as designed


def test_a_time_schedule_needs_its_epochs(tmp_path: Path) -> None:
    args = [*CONFIGS, *_data(tmp_path / "none", tmp_path / "cache", tmp_path / "run")]
    cli = build([*args, "--model.init_args.schedule_interval", "time", "--trainer.max_time", "00:00:01:00"])
    cli.model.trainer = cli.trainer
    with pytest.raises(ValueError, match="set model.max_epochs"):
        cli.model.configure_optimizers()


# --- item 10: noise ---------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_short_fit_prints_no_tip_deprecation_or_monitor_warning(
    interaction_root: Path, cache_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:  # fmt: skip
    args = [*CONFIGS, *_data(interaction_root, cache_dir, tmp_path / "run"), "--data.val_split", "val"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["fit", *args, "--trainer.max_steps", "1", "--trainer.limit_val_batches", "0"]) == 0
    captured = capsys.readouterr()
    text = captured.out + captured.err + caplog.text + "\n".join(str(w.message) for w in caught)
    for noise in ("litlogger", "LeafSpec", "could not find the monitored key"):
        assert noise not in text, noise
    metrics = tmp_path / "run" / "lightning_logs" / "version_0" / "metrics.csv"
    with metrics.open() as handle:
        assert any(row.get("train_loss") for row in csv.DictReader(handle))
