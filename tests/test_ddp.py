"""Multi-device training and validation through Lightning's DDP, on two CPU processes (gloo).

``fit`` runs on the real Argoverse 1 sample with ``ddp_fork`` over two CPU processes (gloo); the
checkpoint it writes is then validated in one process and in two, and the metrics must agree.

Validation under DDP needs a sampler that does **not pad**: Lightning's default
``DistributedSampler`` repeats scenes until every rank has as many, so with an odd number of
validation scenes one scene would be scored twice and every summed metric would be off. The
validation folder here holds an odd number of scenes on purpose; the datamodule's evaluation
loaders use :class:`UnrepeatedDistributedSampler` (each scene on exactly one rank) and the test
also checks that the padding sampler really gives different metrics (so the comparison can fail).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from lightning import Trainer
from torch.utils.data import DistributedSampler

from datamodules.datamodule import GAMDTPDataModule
from datamodules.samplers import UnrepeatedDistributedSampler
from gamdtp.model import GAMDTPModule

H, F = 20, 30
TINY = {
    "hidden_dim": 16,
    "num_heads": 2,
    "num_rep": 1,
    "history_window": 4,
    "prediction_window": 4,
    "dropout": 0.0,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8},
}
METRICS = ("val_minADE", "val_minFDE", "val_MR", "val_brier_minFDE")


class _DataModule(GAMDTPDataModule):
    """The package's datamodule (whose evaluation loaders never repeat a scene under DDP), or with
    Lightning's padding sampler instead (``sampler="padding"``), to show the comparison can fail."""

    def __init__(self, *args, sampler: str = "unrepeated", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.sampler = sampler

    def val_dataloader(self):  # noqa: ANN201
        loader = super().val_dataloader()
        trainer = self.trainer
        if self.sampler == "unrepeated" or trainer is None or trainer.world_size == 1:
            assert (
                trainer is None or trainer.world_size == 1 or isinstance(loader.sampler, UnrepeatedDistributedSampler)
            )
            return loader
        sampler = DistributedSampler(
            loader.dataset, num_replicas=trainer.world_size, rank=trainer.global_rank, shuffle=False
        )
        return type(loader)(loader.dataset, batch_size=loader.batch_size, sampler=sampler)


def _root(sample_data: Path, tmp_path: Path, num_val: int) -> Path:
    """An Argoverse 1 root with the sample's train split, ``num_val`` validation scenes and the map."""
    source = sample_data / "argoverse1"
    root = tmp_path / "argoverse1"
    (root / "val" / "data").mkdir(parents=True)
    (root / "train").symlink_to(source / "train")
    (root / "map_derived").symlink_to(source / "map_derived")
    files = sorted((source / "val" / "data").glob("*.csv"))
    assert len(files) >= num_val, "the sample needs more validation scenes"
    for path in files[:num_val]:
        (root / "val" / "data" / path.name).symlink_to(path)
    return root


def _data(root: Path, cache: Path, sampler: str = "unrepeated") -> _DataModule:
    return _DataModule(
        str(root),
        dataset="argoverse1",
        cache_dir=str(cache),
        num_historical_steps=H,
        num_future_steps=F,
        train_batch_size=2,
        val_batch_size=2,
        preprocess_workers=0,  # in-process: a forked DDP child cannot use a forkserver its parent started
        flip_p=0.0,
        lane_occlusion_ratio=0.0,
        sampler=sampler,
    )


def _trainer(tmp_path: Path, devices: int, **kwargs) -> Trainer:
    return Trainer(
        accelerator="cpu",
        devices=devices,
        strategy="ddp_fork" if devices > 1 else "auto",
        num_nodes=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        **kwargs,
    )


@pytest.mark.slow
def test_ddp_fit_and_validate_equal_one_process(sample_data: Path, tmp_path: Path) -> None:
    files = sorted((sample_data / "argoverse1" / "val" / "data").glob("*.csv"))
    num_val = len(files) - 1 if len(files) % 2 == 0 else len(files)  # odd: the padding sampler repeats one
    root, cache = _root(sample_data, tmp_path, num_val), tmp_path / "cache"
    torch.manual_seed(0)
    model = GAMDTPModule(dataset="argoverse1", num_historical_steps=H, num_future_steps=F, max_epochs=1, **TINY)
    fit = _trainer(tmp_path / "fit", 2, max_epochs=1, limit_train_batches=2, limit_val_batches=0)
    initial = {name: value.clone() for name, value in model.state_dict().items()}
    fit.fit(model, datamodule=_data(root, cache))
    weights = model.state_dict()  # rank 0's trained weights, brought back by the launcher
    assert any(not torch.equal(weights[name], initial[name]) for name in initial), "fit did not train"
    assert all(torch.isfinite(value).all() for value in weights.values())
    assert math.isfinite(float(fit.callback_metrics["train_loss"]))

    def validate(devices: int, sampler: str = "unrepeated") -> dict[str, float]:
        module = GAMDTPModule(dataset="argoverse1", num_historical_steps=H, num_future_steps=F, max_epochs=1, **TINY)
        module.load_state_dict(weights)
        results = _trainer(tmp_path / f"val{devices}{sampler}", devices).validate(
            module, datamodule=_data(root, cache, sampler), verbose=False
        )
        return {name: float(results[0][name]) for name in METRICS}

    single = validate(1)
    assert all(math.isfinite(value) for value in single.values()), single
    two = validate(2)
    for name in METRICS:
        assert two[name] == pytest.approx(single[name], rel=1e-6, abs=1e-7), (name, two, single)
    padded = validate(2, "padding")
    assert any(padded[name] != pytest.approx(single[name], rel=1e-6) for name in METRICS), "padding changed nothing"


def test_unrepeated_sampler_splits_without_padding() -> None:
    dataset = list(range(7))
    parts = [list(UnrepeatedDistributedSampler(dataset, num_replicas=3, rank=r, shuffle=False)) for r in range(3)]
    assert sorted(i for part in parts for i in part) == dataset
    assert [len(part) for part in parts] == [3, 2, 2]
    assert [len(UnrepeatedDistributedSampler(dataset, num_replicas=3, rank=r)) for r in range(3)] == [3, 2, 2]
