"""The causal depthwise convolution of Mamba2 against ``F.conv1d`` (an independent implementation)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gamdtp.layers.causal_conv import causal_depthwise_conv1d


def _conv1d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.conv1d`` on the left-zero-padded, channels-first input: ``[B, L, C]`` -> ``[B, L, C]``."""
    taps = weight.shape[-1]
    padded = F.pad(x.transpose(1, 2), (taps - 1, 0))
    return F.conv1d(padded, weight.view(weight.shape[0], 1, taps), bias, groups=x.shape[-1]).transpose(1, 2)


@pytest.mark.parametrize("length", [1, 2, 3, 4, 5, 17])
@pytest.mark.parametrize("taps", [1, 2, 4])
@pytest.mark.parametrize("with_bias", [True, False])
def test_matches_conv1d_forward_and_backward_in_float64(length: int, taps: int, with_bias: bool) -> None:
    generator = torch.Generator().manual_seed(length * 10 + taps)
    x = torch.randn(3, length, 5, dtype=torch.float64, generator=generator, requires_grad=True)
    weight = torch.randn(5, taps, dtype=torch.float64, generator=generator, requires_grad=True)
    bias = torch.randn(5, dtype=torch.float64, generator=generator, requires_grad=True) if with_bias else None
    grad = torch.randn(3, length, 5, dtype=torch.float64, generator=generator)
    inputs = [t for t in (x, weight, bias) if t is not None]
    expected = _conv1d(x, weight, bias)
    expected_grads = torch.autograd.grad(expected, inputs, grad)
    got = causal_depthwise_conv1d(x, weight, bias)
    got_grads = torch.autograd.grad(got, inputs, grad)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    for g, e in zip(got_grads, expected_grads):
        torch.testing.assert_close(g, e, rtol=0, atol=1e-12)


def test_hand_computed_case() -> None:
    """y_t = b + w_0 x_{t-2} + w_1 x_{t-1} + w_2 x_t on x = 1, 2, 3, 4."""
    x = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1)
    y = causal_depthwise_conv1d(x, torch.tensor([[100.0, 10.0, 1.0]]), torch.tensor([0.5]))
    assert y.flatten().tolist() == [1.5, 12.5, 123.5, 234.5]


def test_gradcheck_on_a_strided_view() -> None:
    """The input is a column slice of a wider tensor (as Mamba2's split of the input projection)."""
    wide = torch.randn(2, 6, 9, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(4, 1, 4, dtype=torch.float64, requires_grad=True)  # nn.Conv1d's layout
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, k, b: causal_depthwise_conv1d(w[..., 3:7], k, b), (wide, weight, bias))


def test_bfloat16_input_gets_a_bfloat16_gradient() -> None:
    x = torch.randn(2, 5, 3, dtype=torch.bfloat16, requires_grad=True)
    weight = torch.randn(3, 4, requires_grad=True)
    causal_depthwise_conv1d(x, weight, torch.zeros(3)).sum().backward()
    assert x.grad is not None and x.grad.dtype == torch.bfloat16 and weight.grad is not None
    assert torch.isfinite(x.grad.float()).all()


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"x must be \[B, L, C\] and weight \[C, d\]"):
        causal_depthwise_conv1d(torch.zeros(2, 3, 4), torch.zeros(5, 4))
    with pytest.raises(ValueError, match="bias must be"):
        causal_depthwise_conv1d(torch.zeros(2, 3, 4), torch.zeros(4, 2), torch.zeros(3))
