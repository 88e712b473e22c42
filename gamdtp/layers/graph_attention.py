"""Multi-head graph attention over sparse edges (the GAT branch of the GAM layer)."""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import softmax


class GraphAttention(MessagePassing):
    r"""Multi-head scaled dot-product attention of each destination node over its incoming edges.

    For an edge :math:`j \to i` with optional edge features :math:`e_{ij}` and heads
    :math:`h = 1..H` of width :math:`C = D / H`:

    .. math::
        q_i^h = W_q^h x_i, \qquad
        k_{ij}^h = W_k^h x_j + W_{ek}^h e_{ij}, \qquad
        v_{ij}^h = W_v^h x_j + W_{ev}^h e_{ij}

        \alpha_{ij}^h = \operatorname{softmax}_{j \in \mathcal{N}(i)}
            \left( \frac{\langle q_i^h, k_{ij}^h \rangle}{\sqrt{C}} \right)

        \mathrm{out}_i = W_o \, \big\Vert_{h=1}^{H} \sum_{j \in \mathcal{N}(i)}
            \operatorname{dropout}(\alpha_{ij}^h) \, v_{ij}^h

    Edges shared by groups of destinations (``group_size = G > 1``): the destinations come in
    consecutive groups of ``G`` nodes (node ``g * G + m`` is member ``m`` of group ``g``, e.g. the
    ``K`` mode queries of one agent-step pair) and ``edge_index`` row 1 indexes *groups*: an edge
    ``j -> g`` with features :math:`e` stands for the ``G`` edges ``j -> g * G + m`` with the same
    :math:`e`, and, with ``grouped_source``, sources in groups too (``j * G + m -> g * G + m``, same
    member ``m``). The result is exactly that of the ``G``-times larger edge set, but edge features
    are normalised and projected once per group edge instead of once per member.

    Edge features enter keys and values as in HPNet's attention layer. The softmax runs over the
    incoming edges of each destination only (``torch_geometric.utils.softmax``); no self-loops are
    added, so a destination attends to itself only if ``edge_index`` holds the edge ``i -> i``. A
    destination with no incoming edge gets an all-zero output (also after :math:`W_o`, which has no
    bias for exactly this reason).

    Choices (documented deviations from HPNet's ``GraphAttention``): this layer is only the
    attention operator. It applies no LayerNorm, no residual and no feed-forward block (the
    :class:`~gamdtp.layers.GAMLayer` around it does), and it *has* an output projection
    :math:`W_o` so that heads can mix before being added to the residual stream (HPNet writes head
    ``h`` straight into channels ``h*C..(h+1)*C``). Dropout (HPNet's convention) is applied to the
    attention coefficients during training.

    Args:
        hidden_dim: width :math:`D` of the destination features, of the queries/keys/values and of
            the output. Must be divisible by ``num_heads``.
        num_heads: number of heads :math:`H`.
        edge_dim: width of the edge features, or ``None`` for a layer without edge features.
        src_dim: width of the source features in the bipartite case (default ``hidden_dim``).
        dropout: dropout probability on the attention coefficients.

    Shapes:
        - **input:** node features ``x`` ``[N, D]`` or a bipartite pair ``(x_src [N_src, D_src],
          x_dst [N_dst, D])``; ``edge_index`` ``[2, E]`` int64 with row 0 the source index and row 1
          the destination index (PyG's ``source_to_target`` flow); ``edge_attr`` ``[E, edge_dim]``.
          With ``group_size = G``: ``N_dst`` divisible by ``G``, ``edge_index`` row 1 in
          ``[0, N_dst / G)`` (and row 0 in ``[0, N_src / G)`` with ``grouped_source``).
        - **output:** ``[N_dst, D]`` (``[N, D]`` when ``x`` is a single tensor).
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int = 8,
        edge_dim: int | None = None,
        src_dim: int | None = None,
        dropout: float = 0.0,
    ) -> None:
        super().__init__(aggr="sum", node_dim=0)
        if hidden_dim % num_heads != 0:
            raise ValueError(f"hidden_dim={hidden_dim} is not divisible by num_heads={num_heads}")
        self.hidden_dim = hidden_dim
        self.num_heads = num_heads
        self.head_dim = hidden_dim // num_heads
        self.edge_dim = edge_dim
        self.src_dim = hidden_dim if src_dim is None else src_dim
        self.dropout = dropout
        self.to_q = nn.Linear(hidden_dim, hidden_dim)
        self.to_k = nn.Linear(self.src_dim, hidden_dim)
        self.to_v = nn.Linear(self.src_dim, hidden_dim)
        if edge_dim is None:
            self.to_k_edge = None
            self.to_v_edge = None
        else:
            self.to_k_edge = nn.Linear(edge_dim, hidden_dim, bias=False)
            self.to_v_edge = nn.Linear(edge_dim, hidden_dim, bias=False)
        self.to_out = nn.Linear(hidden_dim, hidden_dim, bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform weights and zero biases (the HiVT/QCNet/HPNet initialisation)."""
        super().reset_parameters()
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(
        self,
        x: Tensor | tuple[Tensor, Tensor],
        edge_index: Tensor,
        edge_attr: Tensor | None = None,
        group_size: int = 1,
        grouped_source: bool = False,
    ) -> Tensor:
        """Attend from every destination over its incoming edges; see the class docstring."""
        x_src, x_dst = (x, x) if isinstance(x, Tensor) else x
        if (edge_attr is None) != (self.edge_dim is None):
            raise ValueError(
                "edge_attr must be given exactly when the layer was built with edge_dim "
                f"(edge_dim={self.edge_dim}, edge_attr {'missing' if edge_attr is None else 'given'})"
            )
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(f"edge_index must have shape [2, E], got {list(edge_index.shape)}")
        groups = [("x_dst", x_dst)] + ([("x_src", x_src)] if grouped_source else [])
        for name, nodes in groups:
            if group_size < 1 or nodes.size(0) % group_size:
                raise ValueError(f"{name} has {nodes.size(0)} nodes, not a multiple of group_size={group_size}")
        src_group = group_size if grouped_source else 1
        q = self.to_q(x_dst).view(-1, group_size, self.num_heads, self.head_dim)  # [N_dst / G, G, H, C]
        k = self.to_k(x_src).view(-1, src_group, self.num_heads, self.head_dim)  # [N_src / G', G', H, C]
        v = self.to_v(x_src).view(-1, src_group, self.num_heads, self.head_dim)  # [N_src / G', G', H, C]
        out = self.propagate(
            edge_index, q=q, k=k, v=v, edge_attr=edge_attr, size=(k.size(0), q.size(0))
        )  # [N_dst / G, G, H, C]
        return self.to_out(out.reshape(-1, self.hidden_dim))  # [N_dst, D]

    def message(
        self,
        q_i: Tensor,
        k_j: Tensor,
        v_j: Tensor,
        edge_attr: Tensor | None,
        index: Tensor,
        ptr: Tensor | None,
        size_i: int | None,
    ) -> Tensor:
        if edge_attr is not None:
            shape = (-1, 1, self.num_heads, self.head_dim)
            k_j = k_j + self.to_k_edge(edge_attr).view(shape)  # [E, G', H, C], shared by the G members
            v_j = v_j + self.to_v_edge(edge_attr).view(shape)  # [E, G', H, C]
        score = (q_i * k_j).sum(dim=-1) / math.sqrt(self.head_dim)  # [E, G, H]
        alpha = softmax(score, index, ptr, size_i)  # [E, G, H]
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)  # [E, G, H]
        return v_j * alpha.unsqueeze(-1)  # [E, G, H, C]

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.hidden_dim}, num_heads={self.num_heads}, "
            f"edge_dim={self.edge_dim}, src_dim={self.src_dim})"
        )
