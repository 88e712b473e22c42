"""Full or read-only disks: a cache, checkpoint or submission folder that cannot be written gives one line
naming the folder, leaves no partial file, and loses nothing written before.

A full disk (``ENOSPC``) and a read-only one (``EROFS``) are simulated (``full_disk``: the tests run as
root, whom ``chmod`` does not stop); a regular file where the folder should be is the real unwritable
path.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
import torch
from fake_source import FakeSource, reads
from full_disk import full_disk, read_only_disk
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from test_submission_writers import make_predictions

from datamodules import cache
from datamodules.atomic import UnwritableFolderError, is_temporary
from datamodules.cache import split_cache_dir
from datamodules.cache_build import build_cache
from datamodules.dataset import ScenarioDataset
from gamdtp.checkpoint_io import AtomicCheckpointIO
from gamdtp.cli import _user_error
from gamdtp.cli import main as gamdtp_main
from gamdtp.submission import save_part, write_interaction_zip


def _one_line(error: BaseException) -> str:
    text = str(error)
    assert "\n" not in text, text
    return text


def _leftovers(folder: Path) -> list[str]:
    return sorted(name for name in os.listdir(folder) if is_temporary(name))


# ----------------------------------------------------------------------------- the cache
def test_full_disk_while_caching_stops_cleanly_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sizes = build_cache(FakeSource(tmp_path, count=5), tmp_path / "measure", quiet=True)
    directory = split_cache_dir(tmp_path / "measure", FakeSource(tmp_path))
    header = (directory / cache.HEADER_NAME).stat().st_size
    keys = FakeSource(tmp_path, count=5).keys()
    files = [(directory / cache.file_name(key)).stat().st_size for key in keys]
    assert sizes.written == 5
    room = full_disk(monkeypatch, tmp_path / "cache", room=header + files[0] + files[1] + files[2] // 2)
    source = FakeSource(tmp_path, count=5)
    with pytest.raises(UnwritableFolderError) as info:
        ScenarioDataset(None, source, None, cache_dir=tmp_path / "cache", quiet=True)
    target = split_cache_dir(tmp_path / "cache", source)
    message = _one_line(info.value)
    assert str(target) in message and "No space left on device [ENOSPC]" in message and room == [0]
    assert info.value.errno is None or info.value.errno == errno.ENOSPC
    assert sorted(os.listdir(target)) == [cache.HEADER_NAME, "s000.pt", "s001.pt"]  # no partial s002, no manifest
    for key in ("s000", "s001"):
        cache.load_scenario(target / cache.file_name(key))
    monkeypatch.undo()  # space freed: the next run converts only the rest
    log = tmp_path / "log"
    log.mkdir()
    resumed = ScenarioDataset(None, FakeSource(tmp_path, count=5, log_dir=log), None, cache_dir=tmp_path / "cache")
    assert resumed.report is not None and resumed.report.reused == 2 and sorted(reads(log)) == ["s002", "s003", "s004"]


def test_full_disk_in_a_worker_is_the_same_one_line_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker's failed write reaches the caller as the same error, not as 'a bug, please report it'."""
    error = UnwritableFolderError(tmp_path, cache.WHAT, "No space left on device [ENOSPC]", errno.ENOSPC)

    def full(*args: object, **kwargs: object) -> int:
        raise error

    monkeypatch.setattr(cache, "save_scenario", full)
    with pytest.raises(UnwritableFolderError, match="No space left on device") as info:
        build_cache(FakeSource(tmp_path, count=3), tmp_path / "cache", quiet=True)
    assert info.value is error


def test_a_read_only_cache_is_refused_for_writing_and_read_when_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    complete = FakeSource(tmp_path, count=3)
    build_cache(complete, tmp_path / "cache", quiet=True)
    read_only_disk(monkeypatch, tmp_path / "cache")
    dataset = ScenarioDataset(None, complete, None, cache_dir=tmp_path / "cache")  # a finished cache reads
    assert len(dataset) == 3 and dataset[2].scenario_id == "s002"
    more = FakeSource(tmp_path, count=3, variant=1)  # must be rebuilt: cannot be
    with pytest.raises(UnwritableFolderError) as info:
        ScenarioDataset(None, more, None, cache_dir=tmp_path / "cache", quiet=True)
    message = _one_line(info.value)
    assert str(tmp_path / "cache") in message and "Read-only file system [EROFS]" in message
    assert (split_cache_dir(tmp_path / "cache", complete) / cache.MANIFEST_NAME).is_file()  # nothing deleted


def test_preprocess_into_a_file_instead_of_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The real unwritable path: ``--cache-dir`` names a regular file."""
    from synthetic_av2 import write_av2_scenario

    write_av2_scenario(tmp_path / "av2" / "train", seed=0, num_other_agents=1)
    blocker = tmp_path / "cache"
    blocker.write_text("not a folder")
    args = ["--dataset", "av2", "--root", str(tmp_path / "av2"), "--split", "train", "--cache-dir", str(blocker)]
    assert gamdtp_main(["preprocess", *args, "--num-workers", "0", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(blocker) in err[0] and "is in the way (a file, not a folder)" in err[0], err
    assert blocker.read_text() == "not a folder"


# ----------------------------------------------------------------------------- checkpoints
class _Tiny(LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)

    def training_step(self, batch: list[torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self.layer(batch[0]).pow(2).mean()

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def train_dataloader(self) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(16, 4)), batch_size=4)


def _trainer(folder: Path, max_steps: int) -> Trainer:
    return Trainer(
        max_steps=max_steps,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        plugins=[AtomicCheckpointIO()],
        callbacks=[ModelCheckpoint(dirpath=folder, every_n_train_steps=1, save_top_k=1, save_last=True)],
    )


def test_full_checkpoint_disk_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The checkpoint folder fills up (and is on another file system than /tmp, as on a cluster)."""
    folder = tmp_path / "checkpoints"
    _trainer(folder, 2).fit(_Tiny())
    before = {name: (folder / name).read_bytes() for name in os.listdir(folder)}
    assert "last.ckpt" in before and len(before) == 2
    full_disk(monkeypatch, folder, room=1000)
    with pytest.raises(UnwritableFolderError) as info:
        _trainer(folder, 4).fit(_Tiny(), ckpt_path=str(folder / "last.ckpt"))
    message = _one_line(info.value)
    assert message.startswith(f"cannot write the checkpoint into {folder}: No space left on device [ENOSPC]")
    monkeypatch.undo()
    assert {name: (folder / name).read_bytes() for name in os.listdir(folder)} == before  # nothing lost, no tmp
    assert torch.load(folder / "last.ckpt", weights_only=True)["global_step"] == 2
    status = _user_error(info.value, [])
    assert status is not None and status.status == 1 and str(folder) in str(status)


def test_checkpoint_folder_that_is_a_file(tmp_path: Path) -> None:
    blocker = tmp_path / "checkpoints"
    blocker.write_text("not a folder")
    with pytest.raises(UnwritableFolderError, match="is in the way") as info:
        _trainer(blocker, 1).fit(_Tiny())
    assert str(blocker) in _one_line(info.value) and blocker.read_text() == "not a folder"


def test_the_cli_writes_checkpoints_atomically(tmp_path: Path) -> None:
    from gamdtp.lightning_cli import build

    root = Path(__file__).resolve().parents[1]
    cli = build(["--config", str(root / "configs" / "interaction.yaml"), "--data.root", str(tmp_path)])
    assert isinstance(cli.trainer.strategy.checkpoint_io, AtomicCheckpointIO)


def test_other_full_disk_errors_are_one_line_naming_the_file(tmp_path: Path) -> None:
    error = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "runs" / "metrics.csv"))
    user_error = _user_error(error, [])
    assert user_error is not None and user_error.status == 1
    assert str(user_error) == f"cannot write {tmp_path / 'runs' / 'metrics.csv'}: No space left on device"


# ----------------------------------------------------------------------------- submissions
def test_full_disk_keeps_the_earlier_submission(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    predictions = make_predictions("interaction", ["L_1", "L_2"], agents_per_scenario=2, case_ids=[1, 2])
    folder = tmp_path / "submission"
    path = write_interaction_zip(predictions, folder / "sub.zip")
    earlier = path.read_bytes()
    full_disk(monkeypatch, folder, room=100)
    with pytest.raises(UnwritableFolderError) as info:
        write_interaction_zip(make_predictions("interaction", ["L_3"], case_ids=[3]), path)
    with pytest.raises(UnwritableFolderError) as part_info:
        save_part(folder / "sub.zip.parts" / "rank000-000000.npz", predictions)
    monkeypatch.undo()
    for error in (info.value, part_info.value):
        assert "No space left on device [ENOSPC]" in _one_line(error)
    assert str(folder) in str(info.value) and str(folder / "sub.zip.parts") in str(part_info.value)
    assert path.read_bytes() == earlier and _leftovers(folder) == [] and _leftovers(folder / "sub.zip.parts") == []


@pytest.mark.parametrize("dataset", ["argoverse1", "av2", "interaction"])
def test_every_submission_format_into_a_file_instead_of_a_folder(tmp_path: Path, dataset: str) -> None:
    from gamdtp.benchmarks import BENCHMARKS, load

    pytest.importorskip({"argoverse1": "h5py", "av2": "av2", "interaction": "zipfile"}[dataset])
    steps = {"argoverse1": 30, "av2": 60, "interaction": 30}[dataset]
    predictions = make_predictions(dataset, ["1", "2"], num_steps=steps, case_ids=[1, 2])
    if dataset == "interaction":
        predictions.scenario_ids = ["L_1", "L_2"]
    blocker = tmp_path / "submission"
    blocker.write_text("not a folder")
    with pytest.raises(UnwritableFolderError, match="is in the way") as info:
        load(BENCHMARKS[dataset].write)(predictions, blocker / "file")
    assert str(blocker) in _one_line(info.value) and blocker.read_text() == "not a folder"
