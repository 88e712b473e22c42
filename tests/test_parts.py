"""Several sources per role (``data.parts``): one cache each, training on their union, validation
per part and together, and no validation case or window ever in training, on generated raw files
and (with ``GAMDTP_SAMPLE_DATA``) on the shipped two-site config over the real samples."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest
import torch
from lightning.pytorch import Trainer
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm, write_recording

from datamodules.datamodule import GAMDTPDataModule
from gamdtp.model import GAMDTPModule

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _cases(n: int) -> dict[int, list[SyntheticTrack]]:
    return {
        case: [
            SyntheticTrack("1", "car", 1, 40, (1.0 + case, 1.7), (4.0 + 0.3 * case, 0.0)),
            SyntheticTrack("2", "car", 1, 40, (2.0, 5.2 - 0.1 * case), (3.0, 0.1)),
            SyntheticTrack("3", "pedestrian/bicycle", 1, 40, (12.0, 8.0), (0.0, 0.5)),
        ]
        for case in range(1, n + 1)
    }


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """``LOC`` map, a 200-frame recording of it and a case file of 6 cases at ``LOC``."""
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    cars = [SyntheticTrack(str(i), "car", 1 + 20 * i, 200, (1.0 + i, 1.7), (0.5, 0.0)) for i in range(3)]
    write_recording(root / "recorded" / "LOC", cars, [])
    write_case_csv(root / "cases" / "LOC_train.csv", _cases(6))
    return root


def _parts(first_val_case: int = 5) -> dict:
    return {
        "train": [
            {"name": "rec", "split": "recorded", "options": {"windows": "train"}},
            {
                "name": "cases",
                "split": "cases",
                "options": {"files": ["LOC_train"], "case_range": [1, first_val_case - 1]},
            },
        ],
        "val": [
            {"name": "rec", "split": "recorded", "options": {"windows": "val"}},
            {"name": "cases", "split": "cases", "options": {"files": ["LOC_train"], "case_range": [first_val_case, 6]}},
        ],
    }


def _module(root: Path, parts: dict, **kwargs: object) -> GAMDTPDataModule:
    return GAMDTPDataModule(
        str(root), "interaction", train_split=None, val_split=None, test_split=None, num_historical_steps=10,
        num_future_steps=30, preprocess_workers=0, train_batch_size=2, val_batch_size=2, num_visible_steps=3,
        source_options={"window_stride": 20}, parts=parts, cache_dir=str(root.parent / "cache"), **kwargs,
    )  # fmt: skip


def _frames(keys: list[str]) -> list[range]:
    return [range(int(key.rpartition("-f")[2]), int(key.rpartition("-f")[2]) + 40) for key in keys]


def _assert_disjoint(module: GAMDTPDataModule) -> None:
    """No validation key among the training keys; recording windows share no frame; case ids apart."""
    train = [dataset.keys for dataset in module.part_datasets["train"]]
    val = [dataset.keys for dataset in module.part_datasets["val"]]
    assert all(train) and all(val)
    train_keys = {key for keys in train for key in keys}
    assert not train_keys & {key for keys in val for key in keys}
    train_windows = [w for keys in train for w in _frames([k for k in keys if "-f" in k.rpartition("-")[2]])]
    for window in (w for keys in val for w in _frames([k for k in keys if "-f" in k.rpartition("-")[2]])):
        assert all(not set(window) & set(other) for other in train_windows), window


def test_each_part_has_its_cache_and_training_reads_their_union(root: Path) -> None:
    module = _module(root, _parts())
    module.prepare_data()
    module.setup("fit")
    sizes = [len(dataset) for dataset in module.part_datasets["train"]]
    assert sizes[1] == 4 and sizes[0] > 0
    assert len(module.datasets["train"]) == sum(sizes)
    folders = {Path(d.processed_dir) for role in ("train", "val") for d in module.part_datasets[role]}
    assert len(folders) == 4
    assert module.part_names("val") == ["rec", "cases"]
    loaders = module.val_dataloader()
    assert isinstance(loaders, list) and [len(loader.dataset) for loader in loaders] == [
        len(d) for d in module.part_datasets["val"]
    ]
    assert sum(batch.num_graphs for batch in module.train_dataloader()) == sum(sizes)
    _assert_disjoint(module)


def test_overlapping_selections_are_refused(root: Path) -> None:
    parts = _parts()
    parts["val"][1]["options"]["case_range"] = [4, 6]  # case 4 is a training case
    with pytest.raises(ValueError, match="validation case would be in training"):
        _module(root, parts)
    parts = _parts()
    parts["val"][0]["options"] = {}  # all windows of the recording, training ones included
    with pytest.raises(ValueError, match="overlap validation windows"):
        _module(root, parts)
    with pytest.raises(ValueError, match="name"):
        _module(root, {"train": [{"name": "a b", "split": "cases"}]})
    with pytest.raises(ValueError, match="repeat"):
        _module(root, {"val": [{"name": "a", "split": "cases"}, {"name": "a", "split": "recorded"}]})


def test_validation_logs_each_part_and_both_together(root: Path, tmp_path: Path) -> None:
    """``val_<part>_*`` equals a validation of that part alone; ``val_*`` is their mean weighted by
    scenes (the joint metrics average over scenes)."""
    torch.manual_seed(0)
    model = GAMDTPModule(
        dataset="interaction", num_historical_steps=10, num_future_steps=30, hidden_dim=16, num_heads=2, num_rep=1,
        mamba_kwargs={"d_state": 4, "head_dim": 8}, lane_radius=30.0, agent_radius=30.0,
    )  # fmt: skip
    trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, default_root_dir=str(tmp_path))
    module = _module(root, _parts())
    together = trainer.validate(model, datamodule=module, verbose=False)[0]
    single = {}
    for part in _parts()["val"]:
        alone = GAMDTPDataModule(
            str(root), "interaction", train_split=None, val_split=part["split"], test_split=None,
            num_historical_steps=10, num_future_steps=30, preprocess_workers=0, val_batch_size=2, num_visible_steps=3,
            source_options={"window_stride": 20, **part["options"]}, cache_dir=str(root.parent / "cache"),
        )  # fmt: skip
        single[part["name"]] = trainer.validate(model, datamodule=alone, verbose=False)[0]
    counts = [len(dataset) for dataset in module.part_datasets["val"]]
    for metric in ("minJointADE", "minJointFDE"):
        for name in ("rec", "cases"):
            assert together[f"val_{name}_{metric}"] == pytest.approx(single[name][f"val_{metric}"], rel=1e-5)
        weighted = sum(n * single[name][f"val_{metric}"] for n, name in zip(counts, ("rec", "cases"))) / sum(counts)
        assert together[f"val_{metric}"] == pytest.approx(weighted, rel=1e-5)


def test_scored_loss_agents_ignore_pedestrians(root: Path) -> None:
    """``loss_agents: scored`` supervises the cars only: moving a pedestrian's future changes the
    loss under ``all`` and not under ``scored``."""
    module = _module(root, _parts())
    module.setup("fit")
    batch = next(iter(module.val_dataloader()[1]))
    agent = batch["agent"]
    pedestrian = ~agent.scored_mask
    assert pedestrian.any() and agent.scored_mask.any()
    losses = {}
    for rule in ("all", "scored"):
        torch.manual_seed(0)
        model = GAMDTPModule(
            dataset="interaction", num_historical_steps=10, num_future_steps=30, hidden_dim=16, num_heads=2,
            num_rep=1, mamba_kwargs={"d_state": 4, "head_dim": 8}, loss_agents=rule, dropout=0.0,
        ).eval()  # fmt: skip
        values = []
        for shift in (0.0, 5.0):
            moved = batch.clone()
            moved["agent"].target = agent.target + shift * pedestrian.view(-1, 1, 1, 1)
            model.log = model.log_dict = lambda *args, **kwargs: None  # type: ignore[method-assign]
            values.append(float(model.training_step(moved, 0).detach()))
        losses[rule] = values
    assert losses["all"][0] != pytest.approx(losses["all"][1])
    assert losses["scored"][0] == pytest.approx(losses["scored"][1], abs=1e-6)
    with pytest.raises(ValueError, match="loss_agents"):
        GAMDTPModule(dataset="interaction", loss_agents="cars")


def test_fully_visible_rule_scores_cars_seen_at_every_step(root: Path) -> None:
    from gamdtp.evaluation import evaluated_agents

    module = _module(root, _parts())
    module.setup("validate")
    batch = next(iter(module.val_dataloader()[0]))  # recording windows: cars enter after frame 1
    agent = batch["agent"]
    current = evaluated_agents(batch, "interaction", "current")
    full = evaluated_agents(batch, "interaction", "fully_visible")
    assert torch.equal(full, current & agent.visible_mask.all(dim=1))
    assert bool((current & ~full).any()) or bool(full.all())
    with pytest.raises(ValueError, match="eval_agents"):
        evaluated_agents(batch, "interaction", "sometimes")


@pytest.mark.sample_data
def test_two_site_config_never_validates_on_training_data(sample_data: Path, tmp_path: Path) -> None:
    """The shipped two-site recipe on the real samples: the GL cases it trains on and validates on are
    the csv's case ids split at the config's ranges, and no EP0 validation window shares a frame with a
    training window."""
    from gamdtp.lightning_cli import build

    root = sample_data / "interaction"
    cli = build([
        "--config", str(CONFIGS / "interaction_two_sites_cpu.yaml"), "--data.root", str(root),
        "--data.cache_dir", str(tmp_path / "cache"), "--trainer.default_root_dir", str(tmp_path / "run"),
    ])  # fmt: skip
    module = cli.datamodule
    case_part = module.parts("train")[1]
    gl_csv = root / case_part.split / f"{case_part.options['files'][0]}.csv"  # the file the config names
    if not gl_csv.is_file():
        pytest.skip(f"the two-site config's case file {gl_csv} is not in this data folder")
    keys = {role: [module.part_source(part).keys() for part in module.parts(role)] for role in ("train", "val")}
    ep0_train, gl_train = keys["train"]
    ep0_val, gl_val = keys["val"]
    case_ids = sorted(set(pd.read_csv(gl_csv, usecols=["case_id"])["case_id"].astype(int)))
    (low, high), (val_low, val_high) = (
        part.options["case_range"] for part in (module.parts("train")[1], module.parts("val")[1])
    )
    assert [int(k.rpartition("-")[2]) for k in gl_train] == [c for c in case_ids if low <= c <= high]
    assert [int(k.rpartition("-")[2]) for k in gl_val] == [c for c in case_ids if val_low <= c <= val_high]
    assert not set(gl_train) & set(gl_val) and not set(ep0_train) & set(ep0_val)
    last_train_frame = max(int(k.rpartition("-f")[2]) for k in ep0_train) + 39
    assert last_train_frame < min(int(k.rpartition("-f")[2]) for k in ep0_val)
    assert math.isclose(len(ep0_val), len(set(ep0_val)))
