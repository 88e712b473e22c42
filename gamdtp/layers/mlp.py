"""Small feed-forward primitives shared by the layers."""

from __future__ import annotations

from torch import Tensor, nn


class FeedForward(nn.Module):
    r"""The position-wise feed-forward block of a transformer layer (HPNet's attention FFN):

    .. math::
        \mathrm{FFN}(x) = W_2 \, \mathrm{dropout}(\mathrm{ReLU}(W_1 x + b_1)) + b_2

    with :math:`W_1 \in \mathbb{R}^{(m D) \times D}` and :math:`W_2 \in \mathbb{R}^{D \times (m D)}`.

    Args:
        dim: input and output width :math:`D`.
        multiplier: hidden width factor :math:`m` (4 in HPNet).
        dropout: dropout probability after the activation.

    Shapes:
        ``[..., D]`` -> ``[..., D]``.
    """

    def __init__(self, dim: int, multiplier: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(dim, multiplier * dim),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(multiplier * dim, dim),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform weights and zero biases."""
        for module in self.net:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)  # [..., D]
