"""The Mamba2 layer: against a naive float64 implementation from its parameters, masks, streaming and dtypes."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gamdtp.layers.mamba2 import Mamba2
from gamdtp.layers.ssd import ssd_scan_reference

D_MODEL = 16


def make_layer(n_groups: int = 2, chunk_size: int = 8, dtype: torch.dtype = torch.float64) -> Mamba2:
    """d_inner 32, 4 heads of width 8, state size 6; D and norm weights randomised so that they matter."""
    layer = Mamba2(D_MODEL, d_state=6, head_dim=8, n_groups=n_groups, chunk_size=chunk_size).to(dtype)
    with torch.no_grad():
        layer.D.uniform_(0.5, 1.5)
        layer.norm.weight.uniform_(0.5, 1.5)
    return layer


def naive_forward(layer: Mamba2, u: torch.Tensor) -> torch.Tensor:
    """The Mamba2 equations written out from the parameters: explicit causal convolution taps, the sequential
    scan, D skip, per-group gated RMS norm."""
    d_inner, conv_dim, heads, groups, n = layer.d_inner, layer.conv_dim, layer.n_heads, layer.n_groups, layer.d_state
    batch, length, _ = u.shape
    projected = u @ layer.in_proj.weight.T  # [b, L, 2·d_inner + 2GN + H]
    z = projected[..., :d_inner]
    xbc = projected[..., d_inner : d_inner + conv_dim]
    delta = projected[..., d_inner + conv_dim :]
    weight = layer.conv1d.weight[:, 0]  # [conv_dim, d_conv]
    conv = torch.zeros_like(xbc) + layer.conv1d.bias
    for t in range(length):
        for k in range(layer.d_conv):
            source = t - (layer.d_conv - 1) + k
            if source >= 0:
                conv[:, t] = conv[:, t] + weight[:, k] * xbc[:, source]
    xbc = conv * torch.sigmoid(conv)
    x = xbc[..., :d_inner].reshape(batch, length, heads, layer.head_dim)
    B = xbc[..., d_inner : d_inner + groups * n].reshape(batch, length, groups, n)
    C = xbc[..., d_inner + groups * n :].reshape(batch, length, groups, n)
    dt = torch.log1p(torch.exp(delta + layer.dt_bias))
    A = -torch.exp(layer.A_log)
    y, _ = ssd_scan_reference(x, dt, A, B, C)
    y = (y + layer.D[:, None] * x).reshape(batch, length, d_inner)
    gated = (y * z * torch.sigmoid(z)).reshape(batch, length, groups, d_inner // groups)
    normed = gated / torch.sqrt((gated**2).mean(-1, keepdim=True) + layer.norm.eps)
    return (normed.reshape(batch, length, d_inner) * layer.norm.weight) @ layer.out_proj.weight.T


def run_steps(layer: Mamba2, u: torch.Tensor, state, mask: torch.Tensor | None = None):  # type: ignore[no-untyped-def]
    outputs = []
    for t in range(u.shape[1]):
        y_t, state = layer.step(u[:, t], state, None if mask is None else mask[:, t])
        outputs.append(y_t)
    return torch.stack(outputs, dim=1), state


def assert_states_close(state, expected, tol: float = 1e-12) -> None:  # type: ignore[no-untyped-def]
    for tensor, reference in zip(state, expected):
        torch.testing.assert_close(tensor, reference, rtol=tol, atol=tol)


def test_parameter_names_and_shapes_follow_mamba_ssm() -> None:
    layer = Mamba2(32, d_state=8, head_dim=16, n_groups=2)  # d_inner 64, 4 heads, conv_dim 64 + 2·2·8
    shapes = {name: tuple(p.shape) for name, p in layer.state_dict().items()}
    assert shapes == {
        "in_proj.weight": (2 * 64 + 2 * 2 * 8 + 4, 32),
        "conv1d.weight": (96, 1, 4),
        "conv1d.bias": (96,),
        "dt_bias": (4,),
        "A_log": (4,),
        "D": (4,),
        "norm.weight": (64,),
        "out_proj.weight": (32, 64),
    }
    assert all(getattr(p, "_no_weight_decay", False) for p in (layer.dt_bias, layer.A_log, layer.D))


def test_initialisation() -> None:
    layer = Mamba2(256, head_dim=8, dt_min=1e-3, dt_max=0.1)  # 64 heads
    dt = F.softplus(layer.dt_bias.detach())
    assert dt.min() >= 1e-3 * (1 - 1e-6) and dt.max() <= 0.1 * (1 + 1e-6)
    assert dt.log().std() > 0.5  # log-uniform over two decades, not constant
    A = -torch.exp(layer.A_log.detach())
    assert A.min() >= -16 and A.max() <= -1
    assert torch.all(layer.D == 1) and torch.all(layer.norm.weight == 1)


@pytest.mark.parametrize("n_groups", [1, 2])
@pytest.mark.parametrize("length", [1, 3, 21])
def test_forward_matches_naive_equations(n_groups: int, length: int) -> None:
    layer = make_layer(n_groups)
    u = torch.randn(3, length, D_MODEL, dtype=torch.float64)
    y = layer(u)
    assert y.dtype == torch.float64 and y.shape == u.shape
    torch.testing.assert_close(y, naive_forward(layer, u), rtol=1e-10, atol=1e-10)


def test_step_over_a_sequence_equals_forward() -> None:
    layer = make_layer()
    u = torch.randn(3, 23, D_MODEL, dtype=torch.float64)
    y, state = layer(u, return_state=True)
    y_steps, state_steps = run_steps(layer, u, layer.allocate_state(3))
    torch.testing.assert_close(y_steps, y, rtol=1e-12, atol=1e-12)
    assert_states_close(state_steps, state)


@pytest.mark.parametrize("prefill", [0, 2, 13])
def test_prefill_then_step_equals_forward(prefill: int) -> None:
    """Prefill shorter than the conv width (2) and longer than a chunk (13)."""
    layer = make_layer()
    u = torch.randn(2, 20, D_MODEL, dtype=torch.float64)
    y = layer(u)
    y_prefill, state = layer(u[:, :prefill], return_state=True)
    y_steps, _ = run_steps(layer, u[:, prefill:], state)
    torch.testing.assert_close(torch.cat([y_prefill, y_steps], dim=1), y, rtol=1e-12, atol=1e-12)


def test_forward_continues_from_initial_state() -> None:
    layer = make_layer()
    u = torch.randn(2, 30, D_MODEL, dtype=torch.float64)
    y, state = layer(u, return_state=True)
    y1, state1 = layer(u[:, :11], return_state=True)
    y2, state2 = layer(u[:, 11:], initial_state=state1, return_state=True)
    torch.testing.assert_close(torch.cat([y1, y2], dim=1), y, rtol=1e-12, atol=1e-12)
    assert_states_close(state2, state)


def padded_batch(length: int) -> torch.Tensor:
    """Rows: unpadded, left-, right-, middle-padded, mixed, and a row with a single valid step."""
    steps = torch.arange(length)
    return torch.stack(
        [
            torch.ones(length, dtype=torch.bool),
            steps >= 5,
            steps < length - 4,
            (steps < 6) | (steps >= 11),
            (steps >= 2) & (steps % 4 != 3) & (steps < length - 1),
            steps == length // 2,
        ]
    )


@pytest.mark.parametrize("with_initial_state", [False, True])
def test_padded_sequences_equal_unpadded(with_initial_state: bool) -> None:
    layer = make_layer()
    length = 19
    mask = padded_batch(length)
    batch = mask.shape[0]
    u = torch.randn(batch, length, D_MODEL, dtype=torch.float64)
    u[~mask] = 50.0  # finite garbage at padded steps must not leak
    initial = layer(torch.randn(batch, 5, D_MODEL, dtype=torch.float64), return_state=True)[1]
    initial_state = initial if with_initial_state else None
    y, state = layer(u, mask, initial_state=initial_state, return_state=True)
    assert torch.all(y[~mask] == 0)
    for row in range(batch):
        row_state = None if initial_state is None else tuple(s[row : row + 1] for s in initial_state)
        y_row, state_row = layer(u[row : row + 1, mask[row]], initial_state=row_state, return_state=True)
        torch.testing.assert_close(y[row, mask[row]], y_row[0], rtol=1e-12, atol=1e-12)
        assert_states_close((state[0][row], state[1][row]), (state_row[0][0], state_row[1][0]))


def test_masked_steps_equal_masked_forward() -> None:
    layer = make_layer()
    mask = padded_batch(17)
    u = torch.randn(mask.shape[0], 17, D_MODEL, dtype=torch.float64)
    y, state = layer(u, mask, return_state=True)
    y_steps, state_steps = run_steps(layer, u, layer.allocate_state(mask.shape[0]), mask)
    torch.testing.assert_close(y_steps, y, rtol=1e-12, atol=1e-12)
    assert_states_close(state_steps, state)


def test_padding_gets_no_gradient_and_parameter_gradients_equal_unpadded() -> None:
    layer = make_layer()
    mask = padded_batch(15)
    u = torch.randn(mask.shape[0], 15, D_MODEL, dtype=torch.float64, requires_grad=True)
    target = torch.randn(mask.shape[0], 15, D_MODEL, dtype=torch.float64)
    (layer(u, mask) * target).sum().backward()
    assert torch.all(u.grad[~mask] == 0)
    padded_grads = {name: p.grad.clone() for name, p in layer.named_parameters()}
    layer.zero_grad()
    for row in range(mask.shape[0]):
        (layer(u[row : row + 1, mask[row]].detach()) * target[row : row + 1, mask[row]]).sum().backward()
    for name, p in layer.named_parameters():
        torch.testing.assert_close(padded_grads[name], p.grad, rtol=1e-10, atol=1e-10, msg=name)


def test_float32_layer_close_to_float64() -> None:
    layer64 = make_layer(chunk_size=16)
    layer32 = make_layer(chunk_size=16, dtype=torch.float32)
    layer32.load_state_dict(layer64.state_dict())
    u = torch.randn(4, 40, D_MODEL, dtype=torch.float64)
    y64, y32 = layer64(u), layer32(u.float())
    assert y32.dtype == torch.float32
    assert (y32.double() - y64).abs().max() <= 1e-4 * y64.abs().max()


def test_large_dt_times_A_gives_finite_gradients() -> None:
    layer = make_layer(dtype=torch.float32)
    with torch.no_grad():
        layer.dt_bias.fill_(30.0)  # Δ ≈ 30, A down to -16: ΔA ≈ -480 per step
        layer.A_log.fill_(torch.tensor(16.0).log().item())
    u = torch.randn(3, 40, D_MODEL, requires_grad=True)
    layer(u, padded_batch(40)[:3]).pow(2).sum().backward()
    grads = [u.grad, *(p.grad for p in layer.parameters())]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="head_dim"):
        Mamba2(24, head_dim=32)
    with pytest.raises(ValueError, match="n_groups"):
        Mamba2(32, head_dim=16, n_groups=3)
    layer = make_layer()
    with pytest.raises(ValueError, match="x must be"):
        layer(torch.randn(2, 5, D_MODEL + 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="mask must be bool"):
        layer(torch.randn(2, 5, D_MODEL, dtype=torch.float64), torch.ones(2, 4, dtype=torch.bool))


def _saved_bytes(fn) -> tuple[torch.Tensor, int]:  # type: ignore[no-untyped-def]
    """``fn()`` and the bytes autograd keeps for its backward (tensors packed by saved_tensors_hooks)."""
    total = [0]

    def pack(t: torch.Tensor) -> torch.Tensor:
        total[0] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, total[0]


@pytest.mark.parametrize("chunk_size", [4, 64])
def test_recompute_gives_the_same_outputs_and_gradients_and_keeps_less(chunk_size: int) -> None:
    """recompute=True (activation checkpointing between the projections) changes neither outputs nor
    gradients, on padded rows of every layout and with several chunks, and keeps under half the bytes."""
    layer = make_layer(chunk_size=chunk_size)
    recomputed = Mamba2(D_MODEL, d_state=6, head_dim=8, n_groups=2, chunk_size=chunk_size, recompute=True).double()
    recomputed.load_state_dict(layer.state_dict())
    mask = padded_batch(19)
    u = torch.randn(mask.shape[0], 19, D_MODEL, dtype=torch.float64, requires_grad=True)
    target = torch.randn(mask.shape[0], 19, D_MODEL, dtype=torch.float64)
    results = []
    for module in (layer, recomputed):
        y, kept = _saved_bytes(lambda module=module: module(u, mask))
        grads = torch.autograd.grad((y * target).sum(), [u, *module.parameters()])
        results.append((y, kept, grads))
    (y, kept, grads), (y_r, kept_r, grads_r) = results
    assert torch.equal(y_r, y)
    for g, g_r in zip(grads, grads_r):
        torch.testing.assert_close(g_r, g, rtol=1e-12, atol=1e-12)
    assert kept_r < 0.5 * kept, (kept_r, kept)


def test_recompute_leaves_streaming_and_inference_alone() -> None:
    layer = make_layer()
    recomputed = Mamba2(D_MODEL, d_state=6, head_dim=8, n_groups=2, chunk_size=8, recompute=True).double()
    recomputed.load_state_dict(layer.state_dict())
    u = torch.randn(3, 9, D_MODEL, dtype=torch.float64)
    y, state = layer(u, return_state=True)
    y_r, state_r = recomputed(u, return_state=True)
    torch.testing.assert_close(y_r, y, rtol=0, atol=0)
    assert_states_close(state_r, state, tol=0)
    with torch.no_grad():
        torch.testing.assert_close(recomputed(u), layer(u), rtol=0, atol=0)
    assert "recompute=True" in repr(recomputed) and "recompute" not in repr(layer)
