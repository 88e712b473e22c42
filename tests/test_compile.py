"""compile_mamba: the Mamba2 layers compiled in place give the eager outputs and gradients.

``GAMDTP_SLOW_TESTS=1`` also runs the whole network compiled and the inductor backend (minutes).
"""

from __future__ import annotations

import os

import pytest
import torch
from raw_scenarios import random_raw
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.transforms import TargetBuilder
from gamdtp.compile import compile_mamba_layers
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.losses import GAMDTPLoss
from gamdtp.model import GAMDTPModule
from gamdtp.network import GAMDTP, GAMDTPConfig

H, F = 6, 4
TINY = {
    "hidden_dim": 16,
    "num_heads": 2,
    "num_modes": 2,
    "num_rep": 1,
    "lane_hops": 1,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8, "chunk_size": 4},
}


def _loss_and_grads(net: GAMDTP, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    net.zero_grad(set_to_none=True)
    out = net(batch)
    agent = batch["agent"]
    loss = GAMDTPLoss()(out, agent.target, agent.target_mask, agent.predict_mask, agent.batch).total
    loss.backward()
    grads = {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}
    return out.refinement.detach(), loss.detach(), grads


SLOW = pytest.mark.skipif(
    os.environ.get("GAMDTP_SLOW_TESTS") != "1", reason="compiling takes minutes on a CPU; GAMDTP_SLOW_TESTS=1 runs it"
)


@SLOW
def test_compiled_network_matches_eager() -> None:
    """The whole network, every Mamba2 layer compiled (the fast check below covers one layer; the
    network's compiled parts are exactly its Mamba2 layers)."""
    torch.manual_seed(0)
    net = GAMDTP(GAMDTPConfig(num_historical_steps=H, num_future_steps=F, **TINY)).eval()
    names = [name for name, _ in net.named_parameters()]
    batches = [Batch.from_data_list([TargetBuilder(2)(build_graph(random_raw(seed, H, F))) for seed in (1, 2)])]
    eager = [_loss_and_grads(net, batch) for batch in batches]
    assert compile_mamba_layers(net, backend="aot_eager") == sum(isinstance(m, Mamba2) for m in net.modules()) > 0
    assert [name for name, _ in net.named_parameters()] == names  # compiled in place: same state dict
    for batch, (out, loss, grads) in zip(batches, eager):
        c_out, c_loss, c_grads = _loss_and_grads(net, batch)
        assert torch.allclose(c_out, out, atol=1e-5) and torch.allclose(c_loss, loss, rtol=1e-5)
        assert c_grads.keys() == grads.keys()
        for name in grads:
            assert torch.allclose(c_grads[name], grads[name], rtol=1e-4, atol=1e-6), name


def test_module_option_compiles_once_when_the_trainer_sets_up() -> None:
    module = GAMDTPModule(dataset="av2", num_historical_steps=H, num_future_steps=F, compile_mamba=True, **TINY)
    layers = [m for m in module.modules() if isinstance(m, Mamba2)]
    assert not any(getattr(m, "_compiled_call_impl", None) for m in layers)
    module.configure_model()
    compiled = [m._compiled_call_impl for m in layers]
    assert all(compiled)
    module.configure_model()  # a second fit / validate: not compiled again
    assert [m._compiled_call_impl for m in layers] == compiled
    plain = GAMDTPModule(dataset="av2", num_historical_steps=H, num_future_steps=F, **TINY)
    plain.configure_model()
    assert not any(getattr(m, "_compiled_call_impl", None) for m in plain.modules() if isinstance(m, Mamba2))


def _mamba2_matches_eager_over_two_lengths(backend: str, atol: float, recompute: bool = False) -> None:
    torch.manual_seed(0)
    layer = Mamba2(16, d_state=8, head_dim=8, chunk_size=8, recompute=recompute)
    inputs = [torch.randn(5, 7, 16), torch.randn(3, 6, 16)]  # a second size: reused or recompiled, same values
    mask = torch.rand(3, 6) > 0.3
    expected = []
    for x, m in zip(inputs, (None, mask)):
        x = x.clone().requires_grad_()
        y = layer(x, m)
        y.square().mean().backward()
        expected.append((y.detach(), x.grad.clone()))
    compile_mamba_layers(layer, backend=backend)
    for x, m, (out, grad) in zip(inputs, (None, mask), expected):
        x = x.clone().requires_grad_()
        y = layer(x, m)
        y.square().mean().backward()
        assert torch.allclose(y, out, atol=atol) and torch.allclose(x.grad, grad, atol=atol / 10)


@pytest.mark.slow
@pytest.mark.parametrize("recompute", [False, True])
def test_compiled_mamba2_matches_eager_over_two_lengths(recompute: bool) -> None:
    """Also with ``recompute`` (its activation checkpoint inside the compiled layer)."""
    _mamba2_matches_eager_over_two_lengths("aot_eager", 1e-6, recompute)


@SLOW
def test_inductor_mamba2_matches_eager_over_two_lengths() -> None:
    _mamba2_matches_eager_over_two_lengths("inductor", 1e-5)


def test_a_compiled_mamba2_layer_is_one_graph_whatever_its_mask() -> None:
    """No graph break (and so no host sync on a GPU) from the mask's values: eager branches on them (all valid,
    right-padded or not), a compiled layer always takes the branch-free compaction (its outputs against eager:
    ``test_compiled_mamba2_matches_eager_over_two_lengths``)."""
    torch.manual_seed(0)
    layer = Mamba2(16, d_state=8, head_dim=8, chunk_size=4)
    x = torch.randn(3, 6, 16)
    for mask in (torch.ones(3, 6, dtype=torch.bool), torch.tensor([[True, False] * 3] * 3)):  # all valid, gaps
        explanation = torch._dynamo.explain(layer)(x, mask)
        assert explanation.graph_break_count == 0 and explanation.graph_count == 1, explanation.break_reasons
