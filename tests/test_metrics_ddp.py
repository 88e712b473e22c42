"""Metrics synchronised over two real torch.distributed (gloo) processes equal one process over all data."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torchmetrics import MetricCollection

from gamdtp.metrics import BrierMinFDE, CrossCollisionRate, MinADE, MinFDE, MinJointADE, MinJointFDE, MissRate


def _collection() -> MetricCollection:
    return MetricCollection(
        {
            "minADE": MinADE(),
            "minFDE": MinFDE(),
            "MR": MissRate(),
            "brier": BrierMinFDE(),
            "minJointADE": MinJointADE(),
            "minJointFDE": MinJointFDE(),
            "CCR": CrossCollisionRate(),
        },
        compute_groups=False,
    )


def _data(rank: int) -> dict[str, torch.Tensor]:
    """Rank-specific batches of different sizes (so a plain mean of per-rank means would be wrong)."""
    generator = torch.Generator().manual_seed(100 + rank)
    n, k, f = 9 + 7 * rank, 6, 10
    target = torch.cumsum(torch.randn(n, f, 2, generator=generator, dtype=torch.float64), 1)
    return {
        "pred": target[:, None] + 2.0 * torch.randn(n, k, f, 2, generator=generator, dtype=torch.float64),
        "target": target,
        "prob": torch.softmax(torch.randn(n, k, generator=generator, dtype=torch.float64), -1),
        "valid_mask": torch.rand(n, f, generator=generator) > 0.2,
        "batch": torch.arange(n) // 3,
        "yaw": torch.randn(n, k, f, generator=generator, dtype=torch.float64),
        "length": torch.full((n,), 4.5, dtype=torch.float64),
        "width": torch.full((n,), 1.8, dtype=torch.float64),
    }


def _update(metrics: MetricCollection, data: dict[str, torch.Tensor]) -> None:
    extra = {key: value for key, value in data.items() if key not in ("pred", "target")}
    metrics.update(data["pred"], data["target"], **extra)


def _worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        metrics = _collection()
        _update(metrics, _data(rank))
        result = {name: value.item() for name, value in metrics.compute().items()}  # syncs the sum/count states
        if rank == 0:
            Path(out).write_text(json.dumps(result))
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_sync_equals_one_process(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    mp.start_processes(_worker, args=(2, _free_port(), str(out)), nprocs=2, start_method="fork")
    synced = json.loads(out.read_text())
    single = _collection()
    for rank in range(2):
        data = _data(rank)
        data["batch"] = data["batch"] + 100 * rank  # scenes of different ranks are different scenes
        _update(single, data)
    for name, value in single.compute().items():
        assert synced[name] == pytest.approx(value.item(), rel=1e-12), name
