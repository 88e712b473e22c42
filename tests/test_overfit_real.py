"""Overfitting two real INTERACTION scenarios drives GAMDTP's training loss down by at least 80 %."""

from __future__ import annotations

from pathlib import Path

import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.readers.interaction import read_interaction_cases
from datamodules.transforms import TargetBuilder
from gamdtp.model import GAMDTPModule


def _two_real_scenarios(root: Path) -> Batch:
    """The two smallest case files of the split (fewest rows: a quick but real optimisation problem)."""
    files = sorted((root / "train").glob("*_train.csv"), key=lambda path: (path.stat().st_size, path.name))
    graphs = []
    for csv_path in files[:2]:
        location = csv_path.name.removesuffix("_train.csv")
        raw = read_interaction_cases(csv_path, root / "maps" / f"{location}.osm", split="train")[0]
        graphs.append(TargetBuilder(3)(build_graph(raw)))
    assert len(graphs) == 2, f"need two INTERACTION train case files under {root / 'train'}"
    return Batch.from_data_list(graphs)


def test_overfitting_two_real_scenarios(sample_data: Path) -> None:
    torch.manual_seed(0)
    batch = _two_real_scenarios(sample_data / "interaction")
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
