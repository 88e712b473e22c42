r"""Causal depthwise 1-D convolution along time, channels last (the short convolution of Mamba2).

For an input :math:`x \in \mathbb{R}^{B \times L \times C}`, a kernel :math:`w \in \mathbb{R}^{C \times d}` and a
bias :math:`b \in \mathbb{R}^{C}`:

.. math::
    y_{t,c} = b_c + \sum_{i=0}^{d-1} w_{c,i}\, x_{t-(d-1-i),c}, \qquad x_{t,c} = 0 \text{ for } t < 0,

which is ``F.conv1d(F.pad(x.transpose(1, 2), (d - 1, 0)), w.unsqueeze(1), b, groups=C).transpose(1, 2)``.

:func:`causal_depthwise_conv1d` computes it as ``d`` shifted multiply-adds on the ``[B, L, C]`` layout the
input projection produces, with a hand-written backward of the same form: no transposes, no padded copy, and
none of the slow generic depthwise-convolution backward of the CPU backends (the largest single operator of a
GAMDTP training step before; see ``benchmarks/bench_conv.py``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["causal_depthwise_conv1d"]


class _CausalDepthwiseConv1d(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        length, taps = x.shape[1], weight.shape[1]
        y = x * weight[:, taps - 1]  # shift 0, [B, L, C]
        if bias is not None:
            y += bias
        for shift in range(1, min(taps, length)):
            y[:, shift:].addcmul_(x[:, : length - shift], weight[:, taps - 1 - shift])  # y_t += w x_{t-shift}
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return y

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        length, taps = x.shape[1], weight.shape[1]
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = grad * weight[:, taps - 1]  # [B, L, C]
            for shift in range(1, min(taps, length)):
                grad_x[:, : length - shift].addcmul_(grad[:, shift:], weight[:, taps - 1 - shift])
            grad_x = grad_x.to(x.dtype)
        if ctx.needs_input_grad[1]:
            grad_w = weight.new_zeros(weight.shape)  # [C, d]; taps reaching before the sequence stay 0
            for shift in range(min(taps, length)):
                grad_w[:, taps - 1 - shift] = (grad[:, shift:] * x[:, : length - shift]).sum((0, 1))  # [C]
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum((0, 1))
        return grad_x, grad_w, grad_b


def causal_depthwise_conv1d(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """``x [B, L, C]``, ``weight [C, d]`` (or ``nn.Conv1d``'s ``[C, 1, d]``), ``bias [C]`` -> ``[B, L, C]``.

    Tap ``d - 1`` multiplies the current step, tap ``0`` the step ``d - 1`` earlier; steps before the
    sequence are zeros (to continue a sequence, prepend its last ``d - 1`` inputs and drop their outputs).
    """
    if weight.dim() == 3:
        weight = weight.squeeze(1)
    if x.dim() != 3 or weight.dim() != 2 or weight.shape[0] != x.shape[-1]:
        raise ValueError(
            f"causal_depthwise_conv1d: x must be [B, L, C] and weight [C, d], got {tuple(x.shape)} "
            f"and {tuple(weight.shape)}"
        )
    if bias is not None and bias.shape != (x.shape[-1],):
        raise ValueError(f"causal_depthwise_conv1d: bias must be [{x.shape[-1]}], got {tuple(bias.shape)}")
    if torch.compiler.is_exporting():  # no loop bounded by the length: a graph for every length
        return _shifted_sum(x, weight, bias)
    return _CausalDepthwiseConv1d.apply(x, weight, bias)


def _shifted_sum(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """The same sum over the taps on the input zero-padded by ``d - 1`` steps in front (any length)."""
    length, taps = x.shape[1], weight.shape[1]
    padded = torch.nn.functional.pad(x, (0, 0, taps - 1, 0))  # [B, d - 1 + L, C]
    y = padded[:, taps - 1 :] * weight[:, taps - 1]  # shift 0, [B, L, C]
    for tap in range(taps - 1):
        y = y + padded[:, tap : tap + length] * weight[:, tap]  # w_tap x_{t - (d - 1 - tap)}
    return y if bias is None else y + bias
