"""Overfitting two real INTERACTION scenarios drives GAMDTP's training loss down by at least 80 %."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.readers.interaction import read_interaction_cases
from datamodules.scenario import RawScenario
from datamodules.transforms import TargetBuilder
from gamdtp.model import GAMDTPModule


def _two_real_cases(root: Path) -> list[RawScenario]:
    """Two real cases of the split, from the smallest case files (a quick but real optimisation problem).

    A file may hold one case or many: the two come from whatever files there are, and the test skips
    (with the reason) only where the split holds fewer than two cases.
    """
    files = sorted(
        (root / "train").glob("*_train.csv"),
        key=lambda path: (path.stat().st_size, path.name),
    )
    cases: list[RawScenario] = []
    for csv_path in files:
        location = csv_path.name.removesuffix("_train.csv")
        cases += read_interaction_cases(csv_path, root / "maps" / f"{location}.osm", split="train")[: 2 - len(cases)]
        if len(cases) == 2:
            return cases
    pytest.skip(f"the overfitting test needs two INTERACTION train cases; {root / 'train'} holds {len(cases)}")


def test_two_cases_come_from_any_layout(tmp_path: Path, renamed_sample_data: Path) -> None:
    """One case file of many cases (renamed, alone in its split) gives the two cases; an empty split skips."""
    source = renamed_sample_data / "interaction"
    largest = max((source / "train").glob("*_train.csv"), key=lambda path: path.stat().st_size)
    location = largest.name.removesuffix("_train.csv")
    root = tmp_path / "interaction"
    (root / "train").mkdir(parents=True)
    (root / "maps").mkdir()
    (root / "train" / largest.name).symlink_to(largest)
    (root / "maps" / f"{location}.osm").symlink_to(source / "maps" / f"{location}.osm")
    expected = sorted(pd.read_csv(largest, usecols=["case_id"]).case_id.astype(int).unique().tolist())
    cases = _two_real_cases(root)
    assert [case.case_id for case in cases] == expected[:2]
    (root / "train" / largest.name).unlink()
    with pytest.raises(pytest.skip.Exception, match="holds 0"):
        _two_real_cases(root)


def test_overfitting_two_real_scenarios(sample_data: Path) -> None:
    torch.manual_seed(0)
    batch = Batch.from_data_list(
        [TargetBuilder(3)(build_graph(raw)) for raw in _two_real_cases(sample_data / "interaction")]
    )
    module = GAMDTPModule(
        dataset="interaction",
        num_historical_steps=10,
        num_future_steps=30,
        hidden_dim=32,
        num_heads=4,
        num_rep=1,
        dropout=0.0,
        lane_radius=20.0,
        agent_radius=20.0,
        mamba_kwargs={"d_state": 16, "head_dim": 16},
    )
    optimizer = torch.optim.Adam(module.parameters(), lr=3e-3)
    agent = batch["agent"]
    losses = []
    for _ in range(100):
        output = module.net(batch)
        terms = module.loss(output, agent.target, agent.target_mask, agent.predict_mask, agent.batch)
        optimizer.zero_grad()
        terms.total.backward()
        optimizer.step()
        losses.append(float(terms.total))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert min(losses[-5:]) <= 0.2 * losses[0], f"loss {losses[0]:.3f} -> {losses[-1]:.3f}"
