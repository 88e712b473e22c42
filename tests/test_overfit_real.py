"""Overfitting two real INTERACTION scenarios (the two with the fewest agents) drives GAMDTP's training loss down by
at least 80 % within ``MAX_STEPS`` steps."""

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

MAX_STEPS = 300
"""The most optimiser steps the overfitting may take; it stops as soon as the loss is down by 80 %."""


def _case_sizes(root: Path) -> list[tuple[int, str, int]]:
    """``(agents, file name, case id)`` of every case of the split's case files, smallest first (ties by file
    and case id), counted from the raw rows."""
    sizes = []
    for csv_path in sorted((root / "train").glob("*_train.csv")):
        agents = pd.read_csv(csv_path, usecols=["case_id", "track_id"]).groupby("case_id").track_id.nunique()
        sizes += [(int(count), csv_path.name, int(case_id)) for case_id, count in agents.items()]
    return sorted(sizes)


def _two_real_cases(root: Path) -> list[RawScenario]:
    """The two real cases of the split with the fewest agents: an optimisation problem whose size is chosen
    from the data, so the same budget holds for any real cases laid out this way.

    A file may hold one case or many: the two come from whatever files there are, and the test skips
    (with the reason) only where the split holds fewer than two cases.
    """
    sizes = _case_sizes(root)
    if len(sizes) < 2:
        pytest.skip(f"the overfitting test needs two INTERACTION train cases; {root / 'train'} holds {len(sizes)}")
    cases: list[RawScenario] = []
    for _, name, case_id in sizes[:2]:
        location = name.removesuffix("_train.csv")
        csv_path, osm = root / "train" / name, root / "maps" / f"{location}.osm"
        cases += read_interaction_cases(csv_path, osm, split="train", case_ids=[case_id])
    return cases


def test_two_cases_come_from_any_layout(tmp_path: Path, renamed_sample_data: Path) -> None:
    """One case file of many cases (renamed, alone in its split) gives its two smallest cases; an empty split skips."""
    source = renamed_sample_data / "interaction"
    largest = max((source / "train").glob("*_train.csv"), key=lambda path: path.stat().st_size)
    location = largest.name.removesuffix("_train.csv")
    root = tmp_path / "interaction"
    (root / "train").mkdir(parents=True)
    (root / "maps").mkdir()
    (root / "train" / largest.name).symlink_to(largest)
    (root / "maps" / f"{location}.osm").symlink_to(source / "maps" / f"{location}.osm")
    rows = pd.read_csv(largest, usecols=["case_id", "track_id"])
    agents = {int(case): len(set(group.track_id)) for case, group in rows.groupby("case_id")}
    expected = sorted(agents, key=lambda case: (agents[case], case))[:2]
    cases = _two_real_cases(root)
    assert [case.case_id for case in cases] == expected
    (root / "train" / largest.name).unlink()
    with pytest.raises(pytest.skip.Exception, match="holds 0"):
        _two_real_cases(root)


@pytest.mark.slow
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
    losses: list[float] = []
    while len(losses) < MAX_STEPS and (not losses or min(losses) > 0.2 * losses[0]):
        output = module.net(batch)
        terms = module.loss(output, agent.target, agent.target_mask, agent.predict_mask, agent.batch)
        optimizer.zero_grad()
        terms.total.backward()
        optimizer.step()
        losses.append(float(terms.total))
    assert all(torch.isfinite(torch.tensor(losses)))
    assert min(losses) <= 0.2 * losses[0], f"loss {losses[0]:.3f} -> {min(losses):.3f} in {len(losses)} steps"
