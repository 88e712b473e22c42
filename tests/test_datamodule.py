"""GAMDTPDataModule: prepare_data, setup, loaders and transforms, on generated and real raw data."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
from jsonargparse import ArgumentParser
from synthetic_av2 import write_av2_scenario
from synthetic_interaction import SyntheticTrack, write_lanelet2_osm, write_recording

from datamodules.cache_build import CacheNotReadyError
from datamodules.datamodule import GAMDTPDataModule


@pytest.fixture(scope="module")
def av2_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 train, 2 val and 1 test Argoverse 2 scenarios in the raw format."""
    root = tmp_path_factory.mktemp("av2")
    for split, seeds in (("train", (0, 1, 2)), ("val", (3, 4)), ("test", (5,))):
        for seed in seeds:
            write_av2_scenario(root / split, split=split, seed=seed, num_other_agents=2)
    return root


def _check_batch(batch: object, num_graphs: int, historical: int, future: int) -> None:
    assert batch.num_graphs == num_graphs  # type: ignore[attr-defined]
    agent = batch["agent"]  # type: ignore[index]
    n = agent.num_nodes
    assert agent.target.shape == (n, historical, future, 2) and agent.predict_mask.shape == (n, historical)
    assert agent.batch.max().item() == num_graphs - 1
    for edge_type in batch.edge_types:  # type: ignore[attr-defined]
        source, _, target = edge_type
        index = batch[edge_type].edge_index  # type: ignore[index]
        if index.numel():
            assert index[0].max() < batch[source].num_nodes and index[1].max() < batch[target].num_nodes  # type: ignore[index]
            # every edge stays inside one scenario
            assert torch.equal(batch[source].batch[index[0]], batch[target].batch[index[1]])  # type: ignore[index]


def test_prepare_data_setup_and_every_loader(av2_root: Path, tmp_path: Path) -> None:
    module = GAMDTPDataModule(
        str(av2_root), "av2", cache_dir=str(tmp_path), train_batch_size=2, val_batch_size=2, test_batch_size=1,
        preprocess_workers=0, num_visible_steps=2,
    )  # fmt: skip
    module.prepare_data()
    assert sorted(path.name for path in tmp_path.iterdir() if path.is_dir()) == ["av2_test", "av2_train", "av2_val"]
    module.setup("fit")
    train = list(module.train_dataloader())
    assert [batch.num_graphs for batch in train] == [2, 1]
    _check_batch(train[0], 2, 50, 60)
    val = list(module.val_dataloader())
    assert [batch.num_graphs for batch in val] == [2]
    _check_batch(val[0], 2, 50, 60)
    module.setup("test")
    (test,) = list(module.test_dataloader())
    _check_batch(test, 1, 50, 60)
    assert not test["agent"].target_mask[:, -1].any()  # the test split has no future
    module.setup("predict")
    (predict,) = list(module.predict_dataloader())
    assert predict.scenario_id == test.scenario_id


def test_train_graphs_are_augmented_and_eval_graphs_are_not(av2_root: Path, tmp_path: Path) -> None:
    module = GAMDTPDataModule(
        str(av2_root), "av2", cache_dir=str(tmp_path), test_split=None, flip_p=1.0, lane_occlusion_ratio=0.5,
        preprocess_workers=0,
    )  # fmt: skip
    module.prepare_data()
    module.setup("fit")
    train, val = module.datasets["train"], module.datasets["val"]
    cached = train.get(0)
    flipped = train[0]
    assert torch.allclose(flipped["agent"].position[..., 0], -cached["agent"].position[..., 0])
    assert (~flipped["lane"].visible_mask).sum() == int(0.5 * cached["lane"].num_nodes)
    assert torch.equal(val[0]["agent"].position, val.get(0)["agent"].position)
    assert val[0]["lane"].visible_mask.all() and "target" in val[0]["agent"]
    assert "target" not in cached["agent"]  # targets are never cached


def test_preprocess_false_only_checks_and_names_the_command(av2_root: Path, tmp_path: Path) -> None:
    module = GAMDTPDataModule(str(av2_root), "av2", cache_dir=str(tmp_path), preprocess=False, test_split=None)
    with pytest.raises(CacheNotReadyError, match="gamdtp preprocess --dataset av2"):
        module.prepare_data()
    GAMDTPDataModule(
        str(av2_root), "av2", cache_dir=str(tmp_path), test_split=None, preprocess_workers=0
    ).prepare_data()
    module.prepare_data()
    module.setup("fit")
    assert len(module.datasets["train"]) == 3 and len(module.datasets["val"]) == 2


def test_missing_split_is_left_to_setup(av2_root: Path, tmp_path: Path) -> None:
    module = GAMDTPDataModule(str(av2_root), "av2", cache_dir=str(tmp_path), test_split="nope", preprocess_workers=0)
    module.prepare_data()  # train and val are converted, the missing test folder is left out
    assert not (tmp_path / "av2_nope").exists()
    with pytest.raises(FileNotFoundError, match="av2 split 'nope'"):
        module.setup("test")


def test_lightning_trainer_runs_on_the_module(av2_root: Path, tmp_path: Path) -> None:
    from lightning.pytorch import Trainer

    from gamdtp.baselines import ConstantVelocity

    module = GAMDTPDataModule(str(av2_root), "av2", cache_dir=str(tmp_path), val_batch_size=2, preprocess_workers=0)
    trainer = Trainer(fast_dev_run=True, logger=False, enable_progress_bar=False, enable_model_summary=False)
    (metrics,) = trainer.validate(ConstantVelocity(), datamodule=module)
    assert metrics and all(torch.isfinite(torch.tensor(value)) for value in metrics.values())


def test_fit_without_a_validation_split_trains_and_skips_validation(av2_root: Path, tmp_path: Path) -> None:
    """``data.val_split: null`` (the advice for data without a val folder): fit runs its steps, nothing
    is validated."""
    from lightning.pytorch import Trainer

    from gamdtp.model import GAMDTPModule
    from tests.test_ensemble import NET

    module = GAMDTPDataModule(
        str(av2_root), "av2", cache_dir=str(tmp_path), val_split=None, test_split=None, train_batch_size=2,
        preprocess_workers=0,
    )  # fmt: skip
    model = GAMDTPModule(dataset="av2", **NET, mamba_kwargs={"d_state": 4, "head_dim": 8})
    trainer = Trainer(max_steps=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
                      enable_checkpointing=False, default_root_dir=tmp_path)  # fmt: skip
    trainer.fit(model, datamodule=module)
    assert trainer.global_step == 1 and not any(key.startswith("val_") for key in trainer.callback_metrics)
    with pytest.raises(ValueError, match=r"no val split is configured \(set data.val_split\)"):
        trainer.validate(model, datamodule=module)


def test_a_wrong_root_says_what_to_fix(tmp_path: Path) -> None:
    module = GAMDTPDataModule(str(tmp_path / "nowhere"), "av2", cache_dir=str(tmp_path / "cache"))
    with pytest.raises(FileNotFoundError, match=r"data.root .*nowhere does not exist.*set data.root to the av2 folder"):
        module.prepare_data()


def test_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="data.dataset must be one of"):
        GAMDTPDataModule("x", "waymo")
    with pytest.raises(ValueError, match="split_options keys"):
        GAMDTPDataModule("x", "av2", split_options={"training": {}})
    with pytest.raises(ValueError, match="train_batch_size must be >= 1"):
        GAMDTPDataModule("x", "av2", train_batch_size=0)


def test_signature_parses_as_a_config() -> None:
    parser = ArgumentParser()
    parser.add_class_arguments(GAMDTPDataModule, "data")
    config = parser.parse_object(
        {
            "data": {
                "root": "data/interaction",
                "dataset": "interaction",
                "num_historical_steps": 10,
                "num_future_steps": 30,
                "source_options": {"window_stride": 5},
                "split_options": {"train": {"windows": "train"}, "val": {"windows": "val"}},
            }
        }
    )
    module = parser.instantiate(config).data
    assert isinstance(module, GAMDTPDataModule)
    assert module.source("train").options()["windows"] == "train"
    assert module.source("val").options()["window_stride"] == 5


def test_interaction_recording_time_split_through_split_options(tmp_path: Path) -> None:
    """The hook for INTERACTION recordings: one folder, train and val windows apart in time."""
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    cars = [SyntheticTrack(str(i), "car", 1 + 20 * i, 200, (1.0 + i, 1.7), (0.5, 0.0)) for i in range(3)]
    write_recording(root / "recorded" / "LOC", cars, [])
    module = GAMDTPDataModule(
        str(root), "interaction", train_split="recorded", val_split="recorded", test_split=None,
        num_historical_steps=10, num_future_steps=30, preprocess_workers=0, train_batch_size=3,
        source_options={"window_stride": 20}, split_options={"train": {"windows": "train"}, "val": {"windows": "val"}},
        num_visible_steps=3,
    )  # fmt: skip
    module.prepare_data()
    module.setup("fit")
    train, val = module.datasets["train"], module.datasets["val"]
    train_frames = {int(key.rpartition("-f")[2]) for key in train.keys}
    val_frames = {int(key.rpartition("-f")[2]) for key in val.keys}
    assert train_frames and val_frames and max(train_frames) + 40 <= min(val_frames)
    assert Path(train.processed_dir) != Path(val.processed_dir)
    _check_batch(next(iter(module.train_dataloader())), min(3, len(train)), 10, 30)


@pytest.mark.parametrize(
    "split_options",
    [
        {"train": {"window_stride": 2}, "val": {"windows": "val"}},  # a one-key override replaced train's dict
        {"train": {"windows": "train"}},
        {"train": {"windows": "all"}, "val": {"windows": "val"}},
    ],
)
def test_a_time_split_with_one_part_missing_is_refused(split_options: dict) -> None:
    with pytest.raises(ValueError, match="training windows overlap validation windows"):
        GAMDTPDataModule(
            "root", "interaction", train_split="recorded", val_split="recorded", split_options=split_options
        )
    GAMDTPDataModule("root", "interaction", train_split="recorded", val_split="other", split_options=split_options)
    for parts in (("train", "train"), ("train", "val")):  # evaluating on the training windows is deliberate
        options = {"train": {"windows": parts[0]}, "val": {"windows": parts[1]}}
        GAMDTPDataModule("root", "interaction", train_split="recorded", val_split="recorded", split_options=options)


# --- real samples --------------------------------------------------------------------------------

SAMPLE_MODULES = {
    "av2": dict(test_split="test", num_historical_steps=50, num_future_steps=60),
    "argoverse1": dict(test_split="test_obs", num_historical_steps=20, num_future_steps=30),
    "interaction": dict(val_split=None, test_split="test_multi-agent", num_historical_steps=10, num_future_steps=30),
}


def _raw_count(folder: Path, dataset: str) -> int:
    if dataset == "av2":
        return sum(1 for path in folder.iterdir() if path.is_dir())
    if dataset == "argoverse1":
        return len(list((folder / "data").glob("*.csv")))
    return sum(pd.read_csv(path)["case_id"].nunique() for path in folder.glob("*.csv"))


@pytest.mark.slow
@pytest.mark.sample_data
@pytest.mark.parametrize("dataset", sorted(SAMPLE_MODULES))
def test_real_samples_give_batches(sample_data: Path, tmp_path: Path, dataset: str) -> None:
    options = SAMPLE_MODULES[dataset]
    module = GAMDTPDataModule(
        str(sample_data / dataset), dataset, cache_dir=str(tmp_path), train_batch_size=4, test_batch_size=4,
        preprocess_workers=2, **options,
    )  # fmt: skip
    module.prepare_data()
    h, f = options["num_historical_steps"], options["num_future_steps"]
    for stage, role in (("fit", "train"), ("test", "test")):
        module.setup(stage)
        split = module.splits[role]
        expected = _raw_count(sample_data / dataset / str(split), dataset)
        assert len(module.datasets[role]) == expected
        loader = module.train_dataloader() if role == "train" else module.test_dataloader()
        batches = list(loader)
        assert sum(batch.num_graphs for batch in batches) == expected
        _check_batch(batches[0], min(4, expected), h, f)
