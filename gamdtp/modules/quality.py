r"""Quality scoring mechanism (paper, section "Quality Scoring Mechanism", eq. 9 and Algorithm 1).

**Target.** For every supervised (agent ``n``, step ``t``) let :math:`d_p` and :math:`d_r` be the
prediction errors of the proposal and of the refinement (here: the average displacement over the
valid future steps of the winner-takes-all mode, the mode the regression losses train). Then

.. math::
    q_{t,n} = \frac{|d_p - d_r|}{|d_{max} - d_r| + \epsilon}.

Reading of Algorithm 1 (implemented literally): the loops run over steps ``t`` and, inside, over
agents ``n``; ``d_max`` is reset to 0 at the first agent of each step (``n == 1``), then updated as
``d_max = max(d_r, d_max)`` *before* ``q`` is computed. So ``d_max`` is the running maximum of the
refinement errors of agents ``1..n`` of the same step, in agent order, and ``|d_max - d_r| =
d_max - d_r``. Choices where the paper is silent: the running maximum restarts for every scenario of
a batch (``n == 1`` is the first agent of the scenario, so a batch gives the per-scene targets),
agents without a target at step ``t`` take no part (no ``d_r``: they neither read nor update
``d_max``), and the "``d_r is None``" reset is read as the start of the loop (already covered by
``n == 1``).

Consequence worth knowing: whenever an agent's ``d_r`` is the running maximum (always for the first
supervised agent of each step), the denominator is ``epsilon`` and ``q = |d_p - d_r| / epsilon``,
i.e. very large for a small epsilon. The L1 loss on ``q`` keeps bounded gradients, but its value is
dominated by those entries; ``max_target`` in :func:`quality_score_target` optionally clips the
target (off by default, to keep the paper's definition).

**Prediction.** :class:`QualityScore`: a pre-norm residual Mamba2 layer over the (detached) proposal
embeddings, run causally along time for each (agent, mode), and a two-layer MLP giving one score per
query ``(n, t, k)``; the loss reads the score of the winner-takes-all mode.

**Use at inference.** The paper states no rule. The network exposes the predicted score with its
outputs; :meth:`gamdtp.network.GAMDTPOutput.trajectories` (and :func:`gamdtp.prediction.output_predictions`) give the refined trajectories by
default and, given ``keep_proposal_below``, keeps the proposal for the modes whose predicted score
is below that threshold (a small score predicts that refinement changes the error little).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.utils import to_dense_batch

from gamdtp.layers.mamba2 import Mamba2
from gamdtp.modules.embeddings import TwoLayerMLP
from gamdtp.modules.mamba_block import run_along_sequences
from gamdtp.modules.memory import StreamMemory, run_mamba_streaming


def running_max_over_agents(values: Tensor, valid: Tensor, batch: Tensor) -> Tensor:
    """Running maximum of ``values [N, H]`` over the agents of each scenario, in row order.

    Invalid entries count as 0 (the reset value of ``d_max``), which never changes a running maximum
    of non-negative errors. ``batch [N]`` is the scenario of each agent. Returns ``[N, H]``.
    """
    order = torch.argsort(batch, stable=True)  # [N]
    masked = torch.where(valid, values, torch.zeros_like(values))[order]  # [N, H]
    dense, present = to_dense_batch(masked, batch[order], fill_value=0.0)  # [B, N_max, H], [B, N_max]
    running = torch.cummax(dense, dim=1).values[present]  # [N, H] in sorted order
    out = torch.empty_like(running)
    out[order] = running
    return out


def quality_score_target(
    d_p: Tensor, d_r: Tensor, valid: Tensor, batch: Tensor, eps: float = 1e-6, max_target: float | None = None
) -> Tensor:
    """Eq. 9 with Algorithm 1's running ``d_max``; see the module docstring. ``[N, H]`` (0 where invalid)."""
    d_max = torch.maximum(running_max_over_agents(d_r, valid, batch), d_r)  # [N, H]
    q = (d_p - d_r).abs() / ((d_max - d_r).abs() + eps)  # [N, H]
    if max_target is not None:
        q = q.clamp(max=max_target)
    return torch.where(valid, q, torch.zeros_like(q))


class QualityScore(nn.Module):
    """Predicted quality score ``q_hat [Q]`` from the proposal embeddings ``[Q, D]``.

    ``x = x + Mamba2(LN(x))`` along ``sequences`` (the causal time order), then ``MLP(D -> 1)``.
    """

    def __init__(self, hidden_dim: int, mamba_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden_dim)
        self.mamba = Mamba2(hidden_dim, **(mamba_kwargs or {}))
        self.mlp = TwoLayerMLP(hidden_dim, hidden_dim, 1)

    def forward(self, x: Tensor, sequences: Tensor, memory: StreamMemory | None = None) -> Tensor:
        """With a streaming ``memory`` (one frame), the Mamba2 layer steps from its cached states."""
        if memory is None:
            x = x + run_along_sequences(self.mamba, self.norm(x), sequences)  # [Q, D]
        else:
            x = x + run_mamba_streaming(self.mamba, self.norm(x), memory, "quality")  # [Q, D]
        return self.mlp(x).squeeze(-1)  # [Q]
