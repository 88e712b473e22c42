"""The GAMDTP backbone: N_rep x [Agent GAM -> Historical Prediction GAM -> Mode GAM] + Mamba block.

Each GAM layer (eq. 5-8) fuses graph attention over one edge family with a Mamba2 branch that runs
along that family's axis:

============================  ===========================================  ==========================================
module                        attention edges (same stage's query poses)    Mamba order
============================  ===========================================  ==========================================
Agent GAM                     (n', t, k) -> (n, t, k), n' != n, within      ``agent_order``: agents of one (scene, t, k)
                              ``agent_radius``                              by distance to the focal agent, or each
                                                                            query's neighbourhood
Historical Prediction GAM     (n, t', k) -> (n, t, k), 0 < t - t' <= W      steps of one (n, k), ascending (causal)
Mode GAM                      (n, t, k') -> (n, t, k), k' != k              ``mode_order``: modes of one (n, t)
============================  ===========================================  ==========================================

The orders are listed in :data:`gamdtp.modules.edges.ORDERS`.

After the ``N_rep`` repetitions the :class:`~gamdtp.modules.mamba_block.MambaBlock` runs along the
time axis (causal), so every query depends only on states at or before its own step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from gamdtp.layers.gam import GAMLayer, SequenceLayout
from gamdtp.modules.mamba_block import MambaBlock
from gamdtp.modules.memory import StreamMemory


@dataclass
class Relation:
    """One edge family of the backbone: edges ``[2, E]``, their embeddings ``[E, D]``, a Mamba order
    (its :class:`~gamdtp.layers.gam.SequenceLayout`, or ``None``: every query a length-1 sequence).

    With ``group_size = K > 1`` the edges are shared by the ``K`` mode queries of each pair (row 1
    indexes pairs, and row 0 too when ``grouped_source``); see :class:`~gamdtp.layers.GraphAttention`.
    ``readout="last"``: ``sequences`` are neighbourhoods, one per query, each ending at its query
    (see :class:`~gamdtp.layers.GAMLayer`).
    """

    edge_index: Tensor
    edge_attr: Tensor
    sequences: SequenceLayout | None
    group_size: int = 1
    grouped_source: bool = False
    readout: str = "each"

    def attend(
        self, layer: GAMLayer, x: Tensor, memory: StreamMemory | None = None, key: str = "", **kwargs: Any
    ) -> Tensor:
        """``layer(x)`` over this relation (``kwargs``: further :class:`GAMLayer` arguments). With a
        streaming ``memory``, the layer's Mamba branch continues from the cached states of ``key``."""
        if memory is not None and layer.mamba is not None:
            kwargs["mamba_state"] = memory.mamba_state(key, layer.mamba, x)
            kwargs["return_mamba_state"] = True
        out = layer(
            x,
            self.edge_index,
            sequences=self.sequences,
            edge_attr=self.edge_attr,
            group_size=self.group_size,
            grouped_source=self.grouped_source,
            sequence_readout=self.readout,
            **kwargs,
        )
        if kwargs.get("return_mamba_state"):
            out, state = out
            memory.set_mamba_state(key, state)
        return out


@dataclass
class BackboneGraphs:
    agent: Relation
    historical: Relation
    mode: Relation


class GAMBackbone(nn.Module):
    """Factorised GAM attention over the prediction queries ``[Q, D] -> [Q, D]``."""

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        num_rep: int,
        fusion: str,
        dropout: float,
        num_mamba_layers: int,
        mamba_kwargs: dict[str, Any] | None = None,
        residual: str = "paper",
        agent_order: str = "forward",
        mode_order: str = "forward",
    ) -> None:
        super().__init__()

        def layers(order: str = "forward") -> nn.ModuleList:
            return nn.ModuleList(
                GAMLayer(
                    hidden_dim,
                    num_heads,
                    edge_dim=hidden_dim,
                    dropout=dropout,
                    fusion=fusion,
                    mamba_kwargs=mamba_kwargs,
                    residual=residual,
                    direction="bidirectional" if order == "bidirectional" else "forward",
                )
                for _ in range(num_rep)
            )

        self.agent_layers = layers(agent_order)
        self.historical_layers = layers()  # along time: causal
        self.mode_layers = layers(mode_order)
        self.mamba_block = MambaBlock(hidden_dim, num_mamba_layers, mamba_kwargs)

    def forward(self, x: Tensor, graphs: BackboneGraphs, memory: StreamMemory | None = None) -> Tensor:
        """``x [Q, D]`` query embeddings -> ``[Q, D]``.

        Streaming (``memory``, one frame): the historical layers read the cached inputs of the
        earlier frames as their sources (``graphs.historical`` indexes those followed by ``x``) and
        every Mamba2 along time continues from its cached states.
        """
        layers = zip(self.agent_layers, self.historical_layers, self.mode_layers)
        for i, (agent, historical, mode) in enumerate(layers):
            x = graphs.agent.attend(agent, x)  # [Q, D]
            key = f"historical.layer{i}"
            x_src = None if memory is None else memory.with_history(key, x)  # [Q_earlier + Q, D]
            x = graphs.historical.attend(historical, x, memory, key, x_src=x_src)  # [Q, D]
            x = graphs.mode.attend(mode, x)  # [Q, D]
        return self.mamba_block(x, graphs.historical.sequences.sequences, memory)  # [Q, D] along time
