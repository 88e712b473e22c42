"""Nothing a user receives from someone else is unpickled: caches, checkpoints and configs.

Each crafted file holds an object whose ``__reduce__`` would create a marker folder when unpickled.
First the test shows that plain ``pickle`` *does* run it (so the marker can detect execution), then
that the gamdtp loading path refuses the file with a clear message naming it and that the marker
was not created.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch
from synthetic_av2 import write_av2_scenario

from datamodules import cache
from datamodules.cache import CacheFileError, load_scenario
from datamodules.dataset import ScenarioDataset
from gamdtp.cli import main

ROOT = Path(__file__).resolve().parents[1]


class RunsCode:
    """Unpickling this creates the folder ``marker`` (stands for any code an attacker would run)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.mkdir, (self.marker,))


def _crafted(marker: Path, **fields: object) -> dict[str, object]:
    return {**fields, "payload": RunsCode(marker)}


def test_the_marker_detects_unpickling(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(RunsCode(marker)))
    assert marker.is_dir()


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_crafted_cache_file_is_refused_by_name(writer: str, tmp_path: Path) -> None:
    marker, path = tmp_path / "ran", tmp_path / "scene.pt"
    payload = _crafted(marker, format=cache.FILE_FORMAT, version=cache.CACHE_VERSION, data={})
    with path.open("wb") as handle:
        torch.save(payload, handle) if writer == "torch.save" else pickle.dump(payload, handle)
    with pytest.raises(CacheFileError) as error:
        load_scenario(path)
    assert not marker.exists(), "loading the cache file ran code"
    assert error.value.path == str(path) and str(path) in str(error.value)
    assert "refused" in str(error.value) or "corrupt" in str(error.value)


def test_crafted_file_in_a_real_cache_is_refused_by_the_dataset(tmp_path: Path) -> None:
    root, cache_dir = tmp_path / "av2", tmp_path / "cache"
    for i in range(2):
        write_av2_scenario(root / "train", scenario_id=f"s{i}", seed=i, num_other_agents=1, num_lanes_across=1)
    options = {"num_historical_steps": 6, "num_future_steps": 6}
    dataset = ScenarioDataset(root, "av2", "train", cache_dir=cache_dir, quiet=True, **options)
    victim = Path(dataset.processed_dir) / cache.file_name(dataset.keys[1])
    marker = tmp_path / "ran"
    torch.save(_crafted(marker, format=cache.FILE_FORMAT, version=cache.CACHE_VERSION, data={}), victim)

    reopened = ScenarioDataset(root, "av2", "train", cache_dir=cache_dir, build=False, **options)
    assert reopened[0]["agent"].num_nodes > 0  # the untouched file still loads
    with pytest.raises(CacheFileError, match="refused to load") as error:
        reopened[1]
    assert str(victim) in str(error.value)
    assert not marker.exists()


def _crafted_checkpoint(path: Path, marker: Path) -> None:
    torch.save(
        {"state_dict": {}, "epoch": 0, "global_step": 0, "pytorch-lightning_version": "2.6.0",
         "hyper_parameters": {"hidden_dim": 16, "trap": RunsCode(marker)}},
        path,
    )  # fmt: skip


@pytest.mark.parametrize("command", ["fit", "validate", "test", "predict"])
def test_crafted_checkpoint_is_refused_by_the_cli(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker, ckpt = tmp_path / "ran", tmp_path / "model.ckpt"
    _crafted_checkpoint(ckpt, marker)
    configs = ["--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
    for extra in ([], ["--weights_only", "false"]):  # the user's `--weights_only false` must not open it either
        status = main([command, *configs, "--data.root", str(tmp_path), "--ckpt_path", str(ckpt), *extra])
        err = capsys.readouterr().err
        assert status == 2 and not marker.exists()
        assert "Traceback" not in err
        lines = [line for line in err.splitlines() if line.startswith(f"gamdtp {command}: error:")]
        assert len(lines) == 1 and f"checkpoint {ckpt} was refused by the safe loader" in lines[0], err


@pytest.fixture(scope="module")
def trained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[str], Path]:
    """Arguments of a tiny run on two generated scenes, and the checkpoint of one training step."""
    tmp = tmp_path_factory.mktemp("ckpt")
    for split in ("train", "val"):
        write_av2_scenario(tmp / "av2" / split, scenario_id=f"{split}0", seed=1, num_other_agents=1, num_lanes_across=1)
    args = [
        "--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
        "--data.root", str(tmp / "av2"), "--data.cache_dir", str(tmp / "cache"), "--data.test_split", "val",
        "--data.num_historical_steps", "6", "--data.num_future_steps", "6", "--data.preprocess_workers", "0",
        "--model.init_args.history_window", "6", "--model.init_args.prediction_window", "6",
        "--trainer.default_root_dir", str(tmp / "run"),
    ]  # fmt: skip
    assert main(["fit", *args, "--trainer.max_steps", "1", "--trainer.limit_val_batches", "0"]) == 0
    return args, next((tmp / "run").glob("lightning_logs/version_*/checkpoints/last.ckpt"))


@pytest.mark.slow
def test_every_checkpoint_load_is_weights_only(
    trained_checkpoint: tuple[list[str], Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    args, ckpt = trained_checkpoint
    calls: list[object] = []
    original = torch.load

    def spy(*a: object, **kw: object) -> object:
        calls.append(kw.get("weights_only"))
        return original(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    assert (
        main(
            ["validate", *args, "--ckpt_path", str(ckpt), "--weights_only", "false", "--trainer.limit_val_batches", "1"]
        )
        == 0
    )
    assert calls and all(value is True for value in calls), calls


def test_legit_checkpoint_loads_with_weights_only(trained_checkpoint: tuple[list[str], Path]) -> None:
    """What our checkpoints hold passes ``weights_only=True``, so forcing it costs nothing."""
    _, ckpt = trained_checkpoint
    content = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert content["global_step"] == 1 and content["state_dict"]


@pytest.mark.parametrize(
    "yaml_text",
    [
        "trainer:\n  max_epochs: !!python/object/apply:os.mkdir [{marker}]\n",
        "model: !!python/object/new:pathlib.Path [{marker}]\n",
        "!!python/name:os.system\n",
    ],
)
def test_config_with_python_tags_is_refused(yaml_text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "ran"
    config = tmp_path / "evil.yaml"
    config.write_text(yaml_text.format(marker=str(marker)))
    assert main(["fit", "--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert not marker.exists() and "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("gamdtp fit: error:")]
    assert len(lines) == 1 and f"config file {config}" in lines[0] and "safe loader" in lines[0], err


def test_python_tag_on_the_command_line_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "ran"
    value = f'!!python/object/apply:os.mkdir ["{marker}"]'
    assert main(["fit", "--config", str(ROOT / "configs" / "av2.yaml"), "--trainer.max_epochs", value]) == 2
    assert not marker.exists()
    assert "Traceback" not in capsys.readouterr().err
