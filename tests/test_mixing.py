"""Mixing weights of the training parts (``data.part_weights``, ``data.epoch_samples``): the counts each
part gives per epoch on parts of very different sizes, repetition of a part smaller than its share,
reproducibility from the seed, the exact mid-epoch resume (loader state, and a real fit with dropout
and augmentation), equal batch counts on every DDP rank, the logged counts, the errors, and the
unweighted loader left as it was."""

from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm
from torch.utils.data import ConcatDataset, Dataset

from datamodules.datamodule import GAMDTPDataModule
from datamodules.loader import ResumableDataLoader
from datamodules.samplers import DistributedMixtureSampler, Mixture, MixtureDataLoader, mixture_counts
from gamdtp.model import GAMDTPModule
from gamdtp.random_state import RandomStateCheckpoint

SIZES = (1000, 7, 50)
NAMES = ("big", "tiny", "mid")


class _Part(Dataset):
    """Samples ``(part, index, draw)``: ``draw`` is a number from the global generator, so it shows the
    per-sample augmentation seed."""

    def __init__(self, part: int, size: int) -> None:
        self.part, self.size = part, size

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> torch.Tensor:
        return torch.tensor([float(self.part), float(index), float(torch.rand(()))])


def _parts() -> ConcatDataset:
    return ConcatDataset([_Part(i, size) for i, size in enumerate(SIZES)])


def _part_of(indices: torch.Tensor) -> torch.Tensor:
    bounds = torch.tensor(SIZES).cumsum(0)
    return torch.bucketize(indices, bounds, right=True)


def test_counts_follow_the_weights_on_parts_of_very_different_sizes() -> None:
    assert mixture_counts([1, 1, 2], 1057) == [264, 264, 529]  # 264.25, 264.25, 528.5: largest remainder
    assert mixture_counts([1, 1], 5) == [3, 2]  # a tie goes to the earlier part
    mixture = Mixture.build(NAMES, SIZES, {"big": 1, "tiny": 1, "mid": 2}, None)
    assert mixture.epoch_samples == sum(SIZES) and mixture.counts == (264, 264, 529)
    order = mixture.draw(torch.Generator().manual_seed(0))
    assert order.shape == (sum(SIZES),)
    parts = _part_of(order)
    assert [int((parts == i).sum()) for i in range(3)] == [264, 264, 529]
    big = order[parts == 0]
    assert big.unique().numel() == 264  # smaller share than the part: no sample twice
    tiny = Counter((order[parts == 1] - SIZES[0]).tolist())  # 264 from 7 samples: each 37 or 38 times
    assert sorted(tiny) == list(range(7)) and set(tiny.values()) == {37, 38}
    mid = Counter((order[parts == 2] - SIZES[0] - SIZES[1]).tolist())  # 529 from 50: each 10 or 11 times
    assert len(mid) == 50 and set(mid.values()) == {10, 11}
    balanced = Mixture.build(NAMES, SIZES, "balanced", 90)
    assert balanced.counts == (30, 30, 30) and balanced.summary() == {"big": 30, "tiny": 30, "mid": 30}
    assert Mixture.build(NAMES, SIZES, None, 1057).counts == SIZES  # epoch_samples alone: shares by size
    assert Mixture.build(NAMES, SIZES, {"big": 0, "tiny": 1, "mid": 0}, 10).counts == (0, 10, 0)
    assert "90 samples in 8 batches on each of 3 ranks" in balanced.describe(8, ranks=3)
    text = balanced.describe(23)
    assert "90 samples in 23 batches" in text and "tiny 30 of 7 (weight 1, each sample 4-5 times)" in text
    assert "big 30 of 1000 (weight 1, without replacement)" in text


def test_the_draw_is_reproducible_from_the_seed() -> None:
    mixture = Mixture.build(NAMES, SIZES, "balanced", None)
    first, again = (mixture.draw(torch.Generator().manual_seed(5)) for _ in range(2))
    assert torch.equal(first, again)
    assert not torch.equal(first, mixture.draw(torch.Generator().manual_seed(6)))
    assert mixture.counts == (353, 352, 352)  # 1057 / 3 each, the remainder to the first part
    in_order = mixture.draw(None)  # shuffle off: part after part, each cycled to its count
    assert in_order[:353].tolist() == list(range(353))
    assert in_order[353:705].tolist() == [SIZES[0] + i % 7 for i in range(352)]


def _batches(loader: MixtureDataLoader, count: int | None = None) -> list[torch.Tensor]:
    out = []
    for batch in loader:
        out.append(batch)
        if count is not None and len(out) == count:
            break
    return out


def test_loader_resumes_an_epoch_exactly() -> None:
    """Stopped after 3 batches of its second epoch, a fresh loader given the state continues with the
    batches (same samples, same per-sample draws) the uninterrupted loader gives."""
    mixture = Mixture.build(NAMES, SIZES, {"big": 1, "tiny": 2, "mid": 1}, 40)
    torch.manual_seed(1)
    full = MixtureDataLoader(_parts(), mixture, batch_size=6, shuffle=True)
    assert len(full) == 7
    epochs = [torch.cat(_batches(full)) for _ in range(3)]
    assert [[int((epoch[:, 0] == i).sum()) for i in range(3)] for epoch in epochs] == [[10, 20, 10]] * 3
    assert not torch.equal(epochs[0], epochs[1])

    torch.manual_seed(1)
    stopped = MixtureDataLoader(_parts(), mixture, batch_size=6, shuffle=True)
    _batches(stopped)
    _batches(stopped, 3)
    state = stopped.state_dict()
    assert state["consumed"] == 3
    torch.manual_seed(99)  # another global seed: the state alone decides
    resumed = MixtureDataLoader(_parts(), mixture, batch_size=6, shuffle=True)
    resumed.load_state_dict(state)
    assert torch.equal(torch.cat(_batches(resumed)), epochs[1][18:])
    assert torch.equal(torch.cat(_batches(resumed)), epochs[2])


def test_every_ddp_rank_gets_the_same_number_of_batches() -> None:
    """41 samples on 3 ranks: 14 each (one wrapped), every sample of the epoch on some rank, the same epoch
    on every rank (a function of seed + epoch), another one after ``set_epoch``."""
    mixture = Mixture.build(NAMES, SIZES, "balanced", 41)
    dataset = _parts()
    samplers = [DistributedMixtureSampler(dataset, mixture, 3, rank, seed=7) for rank in range(3)]
    shares = [list(sampler) for sampler in samplers]
    assert [len(share) for share in shares] == [14, 14, 14] == [len(sampler) for sampler in samplers]
    epoch = mixture.draw(torch.Generator().manual_seed(7))
    dealt = [shares[i % 3][i // 3] for i in range(42)]
    assert dealt[:41] == epoch.tolist() and dealt[41] == epoch[0]
    loaders = [torch.utils.data.DataLoader(dataset, batch_size=4, sampler=sampler) for sampler in samplers]
    assert [len(loader) for loader in loaders] == [4, 4, 4] == [len(list(loader)) for loader in loaders]
    for sampler in samplers:
        sampler.set_epoch(1)
    assert list(samplers[0]) != shares[0] and len(list(samplers[2])) == 14
    # Lightning keeps the sampler under DDP (it injects its own only where the sampler is no DistributedSampler)
    trainer = Trainer(accelerator="cpu", devices=2, strategy="ddp", logger=False, enable_progress_bar=False)
    assert not trainer._data_connector._requires_distributed_sampler(loaders[0])


def _cases(n: int) -> dict[int, list[SyntheticTrack]]:
    return {
        case: [
            SyntheticTrack("1", "car", 1, 40, (1.0 + case, 1.7), (4.0 + 0.2 * case, 0.0)),
            SyntheticTrack("2", "car", 1, 40, (2.0, 5.2 - 0.1 * case), (3.0, 0.1)),
        ]
        for case in range(1, n + 1)
    }


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """A ``LOC`` map and 30 cases of it."""
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    write_case_csv(root / "cases" / "LOC_train.csv", _cases(30))
    return root


TRAIN_PARTS = {
    "train": [
        {"name": "big", "split": "cases", "options": {"case_range": [1, 27]}},
        {"name": "small", "split": "cases", "options": {"case_range": [28, 30]}},
    ]
}


def _data(root: Path, parts: dict | None = TRAIN_PARTS, **kwargs: object) -> GAMDTPDataModule:
    return GAMDTPDataModule(
        str(root), "interaction", train_split=None if parts else "cases", val_split=None, test_split=None,
        num_historical_steps=10, num_future_steps=30, preprocess_workers=0, train_batch_size=2, num_visible_steps=3,
        parts=parts, cache_dir=str(root.parent / "cache"), **kwargs,
    )  # fmt: skip


def test_datamodule_draws_the_weighted_parts_and_logs_the_counts(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    module = _data(root, part_weights={"big": 1, "small": 2}, epoch_samples=12)
    module.prepare_data()
    module.setup("fit")
    said: list[str] = []  # what rank 0 prints (Lightning's rank-zero logger may not propagate to caplog)
    monkeypatch.setattr("datamodules.datamodule.rank_zero_info", said.append)
    loader = module.train_dataloader()
    assert isinstance(loader, MixtureDataLoader) and len(loader) == 6
    assert "training mixture, 12 samples in 6 batches per epoch: big 4 of 27" in "\n".join(said)
    assert "small 8 of 3 (weight 2, each sample 2-3 times)" in "\n".join(said)
    cases = Counter(int(case) for batch in loader for case in batch.case_id)
    assert sum(n for case, n in cases.items() if case <= 27) == 4 and len([c for c in cases if c <= 27]) == 4
    assert sorted(n for case, n in cases.items() if case > 27) == [2, 3, 3]

    ranks = []  # under DDP (a stand-in trainer per rank): each rank's share, the same number of batches
    for rank in (0, 1):
        ddp = _data(root, part_weights={"big": 1, "small": 2}, epoch_samples=11)
        ddp.trainer = SimpleNamespace(world_size=2, global_rank=rank, logger=None)
        ddp.setup("fit")
        loader = ddp.train_dataloader()
        assert isinstance(loader.sampler, DistributedMixtureSampler) and len(loader) == 3
        ranks.append([int(case) for batch in loader for case in batch.case_id])
    assert len(ranks[0]) == len(ranks[1]) == 6
    assert sum(case > 27 for case in ranks[0] + ranks[1]) in (7, 8)  # 7 of 11, one may repeat in the padding

    unweighted = _data(root)  # no weights: the resumable loader over the concatenated parts, as before
    unweighted.setup("fit")
    loader = unweighted.train_dataloader()
    assert type(loader) is ResumableDataLoader and unweighted.train_mixture() is None
    assert len(loader.dataset) == 30 and len(loader) == 15
    single = _data(root, parts=None, epoch_samples=5)  # one split, a set epoch length
    single.setup("fit")
    assert single.train_mixture().summary() == {"train": 5} and len(single.train_dataloader()) == 3


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        ({"big": 1}, r"each training part .*\['big', 'small'\]: missing \['small'\]"),
        ({"big": 1, "small": 1, "gl": 1}, r"unknown \['gl'\]"),
        ({"big": -1, "small": 1}, r"finite and >= 0 .*bad: \['big'\]"),
        ({"big": 0, "small": 0}, "at least one > 0"),
        ("equal", "mapping or 'balanced', got 'equal'"),
    ],
)
def test_bad_weights_are_refused_naming_the_setting(root: Path, weights: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _data(root, part_weights=weights)  # when the data module is built, before any data is read


def test_weights_need_training_parts_and_a_positive_epoch(root: Path) -> None:
    with pytest.raises(ValueError, match="data.part_weights weighs the parts of data.parts.train"):
        _data(root, parts=None, part_weights="balanced")
    with pytest.raises(ValueError, match="data.epoch_samples must be a positive number of samples, got 0"):
        _data(root, part_weights="balanced", epoch_samples=0)


TINY = {"hidden_dim": 8, "num_heads": 1, "num_rep": 1, "num_modes": 2, "history_window": 4, "prediction_window": 4}


def _fit(root: Path, folder: Path, ckpt_path: str | None = None) -> GAMDTPModule:
    torch.manual_seed(3)
    model = GAMDTPModule(
        dataset="interaction", num_historical_steps=10, num_future_steps=30, dropout=0.2, max_epochs=2,
        warmup_epochs=1, mamba_kwargs={"d_state": 4, "head_dim": 8}, **TINY,
    )  # fmt: skip
    data = _data(root, part_weights="balanced", epoch_samples=6, flip_p=0.5, agent_occlusion_ratio=0.3)
    trainer = Trainer(
        accelerator="cpu", max_epochs=2, logger=CSVLogger(folder, name="csv"), enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=folder, log_every_n_steps=1, limit_val_batches=0,
        callbacks=[
            ModelCheckpoint(dirpath=folder / "ckpt", every_n_train_steps=4, save_top_k=-1, filename="{step}"),
            RandomStateCheckpoint(),
        ],
    )  # fmt: skip
    trainer.fit(model, datamodule=data, ckpt_path=ckpt_path, weights_only=True)
    return model


@pytest.mark.slow
def test_fit_resumed_mid_epoch_ends_with_the_uninterrupted_weights(root: Path, tmp_path: Path) -> None:
    """Weighted parts, dropout, flips and occlusion: resumed from the step-4 checkpoint (epoch 1, batch 1
    of 3), training ends with the weights of the run that was never stopped; the counts are logged."""
    full = _fit(root, tmp_path / "full")
    resumed = _fit(root, tmp_path / "resumed", str(tmp_path / "full" / "ckpt" / "step=4.ckpt"))
    expected = full.state_dict()
    for name, value in resumed.state_dict().items():
        torch.testing.assert_close(value, expected[name], rtol=0, atol=1e-6, msg=name)
    with next((tmp_path / "full" / "csv").glob("version_*/metrics.csv")).open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(row["train_samples_big"], row["train_samples_small"]) for row in rows if row["train_samples_big"]] == [
        ("3.0", "3.0")
    ]
