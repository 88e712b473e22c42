"""Checkpoints outlive refactors (``gamdtp.checkpoint_format``).

The checkpoint of format 1 committed in ``tests/data/checkpoint_format1/`` (written before checkpoints recorded
their format) loads through every reader and reproduces the predictions it gave when it was written, to 1e-6 plus
four float32 rounding steps of the largest coordinate (another CPU's kernels may sum in another order);
an older format is migrated (a parameter and an option renamed, through a registered migration), a newer or
unknown one is one line naming both formats.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from checkpoint_fixture import CHECKPOINT, EXPECTED, predictions, scene_batch
from lightning import Trainer
from torch import Tensor
from torch_geometric.data import Batch
from torch_geometric.loader import DataLoader

from gamdtp import __version__, checkpoint_format
from gamdtp.checkpoint_format import (
    CHECKPOINT_FORMAT,
    FIRST_FORMAT,
    FORMAT_KEY,
    MIGRATIONS,
    VERSION_KEY,
    CheckpointFormatError,
    migrate_checkpoint,
)
from gamdtp.checkpoint_io import CheckpointContents, check_state_dict
from gamdtp.cli import main
from gamdtp.ensemble import EnsembleError, load_ensemble, read_checkpoint
from gamdtp.model import GAMDTPModule

ROOT = Path(__file__).resolve().parents[1]
ATOL = 1e-6
ULPS = 4
"""The trajectories are computed in float32: coordinates up to ~30 m are resolved to 2-4e-6 (one rounding step), so
agreement beyond a few steps cannot hold on every CPU (1.9e-6 apart on an AMD EPYC, 0 on the machine that wrote it)."""
WORLD = ("world_trajectories", "world_probabilities")


@pytest.fixture(scope="module")
def batch() -> Batch:
    return scene_batch()


@pytest.fixture(scope="module")
def expected() -> dict[str, Tensor]:
    return torch.load(EXPECTED, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def stored() -> dict[str, Any]:
    """The committed checkpoint as it is stored."""
    return torch.load(CHECKPOINT, map_location="cpu", weights_only=True)


@functools.cache
def _trajectory_atol() -> float:
    """``ATOL`` plus ``ULPS`` float32 rounding steps of the largest committed local coordinate [m]."""
    local = torch.load(EXPECTED, map_location="cpu", weights_only=True)["trajectories"]  # (callers pass subsets)
    return ATOL + ULPS * torch.finfo(torch.float32).eps * float(local.abs().max())


def _assert_reproduces(found: dict[str, Tensor], expected: dict[str, Tensor]) -> None:
    for name in found:
        atol = _trajectory_atol() if "trajectories" in name else ATOL  # world ones: float32 local + origin
        torch.testing.assert_close(found[name], expected[name], rtol=0, atol=atol, msg=lambda text: f"{name}: {text}")


def _edited(tmp_path: Path, edit: Callable[[dict[str, Any]], None], name: str = "edited.ckpt") -> Path:
    """A copy of the committed checkpoint, ``edit``-ed."""
    checkpoint = torch.load(CHECKPOINT, map_location="cpu", weights_only=True)
    edit(checkpoint)
    path = tmp_path / name
    torch.save(checkpoint, path)
    return path


def _trainer(tmp_path: Path) -> Trainer:
    return Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )


def _world(found: list[Any]) -> dict[str, Tensor]:
    (only,) = found
    return {"world_trajectories": only.trajectories, "world_probabilities": only.probabilities}


def _assert_holds_the_weights(module: torch.nn.Module, stored: dict[str, Any]) -> None:
    """``module`` holds the committed checkpoint's weights, under today's names (so it predicts what they do)."""
    state = module.state_dict()
    assert state.keys() == stored["state_dict"].keys()
    assert all(torch.equal(state[name], value) for name, value in stored["state_dict"].items())


def test_the_format1_checkpoint_reproduces_its_predictions(
    batch: Batch, expected: dict[str, Tensor], stored: dict[str, Any]
) -> None:
    """``load_from_checkpoint`` (``gamdtp export``, ``gamdtp plot``, user code) of the committed checkpoint."""
    assert FORMAT_KEY not in stored  # written before checkpoints recorded their format
    module = GAMDTPModule.load_from_checkpoint(CHECKPOINT, map_location="cpu", weights_only=True)
    _assert_reproduces(predictions(module, batch), expected)


def test_the_format1_checkpoint_passes_the_cli_and_ensemble_readers(batch: Batch, expected: dict[str, Tensor]) -> None:
    """What ``--ckpt_path`` reads before the model is built, and ``--ensemble``'s reader."""
    contents = CheckpointContents.read(CHECKPOINT)
    assert contents.class_path == "gamdtp.model.GAMDTPModule"
    template = GAMDTPModule(**contents.hparams)
    check_state_dict(contents, template)  # the tensors fit the model built from its options
    (member,) = load_ensemble(template, [CHECKPOINT]).members
    _assert_reproduces(predictions(member, batch), expected)


def test_checkpoints_written_now_record_their_format(
    batch: Batch, expected: dict[str, Tensor], stored: dict[str, Any], tmp_path: Path
) -> None:
    """The trainer's restore (``--ckpt_path``) of the committed checkpoint, and the format of what it saves."""
    module = GAMDTPModule(**CheckpointContents.read(CHECKPOINT).hparams)
    trainer = _trainer(tmp_path)
    loader = DataLoader([batch.get_example(0)], batch_size=1)
    found = trainer.predict(module, loader, ckpt_path=CHECKPOINT, weights_only=True)
    _assert_reproduces(_world(found), {name: expected[name] for name in WORLD})
    trainer.save_checkpoint(tmp_path / "saved.ckpt")
    saved = torch.load(tmp_path / "saved.ckpt", map_location="cpu", weights_only=True)
    assert (saved[FORMAT_KEY], saved[VERSION_KEY]) == (CHECKPOINT_FORMAT, __version__)
    reloaded = GAMDTPModule.load_from_checkpoint(tmp_path / "saved.ckpt", map_location="cpu", weights_only=True)
    _assert_holds_the_weights(reloaded, stored)


def test_the_migrations_cover_every_older_format() -> None:
    assert sorted(MIGRATIONS) == list(range(FIRST_FORMAT, CHECKPOINT_FORMAT))


# --- a synthetic format 2: format 1 called the refinement stage "second_stage" and lane_radius "map_radius" ---
OLD_PREFIX, NEW_PREFIX = "net.second_stage.", "net.refinement."
OLD_OPTION, NEW_OPTION = "map_radius", "lane_radius"


def _as_old_format(checkpoint: dict[str, Any]) -> None:
    """The committed checkpoint as the synthetic format 1 would have stored it."""
    checkpoint["state_dict"] = {
        name.replace(NEW_PREFIX, OLD_PREFIX, 1) if name.startswith(NEW_PREFIX) else name: value
        for name, value in checkpoint["state_dict"].items()
    }
    checkpoint["hyper_parameters"][OLD_OPTION] = checkpoint["hyper_parameters"].pop(NEW_OPTION)


def _rename_to_format2(checkpoint: dict[str, Any]) -> None:
    """The migration 1 -> 2 of the synthetic format 2."""
    state = checkpoint["state_dict"]
    for name in [name for name in state if name.startswith(OLD_PREFIX)]:
        state[NEW_PREFIX + name.removeprefix(OLD_PREFIX)] = state.pop(name)
    checkpoint["hyper_parameters"][NEW_OPTION] = checkpoint["hyper_parameters"].pop(OLD_OPTION)


@pytest.fixture
def format2(monkeypatch: pytest.MonkeyPatch) -> None:
    """This gamdtp reads and writes format 2, with the migration from format 1."""
    monkeypatch.setattr(checkpoint_format, "CHECKPOINT_FORMAT", 2)
    monkeypatch.setitem(MIGRATIONS, 1, _rename_to_format2)


def test_an_older_format_is_migrated_by_every_reader(
    batch: Batch, expected: dict[str, Tensor], stored: dict[str, Any], tmp_path: Path, format2: None
) -> None:
    old = _edited(tmp_path, _as_old_format, "old.ckpt")
    module = GAMDTPModule.load_from_checkpoint(old, map_location="cpu", weights_only=True)  # options migrated too
    _assert_holds_the_weights(module, stored)
    assert module.hparams[NEW_OPTION] == stored["hyper_parameters"][NEW_OPTION] and OLD_OPTION not in module.hparams

    contents = CheckpointContents.read(old)
    assert NEW_OPTION in contents.hparams and OLD_OPTION not in contents.hparams
    assert not any(name.startswith(OLD_PREFIX) for name in contents.shapes)
    template = GAMDTPModule(**contents.hparams)
    check_state_dict(contents, template)
    member = read_checkpoint(str(old), "ensemble checkpoint", EnsembleError)
    assert member[FORMAT_KEY] == 2 and NEW_OPTION in member["hyper_parameters"]

    trainer = _trainer(tmp_path)  # the trainer's restore: on_load_checkpoint migrates the state_dict
    found = trainer.predict(
        template, DataLoader([batch.get_example(0)], batch_size=1), ckpt_path=old, weights_only=True
    )
    _assert_reproduces(_world(found), {name: expected[name] for name in WORLD})
    trainer.save_checkpoint(tmp_path / "saved.ckpt")
    assert torch.load(tmp_path / "saved.ckpt", map_location="cpu", weights_only=True)[FORMAT_KEY] == 2


def test_without_its_migration_the_older_format_does_not_load(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """(What the migration test proves: the renamed checkpoint needs it.)"""
    monkeypatch.setattr(checkpoint_format, "CHECKPOINT_FORMAT", 2)
    monkeypatch.setitem(MIGRATIONS, 1, lambda checkpoint: None)
    with pytest.raises((TypeError, ValueError), match=OLD_OPTION):  # (ValueError: through the CLI's instantiator)
        GAMDTPModule.load_from_checkpoint(_edited(tmp_path, _as_old_format), map_location="cpu", weights_only=True)


def _refusal(call: Callable[[], object]) -> str:
    with pytest.raises(CheckpointFormatError) as caught:
        call()
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_newer_format_is_refused_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def newer(checkpoint: dict[str, Any]) -> None:
        checkpoint[FORMAT_KEY], checkpoint[VERSION_KEY] = 7, "9.1.0"

    path = _edited(tmp_path, newer, "newer.ckpt")
    line = (
        f"checkpoint {path} has format 7 (written by gamdtp 9.1.0), this gamdtp (version {__version__}) reads "
        f"formats up to {CHECKPOINT_FORMAT}; upgrade gamdtp to load it"
    )
    assert _refusal(lambda: CheckpointContents.read(path)) == line
    assert _refusal(lambda: GAMDTPModule.load_from_checkpoint(path, weights_only=True)) == line
    assert _refusal(lambda: read_checkpoint(str(path), "ensemble checkpoint", EnsembleError)) == line
    template = GAMDTPModule(**CheckpointContents.read(CHECKPOINT).hparams)
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    assert "has format 7" in _refusal(lambda: template.on_load_checkpoint(checkpoint))  # the trainer's restore

    configs = [f"--config={ROOT / 'configs' / name}" for name in ("av2.yaml", "cpu_tiny.yaml")]
    capsys.readouterr()
    status = main(["validate", *configs, f"--data.root={tmp_path}", f"--ckpt_path={path}"])
    err = capsys.readouterr().err.strip()
    assert status == 2 and err.startswith(f"gamdtp validate: error: {line}") and "\n" not in err


@pytest.mark.parametrize("value", ["2", 0, -1, 1.0, True, None])
def test_an_unknown_format_is_refused_with_one_line(value: object) -> None:
    message = _refusal(lambda: migrate_checkpoint({FORMAT_KEY: value, "state_dict": {}}, "x.ckpt"))
    assert message.startswith(f"checkpoint x.ckpt has {FORMAT_KEY} {value!r}, not a gamdtp checkpoint format")
    assert f"version {__version__}" in message and f"formats {FIRST_FORMAT} to {CHECKPOINT_FORMAT}" in message
    assert "checkpoint x.ckpt is not a Lightning checkpoint (a list)" == _refusal(
        lambda: migrate_checkpoint([], "x.ckpt")
    )
