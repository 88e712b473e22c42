"""``gamdtp demo`` end to end on a few generated scenes, and its command-line handling."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from datamodules._optional import MissingExtraError
from gamdtp import demo

pytest.importorskip("av2")


def _constant_velocity_by_hand(val_dir: Path) -> dict[str, float]:
    """minADE / minFDE / MR of the focal agents' constant-velocity extrapolation, from the raw files."""
    from datamodules.readers.av2 import read_av2_scenario

    ade, fde = [], []
    for folder in sorted(val_dir.iterdir()):
        raw = read_av2_scenario(folder, split="val")
        h, n = raw.num_historical_steps, raw.focal_index
        tau = np.arange(1, raw.num_future_steps + 1)[:, None] * 0.1  # [F, 1]
        prediction = raw.agent_position[n, h - 1] + tau * raw.agent_velocity[n, h - 1]  # [F, 2]
        error = np.linalg.norm(prediction - raw.agent_position[n, h:], axis=-1)  # [F]
        ade.append(error.mean())
        fde.append(error[-1])
    return {"minADE": float(np.mean(ade)), "minFDE": float(np.mean(fde)), "MR": float(np.mean(np.array(fde) > 2.0))}


@pytest.mark.slow
def test_demo_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    output = tmp_path / "demo"
    argv = ["--num-train", "3", "--num-val", "2", "--time-budget", "3", "--output", str(output), "--seed", "5"]
    assert demo.main(argv) == 0
    printed = capsys.readouterr().out
    report = json.loads((output / "results.json").read_text())
    assert set(report["results"]) == {"GAMDTP", "ConstantVelocity"}
    for row in report["results"].values():
        assert set(row) == {name for name, _ in demo.METRICS}
        assert all(math.isfinite(value) and value >= 0 for value in row.values())
        assert 0 <= row["MR"] <= 1
    assert report["scenes"] == {"train": 3, "val": 2} and report["train_steps"] >= 1
    for name in ("GAMDTP", "ConstantVelocity"):
        assert any(line.startswith(name) for line in printed.splitlines())
    assert "brier-minFDE" in printed and "[demo" in printed
    # training progress against the time budget, with the loss (not Lightning's "Epoch 2/9999", "v_num")
    progress = [line for line in printed.splitlines() if "] training " in line and " / 3 s, " in line]
    assert progress and all("loss " in line for line in progress), printed
    assert "/9999" not in printed and "v_num" not in printed
    # the baseline's row is the official metric of the plain extrapolation (one mode, probability 1)
    expected = _constant_velocity_by_hand(output / "data" / "val")
    baseline = report["results"]["ConstantVelocity"]
    for name, value in expected.items():
        assert baseline[name] == pytest.approx(value, rel=1e-4, abs=1e-4)
    assert baseline["brier_minFDE"] == pytest.approx(baseline["minFDE"], rel=1e-5)
    assert (output / "gamdtp_demo.ckpt").is_file()
    if importlib.util.find_spec("matplotlib") is not None:
        assert (output / "predictions.png").stat().st_size > 0 and report["plot"]


def test_format_table_aligns_every_metric() -> None:
    rows = {
        "GAMDTP": {"minADE": 1.0, "minFDE": 2.5, "MR": 0.25, "brier_minFDE": 3.125},
        "CV": dict.fromkeys(("minADE", "minFDE", "MR", "brier_minFDE"), 9.0),
    }
    lines = demo.format_table(rows).splitlines()
    assert [title in lines[0] for _, title in demo.METRICS] == [True] * len(demo.METRICS)
    assert lines[2].split() == ["GAMDTP", "1.000", "2.500", "0.250", "3.125"]
    assert len({len(line) for line in lines}) == 1


def test_missing_av2_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def missing(module: str, purpose: str) -> None:
        raise MissingExtraError(
            f"{purpose} needs the optional dependency 'av2': install it with `pip install 'gamdtp[av2]'`"
        )

    monkeypatch.setattr(demo, "require", missing)
    assert demo.main(["--output", str(tmp_path)]) == 2
    assert "gamdtp[av2]" in capsys.readouterr().err


def test_bad_arguments(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert demo.main(["--num-train", "0", "--output", str(tmp_path)]) == 2
    with pytest.raises(SystemExit, match="train"):
        demo._real_root(str(tmp_path))
    monkeypatch.delenv(demo.SAMPLE_DATA_VARIABLE, raising=False)
    with pytest.raises(SystemExit, match=demo.SAMPLE_DATA_VARIABLE):
        demo._real_root("sample")


def test_real_root_and_subset(sample_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(demo.SAMPLE_DATA_VARIABLE, str(sample_data))
    root = demo._real_root("sample")
    assert root == sample_data / "av2" == demo._real_root(str(sample_data))
    available = sorted(p.name for p in (root / "train").iterdir() if p.is_dir())
    assert demo._link_subset(root / "train", tmp_path / "train", 100) == len(available)
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == available
    assert demo._link_subset(root / "train", tmp_path / "train", 1) == 1


def test_budget_progress_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    """A line per tenth of the budget (at most every 30 s) with the mean loss of the steps since the last one."""
    import torch

    now = [100.0]
    monkeypatch.setattr(demo.time, "perf_counter", lambda: now[0])
    lines: list[str] = []
    progress = demo.BudgetProgress(120, lines.append)
    progress.started()
    for step, (seconds, loss) in enumerate([(5.0, 4.0), (11.0, 2.0), (12.5, 3.0), (40.0, 1.0)], start=1):
        now[0] = 100.0 + seconds
        progress.step(step, 0, {"loss": torch.tensor(loss)})
    assert lines == [
        "training  12.5 / 120 s, 3 steps (epoch 1), loss 3.000",
        "training  40.0 / 120 s, 4 steps (epoch 1), loss 1.000",
    ]
    now[0] = 100.0 + 121.0
    progress.step(5, 1, torch.tensor(5.0))
    progress.finished(5, 1)  # nothing new since the last line
    assert lines[-1] == "training 121.0 / 120 s, 5 steps (epoch 2), loss 5.000" and len(lines) == 3
    assert demo.BudgetProgress(3600, lines.append).interval == 30.0
