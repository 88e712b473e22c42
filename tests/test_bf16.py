"""bf16 autocast on CPU trains with finite losses (a manual loop and Lightning's ``bf16-mixed``)."""

from __future__ import annotations

import math

import lightning
import torch
from torch_geometric.data import Batch
from torch_geometric.loader import DataLoader

from gamdtp.losses import GAMDTPLoss
from gamdtp.model import GAMDTPModule
from gamdtp.network import GAMDTP, GAMDTPConfig
from tests.test_network import TINY, graph, make_raw


def test_autocast_bf16_training_steps_are_finite() -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    loss_fn = GAMDTPLoss()
    batch = Batch.from_data_list([graph(make_raw(s)) for s in range(2)])
    agent = batch["agent"]
    losses = []
    seen: list[torch.dtype] = []
    model.proposal.trajectory_head.register_forward_hook(lambda module, args, out: seen.append(out.dtype))
    for _ in range(3):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch)
            assert seen[-1] == torch.bfloat16  # the layers really ran in bf16
            loss = loss_fn(out, agent.target, agent.target_mask, agent.predict_mask, agent.batch).total
        optimizer.zero_grad()
        loss.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
        optimizer.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(value) for value in losses), losses
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_trainer_bf16_mixed_fit_has_finite_losses(tmp_path) -> None:
    torch.manual_seed(0)
    h, f = TINY["num_historical_steps"], TINY["num_future_steps"]
    config = {name: value for name, value in TINY.items() if name not in ("num_historical_steps", "num_future_steps")}
    module = GAMDTPModule(dataset="av2", num_historical_steps=h, num_future_steps=f, **config)
    graphs = [graph(make_raw(s)) for s in range(4)]
    losses: list[float] = []
    seen: list[torch.dtype] = []
    module.net.proposal.trajectory_head.register_forward_hook(lambda m, args, out: seen.append(out.dtype))

    class Record(lightning.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: ANN001
            losses.append(float(outputs["loss"]))

    trainer = lightning.Trainer(
        accelerator="cpu",
        devices=1,
        precision="bf16-mixed",
        max_steps=4,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        callbacks=[Record()],
    )
    trainer.fit(module, train_dataloaders=DataLoader(graphs, batch_size=2))
    assert len(losses) == 4 and all(math.isfinite(value) for value in losses), losses
    assert seen and set(seen) == {torch.bfloat16}
