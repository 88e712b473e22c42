"""The writers as Lightning callbacks: trainer.predict, per-batch and per-epoch parts, and 2-process DDP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch import LightningModule, Trainer
from test_submission_writers import make_predictions
from torch.utils.data import DataLoader, DistributedSampler

from gamdtp.prediction import Predictions
from gamdtp.submission import (
    Argoverse1SubmissionWriter,
    Argoverse2SubmissionWriter,
    InteractionSubmissionWriter,
    concatenate,
    read_argoverse1_h5,
    read_argoverse2_parquet,
    read_interaction_submission,
)

NUM_SCENARIOS = 5


def _all_predictions(dataset: str) -> Predictions:
    ids = [str(100 + i) for i in range(NUM_SCENARIOS)]
    if dataset == "interaction":
        return make_predictions(dataset, [f"DR_X_{i}" for i in ids], case_ids=[int(i) for i in ids], with_yaw=True)
    return make_predictions(dataset, ids, num_steps=60 if dataset == "av2" else 30)


class ReplayModel(LightningModule):
    """predict_step returns the known predictions of the scenarios in the batch (indices into them)."""

    def __init__(self, dataset: str, padded_sampler: bool = False) -> None:
        super().__init__()
        self.dataset = dataset
        self.padded_sampler = padded_sampler
        self.anchor = torch.nn.Parameter(torch.zeros(1))

    def predict_step(self, batch: torch.Tensor, batch_idx: int) -> Predictions:
        everything = _all_predictions(self.dataset)
        return concatenate([everything.scenario(int(i)) for i in batch])

    def predict_dataloader(self) -> DataLoader:
        indices = list(range(NUM_SCENARIOS))
        if self.padded_sampler:  # like the test loop's sampler: pads 5 scenarios to 6 by repeating one
            sampler = DistributedSampler(indices, shuffle=False)
            return DataLoader(indices, batch_size=2, sampler=sampler)
        return DataLoader(indices, batch_size=2)


def _read_ids(dataset: str, path: Path) -> list[str]:
    if dataset == "argoverse1":
        return [str(k) for k in read_argoverse1_h5(path)]
    if dataset == "av2":
        return sorted(read_argoverse2_parquet(path).predictions)
    table = read_interaction_submission(path)["DR_X_sub.csv"]
    return [str(int(c)) for c in table.drop_duplicates("case_id").case_id]


WRITERS = {
    "argoverse1": Argoverse1SubmissionWriter,
    "av2": Argoverse2SubmissionWriter,
    "interaction": InteractionSubmissionWriter,
}
NAMES = {"argoverse1": "sub.h5", "av2": "sub.parquet", "interaction": "sub.zip"}


def _trainer(writer, **kwargs) -> Trainer:
    options = {"accelerator": "cpu", "devices": 1, **kwargs}
    quiet = {"logger": False, "enable_progress_bar": False, "enable_checkpointing": False}
    return Trainer(**options, **quiet, enable_model_summary=False, callbacks=[writer])


@pytest.mark.slow
@pytest.mark.parametrize("interval", ["batch", "epoch"])
@pytest.mark.parametrize("dataset", ["argoverse1", "av2", "interaction"])
def test_writer_callback_in_trainer_predict(tmp_path: Path, dataset: str, interval: str) -> None:
    pytest.importorskip("h5py" if dataset == "argoverse1" else "av2" if dataset == "av2" else "pandas")
    writer = WRITERS[dataset](tmp_path / NAMES[dataset], write_interval=interval)
    (writer.parts_dir).mkdir()
    (writer.parts_dir / "rank001-000000.npz").write_bytes(b"stale part of an interrupted run")
    trainer = _trainer(writer)
    trainer.predict(ReplayModel(dataset), return_predictions=interval == "epoch")
    assert writer.result is not None and writer.result.num_scenarios == NUM_SCENARIOS
    assert sorted(_read_ids(dataset, writer.output_path)) == [str(100 + i) for i in range(NUM_SCENARIOS)]
    assert not writer.parts_dir.exists()
    if dataset == "argoverse1":
        everything = _all_predictions(dataset)
        back = read_argoverse1_h5(writer.output_path)
        order = torch.argsort(everything.probabilities[0], descending=True, stable=True)
        np.testing.assert_array_equal(back[100][0], everything.trajectories[0, order].numpy().astype(np.float32))


def test_writer_rejects_a_predict_step_without_predictions(tmp_path: Path) -> None:
    class Wrong(ReplayModel):
        def predict_step(self, batch: torch.Tensor, batch_idx: int) -> dict:
            return {"traj": batch}

    trainer = _trainer(InteractionSubmissionWriter(tmp_path / "sub.zip"))
    with pytest.raises(TypeError, match="Predictions"):
        trainer.predict(Wrong("interaction"), return_predictions=False)


@pytest.mark.slow
def test_ddp_two_processes_merge_without_duplicates(tmp_path: Path) -> None:
    """Two gloo processes with a padding sampler: rank 0 merges both ranks' parts, each scenario once."""
    writer = InteractionSubmissionWriter(tmp_path / "sub.zip")
    trainer = _trainer(writer, devices=2, strategy="ddp_fork", use_distributed_sampler=False)
    trainer.predict(ReplayModel("interaction", padded_sampler=True), return_predictions=False)
    table = read_interaction_submission(tmp_path / "sub.zip")["DR_X_sub.csv"]
    assert sorted(table.drop_duplicates("case_id").case_id.astype(int)) == [100 + i for i in range(NUM_SCENARIOS)]
    assert not table.duplicated(["case_id", "track_id", "frame_id"]).any()
    assert len(table) == NUM_SCENARIOS * 2 * 30
    assert not writer.parts_dir.exists()
