"""Mamba2 layers run along node sequences of a flat node tensor (the backbone's final Mamba block)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from gamdtp.layers.mamba2 import Mamba2
from gamdtp.modules.memory import StreamMemory, run_mamba_streaming


def run_along_sequences(layer: nn.Module, x: Tensor, sequences: Tensor) -> Tensor:
    """Apply a sequence layer ``[S, L, D] -> [S, L, D]`` to the nodes of ``x [Q, D]`` in ``sequences``.

    ``sequences [S, L]`` holds node indices with ``-1`` padding (passed to the layer as its mask).
    Returns ``[Q, D]``; nodes listed in no sequence get zeros.
    """
    mask = sequences >= 0  # [S, L]
    y = layer(x[sequences.clamp(min=0)], mask)  # [S, L, D]
    out = torch.zeros_like(x)  # [Q, D]
    out[sequences[mask]] = y[mask].to(out.dtype)
    return out


class MambaBlock(nn.Module):
    r"""``num_layers`` pre-norm residual Mamba2 layers along ``sequences``: :math:`x \leftarrow x + \mathrm{Mamba}(\mathrm{LN}(x))`.

    The paper puts "a Mamba block at the end of the three modules"; its Table 3 ablates "1, 3 or 5
    Mamba layers", which this module reads as the depth of that block (``num_layers = 0`` gives the
    identity, for an attention-only backbone). Along the time axis the block is causal.

    Shapes: ``x [Q, D]``, ``sequences [S, L]`` (``-1`` padded) -> ``[Q, D]``.
    """

    def __init__(self, hidden_dim: int, num_layers: int = 1, mamba_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(hidden_dim) for _ in range(num_layers))
        self.layers = nn.ModuleList(Mamba2(hidden_dim, **(mamba_kwargs or {})) for _ in range(num_layers))

    def forward(self, x: Tensor, sequences: Tensor, memory: StreamMemory | None = None) -> Tensor:
        """With a streaming ``memory`` (one frame), each layer takes one step from its cached states."""
        for i, (norm, layer) in enumerate(zip(self.norms, self.layers)):
            if memory is None:
                x = x + run_along_sequences(layer, norm(x), sequences)  # [Q, D]
            else:
                x = x + run_mamba_streaming(layer, norm(x), memory, f"mamba_block.layer{i}")  # [Q, D]
        return x
