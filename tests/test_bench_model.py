"""benchmarks/bench_model.py's lower-bound instruments (``--floor``) and its ``--recompute`` row."""

from __future__ import annotations

import pytest
import torch
from raw_scenarios import random_raw
from torch_geometric.data import Batch

from benchmarks.bench_model import CONFIGURATIONS, NoMamba, ProjectionsOnly, build, floor, held_mib, train_step
from datamodules.graph import build_graph
from datamodules.transforms import TargetBuilder
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.losses import GAMDTPLoss
from tests.test_compile import _loss_and_grads
from tests.test_streaming import _double

H, F = 6, 4
TINY = {"hidden_dim": 16, "num_heads": 2, "num_modes": 2, "num_rep": 1, "mamba_kwargs": {"d_state": 8, "head_dim": 8}}


def _batch() -> Batch:
    return Batch.from_data_list([TargetBuilder(2)(build_graph(random_raw(seed, H, F))) for seed in (1, 2)])


def test_projections_only_is_the_two_matrix_products_and_masks_padding() -> None:
    torch.manual_seed(0)
    mamba = Mamba2(16, d_state=8, head_dim=8)
    x = torch.randn(3, 5, 16)
    mask = torch.arange(5) < torch.tensor([[5], [2], [1]])
    expected = (x @ mamba.in_proj.weight[: mamba.d_inner].T) @ mamba.out_proj.weight.T  # [3, 5, 16]
    out = ProjectionsOnly(mamba)(x, mask)
    torch.testing.assert_close(out[mask], expected[mask])
    assert torch.all(out[~mask] == 0)
    assert torch.equal(NoMamba()(x, mask), torch.zeros_like(x))


def test_floors_replace_every_mamba2_layer_and_still_train() -> None:
    """Both floors leave no Mamba2 layer running (ProjectionsOnly only wraps one for its weights), and
    the floored networks take a training step."""
    for kind, wrapper in (("projections", ProjectionsOnly), ("no_mamba", NoMamba)):
        net, optimizer = build(CONFIGURATIONS["gamdtp"], TINY, H, F, seed=0)
        count = sum(isinstance(m, Mamba2) for m in net.modules())
        floor(net, kind)
        wrappers = [m for m in net.modules() if isinstance(m, wrapper)]
        assert len(wrappers) == count > 0
        owners = [m for m in net.modules() if any(isinstance(c, Mamba2) for c in m.children())]
        assert all(isinstance(m, ProjectionsOnly) for m in owners)
        loss = train_step(net, optimizer, GAMDTPLoss(), _batch())
        assert torch.isfinite(torch.tensor(loss))


def test_recompute_network_equals_the_plain_one() -> None:
    """``mamba_kwargs: {recompute: true}`` (the benchmark's gamdtp_recompute row) reaches every Mamba2
    layer of the network and gives the same loss and gradients."""
    batch = _double(_batch())
    results = []
    for recompute in (False, True):
        config = {**TINY, "mamba_kwargs": {**TINY["mamba_kwargs"], "recompute": recompute}}
        net, _ = build(CONFIGURATIONS["gamdtp"], config, H, F, seed=0)
        net = net.double()
        layers = [m for m in net.modules() if isinstance(m, Mamba2)]
        assert layers and all(m.recompute == recompute for m in layers)
        torch.manual_seed(1)  # the same dropout masks
        results.append(_loss_and_grads(net, batch)[1:])
    (loss, grads), (loss_r, grads_r) = results
    torch.testing.assert_close(loss_r, loss, rtol=1e-10, atol=1e-10)
    assert grads_r.keys() == grads.keys()
    for name in grads:
        torch.testing.assert_close(grads_r[name], grads[name], rtol=1e-8, atol=1e-10, msg=name)


@pytest.mark.slow
def test_recompute_keeps_less_for_the_backward() -> None:
    """The benchmark's ``kept`` column (allocations a training forward leaves for the backward): the
    recompute network keeps less than the plain one, and no less than HPNet's configuration."""
    batch = _batch()
    kept = {}
    for name, recompute in (("gamdtp", False), ("recompute", True)):
        config = {**TINY, "mamba_kwargs": {**TINY["mamba_kwargs"], "recompute": recompute}}
        kept[name] = held_mib(build(CONFIGURATIONS["gamdtp"], config, H, F, seed=0)[0], GAMDTPLoss(), batch)
    kept["hpnet"] = held_mib(build(CONFIGURATIONS["hpnet"], TINY, H, F, seed=0)[0], GAMDTPLoss(), batch)
    assert kept["hpnet"] < kept["recompute"] < kept["gamdtp"], kept
