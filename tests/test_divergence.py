"""Divergence loses nothing (issue 27, item 1).

A training step whose loss or gradients are NaN or inf leaves the weights and the optimiser's state bit-identical,
is named in a warning (step, scenarios) and counted (``train_skipped_steps``); ``max_nonfinite_steps`` of them in a
row stop the run with one line naming the last good checkpoint. No checkpoint with weights that are not finite is
ever written, and ``predict`` refuses one by name.

The faults are forced at known steps (an infinite target in the batch, an infinite gradient) on a tiny module over
generated scenes; one end-to-end run goes through ``gamdtp fit`` with an absurd learning rate.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import lightning
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm
from torch_geometric.loader import DataLoader

from gamdtp.checkpoint_io import AtomicCheckpointIO, CheckpointContents, NonFiniteWeightsError, nonfinite_weights
from gamdtp.cli import main
from gamdtp.model import GAMDTPModule, NonFiniteStepWarning, TrainingDivergedError
from tests.test_network import TINY, graph, make_raw

ROOT = Path(__file__).resolve().parents[1]
NETWORK = {name: value for name, value in TINY.items() if name not in ("num_historical_steps", "num_future_steps")}


def _module(**options: object) -> GAMDTPModule:
    torch.manual_seed(0)
    h, f = TINY["num_historical_steps"], TINY["num_future_steps"]
    return GAMDTPModule(
        dataset="av2", num_historical_steps=h, num_future_steps=f, lr=1e-3, warmup_epochs=0, **NETWORK, **options
    )


def _clone(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: value.detach().clone() for name, value in tensors.items()}


def _optimizer_state(trainer: lightning.Trainer) -> dict[str, torch.Tensor]:
    """Every tensor of the optimiser's state (moments, step counts), by parameter index and name."""
    state = trainer.optimizers[0].state_dict()["state"]
    return {f"{index}.{key}": value for index, values in state.items() for key, value in values.items()}


class Faults(lightning.Callback):
    """At the steps in ``steps``, an infinite target (``"loss"``) or an infinite gradient (``"gradient"``); records
    whether each step changed the weights or the optimiser's state, and each step's scenarios."""

    def __init__(self, kind: str, steps: set[int]) -> None:
        self.kind, self.steps = kind, steps
        self.changed: dict[int, bool] = {}
        self.scenarios: dict[int, list[str]] = {}
        self.before: dict[int, dict[str, torch.Tensor]] = {}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # noqa: ANN001
        step = trainer.global_step
        self.scenarios[step] = list(batch.scenario_id)
        self.before[step] = {**_clone(pl_module.state_dict()), **_clone(_optimizer_state(trainer))}
        if self.kind == "loss" and step in self.steps:
            target = batch["agent"].target
            target[batch["agent"].target_mask] = float("inf")  # a scene that produces inf

    def on_after_backward(self, trainer, pl_module) -> None:  # noqa: ANN001
        if self.kind == "gradient" and trainer.global_step in self.steps:
            parameter = next(p for p in pl_module.parameters() if p.grad is not None)
            parameter.grad.view(-1)[0] = float("inf")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: ANN001
        step = trainer.global_step - 1
        after = {**pl_module.state_dict(), **_optimizer_state(trainer)}
        before = self.before[step]
        self.changed[step] = set(after) != set(before) or not all(torch.equal(before[k], after[k]) for k in before)


def _trainer(tmp_path: Path, steps: int, callbacks: list[lightning.Callback]) -> lightning.Trainer:
    return lightning.Trainer(
        accelerator="cpu", devices=1, max_steps=steps, limit_val_batches=0, logger=False, enable_progress_bar=False,
        enable_model_summary=False, enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in callbacks),
        default_root_dir=tmp_path, callbacks=callbacks, plugins=[AtomicCheckpointIO()],
    )  # fmt: skip


def _loader(steps: int) -> DataLoader:
    return DataLoader([graph(make_raw(seed)) for seed in range(2 * steps)], batch_size=2)


@pytest.mark.parametrize("kind", ["loss", "gradient"])
def test_a_nonfinite_step_leaves_weights_and_optimiser_bit_identical(kind: str, tmp_path: Path) -> None:
    faults = Faults(kind, {1})
    trainer = _trainer(tmp_path, 3, [faults])
    with pytest.warns(NonFiniteStepWarning) as caught:
        trainer.fit(_module(), train_dataloaders=_loader(3))
    assert faults.changed == {0: True, 1: False, 2: True}  # the training goes on after the skipped step
    assert trainer.global_step == 3 and float(trainer.callback_metrics["train_skipped_steps"]) == 1.0
    lines = [str(w.message) for w in caught if issubclass(w.category, NonFiniteStepWarning)]
    assert len(lines) == 1 and lines[0].startswith("training step 1 skipped, the weights are unchanged")
    assert f"scenarios {', '.join(faults.scenarios[1])};" in lines[0], lines[0]
    if kind == "loss":
        assert "the loss is nan and " in lines[0]
    else:
        assert "the loss" not in lines[0] and ": 1 of the gradients' " in lines[0]


def test_steps_in_a_row_stop_the_run_naming_the_last_good_checkpoint(tmp_path: Path) -> None:
    """Steps 1, 3 and 4 fail; the good step 2 resets the count, so the second in a row (step 4) stops the run."""
    faults = Faults("loss", {1, 3, 4})
    last = ModelCheckpoint(dirpath=tmp_path / "checkpoints", filename="last", enable_version_counter=False,
                           every_n_train_steps=1)  # fmt: skip
    trainer = _trainer(tmp_path, 6, [faults, last])
    with warnings.catch_warnings(record=True) as caught, pytest.raises(TrainingDivergedError) as raised:
        warnings.simplefilter("always")
        trainer.fit(_module(max_nonfinite_steps=2), train_dataloaders=_loader(6))
    message, path = str(raised.value), tmp_path / "checkpoints" / "last.ckpt"
    assert raised.value.status == 1 and "\n" not in message
    assert "not finite at 2 steps in a row (3-4), model.init_args.max_nonfinite_steps=2" in message, message
    assert f"the last good checkpoint is {path};" in message and "lower model.init_args.lr (now 0.001)" in message
    skipped = [str(w.message) for w in caught if issubclass(w.category, NonFiniteStepWarning)]
    assert [line.split(" skipped")[0] for line in skipped] == [f"training step {s}" for s in (1, 3, 4)]
    assert "; 2 skipped in a row, 3 in this run)" in skipped[-1]
    saved = torch.load(path, map_location="cpu", weights_only=True)
    assert saved["global_step"] == 4  # written after the skipped step 3, with the weights step 2 left
    weights = faults.before[3]
    assert all(torch.equal(saved["state_dict"][name], weights[name]) for name in saved["state_dict"])


def test_a_first_step_that_diverges_says_no_checkpoint_was_written(tmp_path: Path) -> None:
    trainer = _trainer(tmp_path, 2, [Faults("gradient", {0})])
    with pytest.warns(NonFiniteStepWarning), pytest.raises(TrainingDivergedError, match="at step 0,") as raised:
        trainer.fit(_module(max_nonfinite_steps=1), train_dataloaders=_loader(2))
    assert "no checkpoint was written yet" in str(raised.value)


def test_max_nonfinite_steps_is_none_or_positive() -> None:
    with pytest.raises(ValueError, match=r"max_nonfinite_steps must be None \(never stop\) or >= 1, got 0"):
        _module(max_nonfinite_steps=0)


def test_a_checkpoint_with_nonfinite_weights_is_never_written_over_a_good_one(tmp_path: Path) -> None:
    path, io = tmp_path / "last.ckpt", AtomicCheckpointIO()
    io.save_checkpoint({"state_dict": {"w": torch.ones(3), "step": torch.tensor(2)}}, path)
    good = path.read_bytes()
    bad = {"state_dict": {"w": torch.tensor([1.0, float("nan"), float("inf")]), "step": torch.tensor(3)}}
    with pytest.raises(NonFiniteWeightsError) as raised:
        io.save_checkpoint(bad, path)
    assert raised.value.status == 1
    assert str(raised.value).startswith(f"checkpoint {path} not written: 2 of its weights are NaN or inf")
    assert "e.g. w)" in str(raised.value) and "the file already there is kept as it was" in str(raised.value)
    assert path.read_bytes() == good and [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]
    assert nonfinite_weights(bad["state_dict"]) == (2, ["w"]) and nonfinite_weights({"w": torch.ones(2)}) == (0, [])


def test_reading_a_checkpoint_with_nonfinite_weights_names_it(tmp_path: Path) -> None:
    path = tmp_path / "diverged.ckpt"
    torch.save({"state_dict": {"a": torch.ones(2), "b": torch.full((4,), float("nan"))}}, path)
    with pytest.raises(NonFiniteWeightsError, match=r"4 of its weights are NaN or inf \(in 1 tensors, e.g. b\)") as e:
        CheckpointContents.read(path)
    assert str(e.value).startswith(f"checkpoint {path} is refused") and e.value.status == 2


def _interaction(root: Path) -> Path:
    """``maps/LOC.osm`` and ``train/LOC_train.csv``: two cases of two cars."""
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    cases = {
        case: [
            SyntheticTrack("1", "car", 1, 40, (1.0 + case, 1.7), (4.0 + 0.3 * case, 0.0)),
            SyntheticTrack("2", "car", 1, 40, (2.0, 5.2 - 0.1 * case), (3.0, 0.1)),
        ]
        for case in (1, 2)
    }
    write_case_csv(root / "train" / "LOC_train.csv", cases)
    return root


def _error_line(err: str, command: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"gamdtp {command}: error:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.slow
def test_an_absurd_learning_rate_stops_fit_and_predict_refuses_a_diverged_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "run"
    common = [
        "--config", str(ROOT / "configs" / "interaction.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
        "--data.root", str(_interaction(tmp_path / "interaction")), "--data.cache_dir", str(tmp_path / "cache"),
        "--data.preprocess_workers", "0", "--trainer.default_root_dir", str(run_dir),
        "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
    ]  # fmt: skip
    fit = ["--data.val_split", "train", "--trainer.limit_val_batches", "0", "--trainer.max_epochs", "10"]
    fit += ["--model.init_args.lr", "1e6", "--model.init_args.max_nonfinite_steps", "2"]
    assert main(["fit", *common, *fit]) == 1
    err = capsys.readouterr().err
    last = run_dir / "lightning_logs" / "version_0" / "checkpoints" / "last.ckpt"
    line = _error_line(err, "fit")
    assert "training diverged" in line and f"the last good checkpoint is {last};" in line and "(now 1e+06)" in line
    assert sum(part.startswith("gamdtp fit: warning: training step") for part in err.splitlines()) == 2
    checkpoints = sorted(run_dir.rglob("*.ckpt"))
    assert last in checkpoints
    for path in checkpoints:
        assert nonfinite_weights(torch.load(path, map_location="cpu", weights_only=True)["state_dict"]) == (0, [])

    diverged = torch.load(last, map_location="cpu", weights_only=True)
    next(iter(diverged["state_dict"].values())).fill_(float("nan"))
    crafted = tmp_path / "diverged.ckpt"
    torch.save(diverged, crafted)
    assert main(["predict", *common, "--ckpt_path", str(crafted)]) == 2
    line = _error_line(capsys.readouterr().err, "predict")
    assert f"checkpoint {crafted} is refused" in line and "NaN or inf" in line
    newest = run_dir / "lightning_logs" / "version_1" / "checkpoints" / "last.ckpt"  # what --ckpt_path last resumes
    newest.parent.mkdir(parents=True)
    torch.save(diverged, newest)
    assert main(["predict", *common, "--ckpt_path", "last"]) == 2
    assert f"checkpoint {newest} is refused" in _error_line(capsys.readouterr().err, "predict")
    assert not (run_dir / "submission").exists()
