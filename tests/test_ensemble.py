"""Ensembles of checkpoints (:mod:`gamdtp.ensemble`): the reduction rule on hand-built joint and marginal
pools, an ensemble of one checkpoint equal to that checkpoint (metrics and the written file), the checks
of the checkpoints, and ``gamdtp predict --ensemble`` writing a file that validates."""

from __future__ import annotations

import copy
import zipfile
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Trainer
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm
from torch import Tensor
from torch_geometric.data import HeteroData

from datamodules.datamodule import GAMDTPDataModule
from gamdtp.cli import main
from gamdtp.ensemble import Ensemble, EnsembleError, load_ensemble, reduce_modes
from gamdtp.model import ForecastingModule, GAMDTPModule
from gamdtp.submission import InteractionSubmissionWriter

ROOT = Path(__file__).resolve().parents[1]


def _lines(ends: list[tuple[float, float]]) -> Tensor:
    """``[P, 2, 2]``: straight two-step trajectories from the origin to each end (halfway, then the end)."""
    end = torch.tensor(ends)
    return torch.stack([end / 2, end], dim=1)


def test_marginal_reduction_by_hand() -> None:
    """Two models of one agent, ends A (0,0) .6, (10,0) .4 and B (0,1) .5, (10,1) .5: the pool's weights are
    .3 .2 .25 .25; seeds (0,0) (the heaviest) and (10,1) (largest weight * D^2: .25 * 101); clusters
    {(0,0), (0,1)} and {(10,0), (10,1)}, their weighted means and summed probabilities."""
    trajectories = _lines([(0, 0), (10, 0), (0, 1), (10, 1)])[None]  # [1, 4, 2, 2]
    probabilities = torch.tensor([[0.3, 0.2, 0.25, 0.25]])
    reduced, reduced_probabilities = reduce_modes(
        trajectories, probabilities, 2, torch.zeros(1), torch.ones(1, dtype=bool)
    )
    ends = torch.tensor([[0.0, 0.25 / 0.55], [10.0, 0.25 / 0.45]])
    torch.testing.assert_close(reduced[0], torch.stack([ends / 2, ends], dim=1))
    torch.testing.assert_close(reduced_probabilities, torch.tensor([[0.55, 0.45]]))


# One scene of three agents (a, b counted; c not) with three pooled joint modes of weights .5 .3 .2, and a
# second scene with one agent. Joint squared distances in scene 0: d(p0, p1) = 100, d(p0, p2) = 101,
# d(p1, p2) = 1 (c's far ends do not count), so the modes are {p0} and {p1, p2}.
ENDS = {
    "a": [(0, 0), (0, 0), (1, 0)],
    "b": [(0, 0), (10, 0), (10, 0)],
    "c": [(100, 0), (0, 0), (100, 0)],
    "d": [(0, 0), (0, 4), (5, 0)],
}
SCENE = torch.tensor([0, 0, 0, 1])
COUNTED = torch.tensor([True, True, False, True])
POOL_PROBABILITIES = torch.tensor([[0.5, 0.3, 0.2]] * 3 + [[0.2, 0.3, 0.5]])


def _pool() -> Tensor:
    return torch.stack([_lines(ENDS[name]) for name in "abcd"])  # [4, 3, 2, 2]


def test_joint_reduction_by_hand_keeps_each_mode_one_scene_future() -> None:
    reduced, probabilities = reduce_modes(_pool(), POOL_PROBABILITIES, 2, SCENE, COUNTED)
    ends = reduced[:, :, -1]
    # scene 0: mode 0 = p0 (.5), mode 1 = the .3 / .2 mean of p1 and p2 for every agent, c included
    torch.testing.assert_close(ends[0], torch.tensor([[0.0, 0.0], [0.4, 0.0]]))
    torch.testing.assert_close(ends[1], torch.tensor([[0.0, 0.0], [10.0, 0.0]]))
    torch.testing.assert_close(ends[2], torch.tensor([[100.0, 0.0], [40.0, 0.0]]))
    torch.testing.assert_close(probabilities[:3], torch.tensor([[0.5, 0.5]] * 3))
    # scene 1 alone: seeds p2 (.5) and p1 (.3 * 41 > .2 * 25), p0 joins p1 (16 < 25): modes p2 .5, {p1, p0} .5
    torch.testing.assert_close(ends[3], torch.tensor([[5.0, 0.0], [0.0, 2.4]]))
    torch.testing.assert_close(probabilities[3], torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(reduced[:, :, 0], ends / 2)  # every step of the trajectory averaged alike
    # the same pool clustered per agent (marginal) gives other modes: a's two (0, 0) ends merge
    marginal, marginal_probabilities = reduce_modes(_pool(), POOL_PROBABILITIES, 2, torch.arange(4), COUNTED)
    torch.testing.assert_close(marginal[0, :, -1], torch.tensor([[0.0, 0.0], [1.0, 0.0]]))
    torch.testing.assert_close(marginal_probabilities[0], torch.tensor([0.8, 0.2]))


def test_a_pool_of_k_modes_is_returned_unchanged() -> None:
    trajectories, probabilities = _pool()[:, :2], POOL_PROBABILITIES[:, :2]
    reduced, reduced_probabilities = reduce_modes(trajectories, probabilities, 2, SCENE, COUNTED)
    assert reduced is trajectories and reduced_probabilities is probabilities


class _Fixed(ForecastingModule):
    """A predictor that returns given modes."""

    def __init__(self, dataset: str, trajectories: Tensor, probabilities: Tensor) -> None:
        super().__init__(dataset, num_historical_steps=2, num_future_steps=2)
        self.modes = trajectories, probabilities

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        return self.modes


def _batch() -> HeteroData:
    data = HeteroData()
    agent = data["agent"]
    agent.position = torch.zeros(4, 2, 2)
    agent.visible_mask = torch.ones(4, 2, dtype=torch.bool)
    agent.batch = SCENE
    agent.scored_mask = agent.focal_mask = COUNTED
    return data


@pytest.mark.parametrize("dataset", ["interaction", "argoverse1"])
def test_ensemble_pools_the_members_and_reduces_joint_or_marginal_modes(dataset: str) -> None:
    """Two members of K = 2 modes: their 4 modes pooled with half their probabilities and reduced per scene
    on INTERACTION, per agent on Argoverse (which differ on this pool)."""
    pool = _pool()
    first = _Fixed(dataset, pool[:, :2], torch.tensor([[0.6, 0.4]] * 4))
    second = _Fixed(dataset, pool[:, [2, 0]], torch.tensor([[0.7, 0.3]] * 3 + [[0.1, 0.9]]))
    trajectories, probabilities = Ensemble([first, second]).forecast(_batch())
    pooled = torch.cat([first.modes[0], second.modes[0]], 1), torch.cat([first.modes[1], second.modes[1]], 1) / 2
    joint = reduce_modes(*pooled, 2, SCENE, COUNTED)
    marginal = reduce_modes(*pooled, 2, torch.arange(4), COUNTED)
    assert not torch.allclose(joint[0], marginal[0])
    expected = joint if dataset == "interaction" else marginal
    torch.testing.assert_close(trajectories, expected[0])
    torch.testing.assert_close(probabilities, expected[1])
    assert trajectories.shape == (4, 2, 2, 2) and torch.allclose(probabilities.sum(-1), torch.ones(4))


def _cases(n: int, test_columns: bool = False) -> dict[int, list[SyntheticTrack]]:
    last = 10 if test_columns else 40
    return {
        case: [
            SyntheticTrack("1", "car", 1, last, (1.0 + case, 1.7), (4.0 + 0.2 * case, 0.0), track_to_predict=1),
            SyntheticTrack("2", "car", 1, last, (2.0, 5.2 - 0.1 * case), (3.0, 0.1), track_to_predict=1),
            SyntheticTrack("3", "car", 1, last, (30.0, 1.7), (-2.0, 0.0), interesting_agent=1, track_to_predict=1),
        ]
        for case in range(1, n + 1)
    }


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """A ``LOC`` map, 3 cases with futures (``train``) and 2 observed-only cases (``test_multi-agent``)."""
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    write_case_csv(root / "train" / "LOC_train.csv", _cases(3))
    write_case_csv(root / "test_multi-agent" / "LOC_obs.csv", _cases(2, test_columns=True), test_columns=True)
    return root


NET = {"hidden_dim": 8, "num_heads": 1, "num_rep": 1, "num_modes": 3, "history_window": 4, "prediction_window": 4}


def _model(seed: int, **changes: object) -> GAMDTPModule:
    torch.manual_seed(seed)
    options = {**NET, "mamba_kwargs": {"d_state": 4, "head_dim": 8}, **changes}
    return GAMDTPModule(dataset="interaction", num_historical_steps=10, num_future_steps=30, **options)


def _checkpoint(model: GAMDTPModule, path: Path) -> Path:
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, path)
    return path


def _zip_contents(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


@pytest.mark.slow
def test_an_ensemble_of_one_checkpoint_equals_the_checkpoint(root: Path, tmp_path: Path) -> None:
    """The trained model and the ensemble of its checkpoint alone (loaded into a model of other weights):
    the same validation metrics and the same leaderboard file; two members differ from either."""
    trained = _model(0)
    ckpt = _checkpoint(trained, tmp_path / "a.ckpt")
    ensemble = load_ensemble(_model(1), [ckpt])
    pair = load_ensemble(_model(1), [ckpt, _checkpoint(_model(2), tmp_path / "b.ckpt")])
    data = GAMDTPDataModule(
        str(root), "interaction", train_split=None, val_split="train", test_split=None,
        predict_split="test_multi-agent", num_historical_steps=10, num_future_steps=30, preprocess_workers=0,
        val_batch_size=2, test_batch_size=2, num_visible_steps=3, cache_dir=str(tmp_path / "cache"),
    )  # fmt: skip
    metrics, files = [], []
    for name, model in (("model", trained), ("ensemble", ensemble), ("pair", pair)):
        writer = InteractionSubmissionWriter(tmp_path / name / "sub.zip")
        trainer = Trainer(
            accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
            enable_checkpointing=False, default_root_dir=tmp_path / name, callbacks=[writer],
        )  # fmt: skip
        metrics.append(trainer.validate(model, datamodule=data, verbose=False)[0])
        trainer.predict(model, datamodule=data, return_predictions=False)
        files.append(_zip_contents(writer.result.path))
    assert metrics[0] == metrics[1] and files[0] == files[1]
    assert metrics[2] != metrics[0] and files[2] != files[0]


@pytest.mark.slow
def test_checkpoints_are_checked(tmp_path: Path) -> None:
    template = _model(0)
    with pytest.raises(EnsembleError, match=r"ensemble checkpoint .*missing.ckpt does not exist"):
        load_ensemble(template, [tmp_path / "missing.ckpt"])
    other = _checkpoint(_model(0, agent_order="reverse"), tmp_path / "reverse.ckpt")  # same shapes, other network
    with pytest.raises(
        EnsembleError, match=r"trained with agent_order='reverse', the config gives agent_order='forward'"
    ):
        load_ensemble(template, [other])
    wider = _checkpoint(_model(0, hidden_dim=16, num_heads=2), tmp_path / "wide.ckpt")
    with pytest.raises(EnsembleError, match="trained with hidden_dim=16, the config gives hidden_dim=8"):
        load_ensemble(template, [wider])
    torch.save({"state_dict": torch.load(wider, weights_only=True)["state_dict"]}, tmp_path / "bare.ckpt")
    with pytest.raises(EnsembleError, match=r"bare.ckpt does not fit the configured model \(Error"):
        load_ensemble(template, [tmp_path / "bare.ckpt"])  # no hyper-parameters: the strict load refuses it
    trained_otherwise = _checkpoint(_model(3, lr=0.5, submission_yaw="diff"), tmp_path / "lr.ckpt")
    assert len(load_ensemble(template, [trained_otherwise]).members) == 1  # training-only / inference options
    torch.save({"state_dict": {}, "hyper_parameters": {}, "bad": copy.copy}, tmp_path / "unsafe.ckpt")
    with pytest.raises(EnsembleError, match="refused by the safe loader"):
        load_ensemble(template, [tmp_path / "unsafe.ckpt"])


@pytest.mark.slow
def test_predict_with_an_ensemble_writes_a_valid_file(root: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    """``gamdtp predict --ensemble`` on the INTERACTION config; with ``--ckpt_path`` as well, one error line."""
    from gamdtp.lightning_cli import build

    common = [
        "--config", str(ROOT / "configs" / "interaction.yaml"), "--data.root", str(root),
        "--data.cache_dir", str(tmp_path / "cache"), "--data.train_split", "null", "--data.val_split", "null",
        "--data.num_workers", "0", "--data.preprocess_workers", "0", "--trainer.default_root_dir", str(tmp_path / "run"),
        "--trainer.enable_progress_bar", "false", "--trainer.logger", "false",
        *[f"--model.init_args.{key}={value}" for key, value in NET.items()],
        "--model.init_args.mamba_kwargs", "{d_state: 4, head_dim: 8}",
    ]  # fmt: skip
    template = build(common).model
    checkpoints = []
    for seed in (0, 1):
        member = copy.deepcopy(template)
        torch.manual_seed(seed)
        for parameter in member.parameters():
            parameter.data.normal_(0, 0.1)
        checkpoints.append(str(_checkpoint(member, tmp_path / f"m{seed}.ckpt")))
    assert main(["predict", *common, "--ensemble", f"[{checkpoints[0]}, {checkpoints[1]}]"]) == 0
    submission = tmp_path / "run" / "submission" / "interaction_submission.zip"
    assert "(2 scenarios)" in capsys.readouterr().out
    assert main(["validate-submission", str(submission)]) == 0
    assert main(["predict", *common, "--ensemble", f"[{checkpoints[0]}]", "--ckpt_path", checkpoints[1]]) == 2
    assert "error: --ensemble replaces --ckpt_path" in capsys.readouterr().err
