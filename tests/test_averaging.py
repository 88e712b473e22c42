"""Checkpoint averaging (:mod:`gamdtp.averaging`): the mean against a per-weight loop, one member is
itself, what is refused, ``gamdtp average`` and a Lightning ``validate`` from the averaged file."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Trainer

from datamodules.datamodule import GAMDTPDataModule
from gamdtp.averaging import AveragingError, average_checkpoints
from gamdtp.checkpoint_format import CHECKPOINT_FORMAT
from gamdtp.cli import main
from gamdtp.model import GAMDTPModule
from tests.test_ensemble import _checkpoint, _model, root  # noqa: F401 - root is a fixture


def _lightning_checkpoint(model: GAMDTPModule, path: Path) -> str:
    """What ``Trainer.save_checkpoint`` writes, less the training state: weights, options, version."""
    import lightning

    torch.save(
        {
            "state_dict": model.state_dict(),
            "hyper_parameters": dict(model.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        path,
    )
    return str(path)


def test_the_average_is_the_mean_of_each_weight(tmp_path: Path) -> None:
    """Three members: every floating-point entry of the state dict is the float64 mean of the three (a loop
    over the names), integer buffers are kept, the training state is dropped, the members are named."""
    paths = [_checkpoint(_model(seed), tmp_path / f"m{seed}.ckpt") for seed in range(3)]
    states = [torch.load(path, weights_only=True)["state_dict"] for path in paths]
    averaged = average_checkpoints(paths)
    assert averaged["averaged_from"] == [str(path) for path in paths]
    assert averaged["gamdtp_format"] == CHECKPOINT_FORMAT
    assert set(averaged["state_dict"]) == set(states[0]) and "optimizer_states" not in averaged
    for name, value in averaged["state_dict"].items():
        if value.is_floating_point():
            expected = (states[0][name].double() + states[1][name].double() + states[2][name].double()) / 3
            torch.testing.assert_close(value, expected.float(), rtol=0, atol=1e-7)
            assert not torch.equal(value, states[0][name]) or states[0][name].eq(states[1][name]).all()
        else:
            assert torch.equal(value, states[0][name])
    alone = average_checkpoints(paths[:1])["state_dict"]
    assert all(torch.equal(alone[name], states[0][name]) for name in states[0])


def test_averaging_refuses_other_models_and_non_finite_weights(tmp_path: Path) -> None:
    base = _checkpoint(_model(0), tmp_path / "base.ckpt")
    reverse = _checkpoint(_model(1, agent_order="reverse"), tmp_path / "reverse.ckpt")  # same shapes
    with pytest.raises(AveragingError, match=r"reverse.ckpt was trained with agent_order='reverse', .*base.ckpt with"):
        average_checkpoints([base, reverse])
    wide = _checkpoint(_model(0, hidden_dim=16, num_heads=2), tmp_path / "wide.ckpt")
    with pytest.raises(AveragingError, match="wide.ckpt was trained with hidden_dim=16"):
        average_checkpoints([base, wide])
    broken = _model(2)
    next(broken.parameters()).data[0] = float("nan")
    with pytest.raises(AveragingError, match=r"nan.ckpt: \S+ holds non-finite values"):
        average_checkpoints([base, _checkpoint(broken, tmp_path / "nan.ckpt")])
    with pytest.raises(AveragingError, match="missing.ckpt does not exist"):
        average_checkpoints([base, tmp_path / "missing.ckpt"])
    with pytest.raises(AveragingError, match="no checkpoint to average"):
        average_checkpoints([])
    other_lr = _checkpoint(_model(3, lr=0.5), tmp_path / "lr.ckpt")  # a training option may differ
    assert len(average_checkpoints([base, other_lr])["averaged_from"]) == 2


def test_gamdtp_average_writes_a_checkpoint_that_validates(root: Path, tmp_path: Path, capsys) -> None:  # noqa: ANN001, F811
    """``gamdtp average``: one error line for a bad member; the written file loads with the safe loader,
    and Lightning's validate from it equals validate from a model holding the same mean weights."""
    members = [_model(seed) for seed in (0, 1)]
    paths = [_lightning_checkpoint(member, tmp_path / f"m{i}.ckpt") for i, member in enumerate(members)]
    bad = str(_checkpoint(_model(0, agent_order="reverse"), tmp_path / "bad.ckpt"))
    assert main(["average", paths[0], bad, "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "gamdtp average: error: checkpoint" in capsys.readouterr().err and not (tmp_path / "x.ckpt").exists()
    out = tmp_path / "avg" / "averaged.ckpt"
    assert main(["average", *paths, "--out", str(out)]) == 0
    assert "the mean of 2 checkpoints" in capsys.readouterr().out
    by_hand = copy.deepcopy(members[0])
    with torch.no_grad():
        for mine, first, second in zip(by_hand.parameters(), *(member.parameters() for member in members)):
            mine.copy_((first + second) / 2)
    data = GAMDTPDataModule(
        str(root), "interaction", train_split=None, val_split="train", test_split=None, predict_split=None,
        num_historical_steps=10, num_future_steps=30, preprocess_workers=0, val_batch_size=2, num_visible_steps=3,
        cache_dir=str(tmp_path / "cache"),
    )  # fmt: skip
    trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False)
    from_file = trainer.validate(_model(5), datamodule=data, ckpt_path=str(out), verbose=False)[0]
    assert GAMDTPModule.load_from_checkpoint(out, weights_only=True) is not None
    expected = trainer.validate(by_hand, datamodule=data, verbose=False)[0]
    assert from_file.keys() == expected.keys() and all(
        from_file[key] == pytest.approx(expected[key], abs=1e-5) for key in expected
    )
