"""The Graph Attention Mamba (GAM) layer of GAMDTP (eq. 5-8 of the paper)."""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor, nn

from gamdtp.layers.graph_attention import GraphAttention
from gamdtp.layers.mamba2 import Mamba2, Mamba2State
from gamdtp.layers.mlp import FeedForward

Fusion = Literal["gate", "attention", "mamba", "sum"]
Residual = Literal["paper", "single"]
Direction = Literal["forward", "bidirectional"]
Readout = Literal["each", "last"]
FUSIONS: tuple[str, ...] = ("gate", "attention", "mamba", "sum")


def sequences_from_ids(seq_id: Tensor, position: Tensor | None = None) -> Tensor:
    """Build the ``[num_sequences, length]`` order tensor of :class:`GAMLayer` from per-node ids.

    Args:
        seq_id: ``[N]`` integer (int64, or any integer dtype), the sequence of each node, or ``-1`` for
            a node in no sequence. Ids need not be contiguous. Float ids are refused (an id such as
            ``1.5`` has no sequence).
        position: ``[N]`` (any real dtype) sort key of each node inside its sequence, e.g. the time
            step or a distance rank; ties are broken by the node index. ``None``: the node index.

    Returns:
        ``[S, L]`` int64 node indices, one row per distinct id in ascending id order, each row in
        ascending ``position`` and right-padded with ``-1``; ``L`` is the longest sequence
        (``[0, 0]`` when no node has an id).
    """
    if seq_id.dim() != 1 or (position is not None and position.shape != seq_id.shape):
        raise ValueError(
            f"seq_id must be [N] and position [N], got {list(seq_id.shape)} and "
            f"{None if position is None else list(position.shape)}"
        )
    if seq_id.is_floating_point() or seq_id.is_complex() or seq_id.dtype == torch.bool:
        raise ValueError(
            f"seq_id must hold integer sequence ids (int64, -1 for no sequence), got {seq_id.dtype}: "
            "cast whole-number ids with seq_id.long()"
        )
    node = torch.nonzero(seq_id >= 0).flatten()  # [N'] ascending
    sid = seq_id[node]  # [N']
    if node.numel() == 0:
        return torch.empty(0, 0, dtype=torch.long, device=seq_id.device)
    if position is not None:
        order = torch.argsort(position[node], stable=True)  # ties keep the node order
        node, sid = node[order], sid[order]
    order = torch.argsort(sid, stable=True)
    node, sid = node[order], sid[order]  # [N'] by (sequence, position, node)
    counts = torch.unique_consecutive(sid, return_counts=True)[1]  # [S]
    start = torch.cumsum(counts, 0) - counts  # [S]
    row = torch.repeat_interleave(torch.arange(counts.numel(), device=node.device), counts)  # [N']
    col = torch.arange(node.numel(), device=node.device) - start[row]  # [N']
    sequences = torch.full((counts.numel(), int(counts.max())), -1, dtype=torch.long, device=node.device)
    sequences[row, col] = node
    return sequences  # [S, L]


def neighbourhood_sequences(edge_index: Tensor, distance: Tensor, num_nodes: int) -> Tensor:
    """One row per destination node: its sources in **descending** ``distance``, then the node itself.

    The rows of :class:`GAMLayer`'s ``sequence_readout="last"``: a causal scan along a row reaches the
    node last, after every neighbour it attends to, farthest first (ties keep the edge order).

    Args:
        edge_index: ``[2, E]`` int64 (row 0 source, row 1 destination, both in ``[0, num_nodes)``).
        distance: ``[E]`` the length of each edge.
        num_nodes: ``N``.

    Returns:
        ``[N, L]`` int64, ``L`` = the largest in-degree + 1, right-padded with ``-1``.
    """
    src, dst = edge_index
    by_distance = torch.argsort(distance, descending=True, stable=True)  # [E]
    order = by_distance[torch.argsort(dst[by_distance], stable=True)]  # [E] by (dst, -distance, edge)
    degree = torch.bincount(dst, minlength=num_nodes)  # [N]
    start = torch.cumsum(degree, 0) - degree  # [N]
    column = torch.arange(order.numel(), device=src.device) - start[dst[order]]  # [E]
    rows = torch.full((num_nodes, int(degree.max()) + 1 if num_nodes else 1), -1, dtype=torch.long, device=src.device)
    rows[dst[order], column] = src[order]
    nodes = torch.arange(num_nodes, device=src.device)  # [N]
    rows[nodes, degree] = nodes  # every row ends at its node
    return rows  # [N, L]


class GAMLayer(nn.Module):
    r"""Graph Attention Mamba layer: graph attention and a Mamba2 sequence model fused by a gate.

    For node features :math:`P` (the destinations), edge features :math:`E` and, in the bipartite
    case, source features :math:`S` (eq. 5-8 of the paper):

    .. math::
        P^M &= P + \mathrm{Mamba2}(\mathrm{LN}(P))
            && \text{along the sequences given by } \texttt{sequences}

        P^A &= P + \mathrm{GAT}\big(\mathrm{LN}_s(S) \text{ or } \mathrm{LN}(P),\ \mathrm{LN}(P),\
            \mathrm{LN}_e(E)\big)

        G &= \sigma\big(W_g (P^M + P^A) + b_g\big)

        P^G &= P + G \odot P^A + (1 - G) \odot P^M

    followed, when ``ffn=True``, by HPNet's feed-forward block :math:`P^G + \mathrm{FFN}(\mathrm{LN}_f(P^G))`
    (:class:`~gamdtp.layers.mlp.FeedForward`, 4x, ReLU, dropout). One LayerNorm :math:`\mathrm{LN}`
    feeds both branches (the paper's figure normalises the node features once); GAT is
    :class:`~gamdtp.layers.GraphAttention` (softmax over each destination's incoming edges, edge
    features in keys and values, output projection, dropout on the attention weights).

    Note that eq. 8 taken literally carries :math:`P` twice: :math:`P^G = 2P + G\odot\mathrm{GAT} +
    (1-G)\odot\mathrm{Mamba2}`. ``residual="single"`` (the default, for reuse in other models)
    removes the duplicate :math:`P`, so that stacked layers keep the scale of their input;
    ``residual="paper"`` keeps eq. 8 as written, which doubles the residual stream at every layer (the
    mean feature norm of a stack of four grows about 2x per layer, against about 1.2x with ``"single"``).
    GAMDTP itself builds its layers with :attr:`gamdtp.network.GAMDTPConfig.gam_residual`, which is
    ``"paper"`` unless a config sets ``gam_residual: single`` (the CPU recipes do), so the network, its
    configs and its checkpoints do not depend on this default.

    ``fusion`` selects the paper's ablations (``A = P^A - P``, ``M = P^M - P``):

    ==============  ===================================  ============================
    ``fusion``      ``residual="paper"``                 ``residual="single"``
    ==============  ===================================  ============================
    ``"gate"``      :math:`P + G P^A + (1-G) P^M`        :math:`P + G A + (1-G) M`
    ``"sum"``       :math:`P^A + P^M` (= :math:`P + P^A  :math:`P + A + M`
                    + P^M` less the duplicate :math:`P`)
    ``"attention"`` :math:`P^A` (the HPNet baseline)     :math:`P^A`
    ``"mamba"``     :math:`P^M`                          :math:`P^M`
    ==============  ===================================  ============================

    Only the branches a fusion uses are built: ``"attention"`` has no Mamba2, ``"mamba"`` no
    attention (it ignores ``edge_index`` and ``edge_attr``, and cannot be bipartite, where it would
    ignore the source nodes).

    Sequences for the Mamba branch: ``sequences`` is a ``[num_sequences, length]`` int64 tensor of
    destination-node indices, one row per sequence in scan order (causal: step ``l`` sees steps
    ``<= l``), padded with ``-1`` anywhere in a row (left, right or middle). Padding entries are
    skipped: a row behaves exactly like the compacted sequence of its valid entries. A node may appear
    at most once; nodes in no row (all nodes when ``sequences is None``) run through Mamba2 as
    length-1 sequences. Build it with :func:`sequences_from_ids` from a (sequence id, position) pair
    per node, or by index arithmetic when the layout is a grid.

    ``direction="bidirectional"`` (as bidirectional Mamba models do) scans every row forwards with one
    Mamba2 and backwards with a second one (own weights) and averages the two outputs, so that each
    entry reads the whole row, not only the entries before it.

    ``sequence_readout="last"`` reads each row as the *neighbourhood of one node*: the row lists
    context nodes and ends (last valid entry) at the node whose output it gives; a node may then appear
    in several rows (as context), but ends at most one. Nodes that end no row run as length-1
    sequences. Build such rows with :func:`neighbourhood_sequences`.

    Streaming (one frame at a time): ``return_mamba_state=True`` also returns the Mamba2 caches after
    the last valid entry of every row of ``sequences``, and ``mamba_state`` continues each row from
    such caches (rows of ``mamba_state`` match rows of ``sequences``; loose nodes always start from
    zero). A non-bipartite layer may take ``x_src``: source nodes of the *same* kind as ``x``
    (normalised by the same :math:`\mathrm{LN}`), for example the cached layer inputs of earlier
    frames followed by ``x`` itself, so that the new nodes attend to them exactly as in a full pass.

    Args:
        hidden_dim: width :math:`D` of the node features and of the output.
        num_heads: attention heads.
        edge_dim: width of the edge features (default ``hidden_dim``; ``0`` for a layer without edge
            features).
        dropout: dropout on the attention weights and inside the FFN.
        fusion: one of ``"gate"``, ``"attention"``, ``"mamba"``, ``"sum"`` (see the table).
        ffn: append the pre-norm feed-forward block.
        bipartite: attention from separate source nodes ``x_src`` (with their own LayerNorm) to the
            destinations ``x``; otherwise the nodes attend to each other (or to ``x_src`` of the same
            kind, see Streaming).
        src_dim: width of ``x_src`` in the bipartite case (default ``hidden_dim``).
        residual: ``"single"`` (default: one residual :math:`P`) or ``"paper"`` (eq. 8 literally, two),
            see above.
        direction: ``"forward"`` (causal scan) or ``"bidirectional"`` (see above).
        mamba_kwargs: keyword arguments of :class:`~gamdtp.layers.Mamba2` (``d_state``, ``head_dim``, ...).

    Shapes:
        - **input:** ``x`` ``[N_dst, D]``; ``edge_index`` ``[2, E]`` int64 (row 0 source, row 1
          destination index); ``sequences`` ``[S, L]`` int64 or ``None``; ``edge_attr`` ``[E, edge_dim]``;
          ``x_src`` ``[N_src, src_dim]``; ``x``, ``x_src`` and ``edge_attr`` in the dtype of the
          layer's parameters (float32 unless converted, e.g. ``layer.double()``; any dtype under
          ``torch.autocast``), a wrong shape or dtype being a ``ValueError`` naming the argument;
          ``mamba_state`` ``(conv [S, C, d_conv], ssm [S, H, P, N])``;
          ``group_size`` / ``grouped_source``: edges shared by groups of destination (and source)
          nodes, see :class:`~gamdtp.layers.GraphAttention` (``edge_index`` and ``edge_attr`` at
          group level).
        - **output:** ``[N_dst, D]``, and the Mamba2 caches of the ``S`` rows when
          ``return_mamba_state``.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int = 8,
        edge_dim: int | None = None,
        dropout: float = 0.1,
        fusion: Fusion = "gate",
        ffn: bool = True,
        bipartite: bool = False,
        src_dim: int | None = None,
        residual: Residual = "single",
        mamba_kwargs: dict[str, Any] | None = None,
        direction: Direction = "forward",
    ) -> None:
        super().__init__()
        if direction not in ("forward", "bidirectional"):
            raise ValueError(f"direction must be 'forward' or 'bidirectional', got {direction!r}")
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
        if residual not in ("paper", "single"):
            raise ValueError(f"residual must be 'paper' or 'single', got {residual!r}")
        if fusion == "mamba" and bipartite:
            raise ValueError("fusion='mamba' has no attention branch, so a bipartite layer would ignore x_src")
        self.hidden_dim = hidden_dim
        self.edge_dim = hidden_dim if edge_dim is None else edge_dim
        self.src_dim = hidden_dim if src_dim is None or not bipartite else src_dim
        self.fusion = fusion
        self.bipartite = bipartite
        self.residual = residual
        self.norm = nn.LayerNorm(hidden_dim)
        self.norm_src = nn.LayerNorm(hidden_dim if src_dim is None else src_dim) if bipartite else None
        self.norm_edge = None
        self.attention = None
        self.mamba = None
        self.mamba_backward = None
        self.direction = direction
        self.gate = None
        if fusion != "mamba":
            if self.edge_dim > 0:
                self.norm_edge = nn.LayerNorm(self.edge_dim)
            self.attention = GraphAttention(
                hidden_dim, num_heads, edge_dim=self.edge_dim or None, src_dim=src_dim, dropout=dropout
            )
        if fusion != "attention":
            self.mamba = Mamba2(hidden_dim, **(mamba_kwargs or {}))
            if direction == "bidirectional":
                self.mamba_backward = Mamba2(hidden_dim, **(mamba_kwargs or {}))
        if fusion == "gate":
            self.gate = nn.Linear(hidden_dim, hidden_dim)
        self.norm_ffn = nn.LayerNorm(hidden_dim) if ffn else None
        self.ffn = FeedForward(hidden_dim, dropout=dropout) if ffn else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Re-initialise every sub-module (LayerNorm (1, 0); xavier-uniform gate with zero bias)."""
        for module in (self.norm, self.norm_src, self.norm_edge, self.norm_ffn):
            if module is not None:
                module.reset_parameters()
        for module in (self.attention, self.mamba, self.mamba_backward, self.ffn):
            if module is not None:
                module.reset_parameters()
        if self.gate is not None:
            nn.init.xavier_uniform_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)

    def forward(
        self,
        x: Tensor,
        edge_index: Tensor,
        sequences: Tensor | SequenceLayout | None = None,
        edge_attr: Tensor | None = None,
        x_src: Tensor | None = None,
        mamba_state: Mamba2State | None = None,
        return_mamba_state: bool = False,
        group_size: int = 1,
        grouped_source: bool = False,
        sequence_readout: Readout = "each",
    ) -> Tensor | tuple[Tensor, Mamba2State]:
        """Fuse graph attention and Mamba2 for the destination nodes ``x``; see the class docstring."""
        if self.bipartite and x_src is None:
            raise ValueError("a bipartite GAMLayer needs x_src")
        if (mamba_state is not None or return_mamba_state) and (self.mamba is None or sequences is None):
            raise ValueError("mamba_state / return_mamba_state need a Mamba branch and sequences")
        if (mamba_state is not None or return_mamba_state) and (
            self.mamba_backward is not None or sequence_readout != "each"
        ):
            raise ValueError("streaming Mamba states need a forward scan with sequence_readout='each'")
        if sequence_readout not in ("each", "last"):
            raise ValueError(f"sequence_readout must be 'each' or 'last', got {sequence_readout!r}")
        if sequence_readout == "last" and self.mamba_backward is not None:
            raise ValueError("sequence_readout='last' reads a causal scan; it has no bidirectional form")
        self._check_inputs(x, edge_index, edge_attr, x_src)
        h = self.norm(x)  # [N, D] LN(P)
        p_attention = p_mamba = state = None
        if self.attention is not None:
            if edge_attr is not None and self.norm_edge is None:
                raise ValueError("edge_attr given to a GAMLayer built with edge_dim=0")
            norm_src = self.norm_src if self.bipartite else self.norm
            source = h if x_src is None else norm_src(x_src)  # [N_src, D_src]
            edges = None if edge_attr is None else self.norm_edge(edge_attr)  # [E, edge_dim] LN(E)
            p_attention = x + self.attention((source, h), edge_index, edges, group_size, grouped_source)  # [N, D] eq. 6
        if self.mamba is not None:
            if isinstance(sequences, SequenceLayout) and sequences.one_step and mamba_state is not None:
                mixed, state = self.mamba.step(h, mamba_state)  # [N, D]: each node one step from its row's caches
            elif mamba_state is not None or return_mamba_state:  # streaming, from / to the caches of the rows
                rows = sequences.sequences if isinstance(sequences, SequenceLayout) else sequences
                mixed, state = self._mamba_along(self.mamba, h, rows, mamba_state, return_mamba_state)  # [N, D]
            else:
                layout = sequences
                if not isinstance(layout, SequenceLayout):
                    layout = SequenceLayout(sequences, h.size(0), sequence_readout, h.device)
                elif layout.readout != sequence_readout:
                    raise ValueError(f"a SequenceLayout for readout {layout.readout!r} given with {sequence_readout!r}")
                mixed = layout.run(self.mamba, h)  # [N, D]
                if self.mamba_backward is not None:  # each row reversed
                    mixed = 0.5 * (mixed + layout.flipped().run(self.mamba_backward, h))
            p_mamba = x + mixed  # eq. 5
        out = self._fuse(x, p_attention, p_mamba)  # [N, D]
        if self.ffn is not None:
            out = out + self.ffn(self.norm_ffn(out))  # [N, D]
        if return_mamba_state:
            return out, state
        return out

    def _check_inputs(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor | None, x_src: Tensor | None) -> None:
        """A ``ValueError`` naming the argument, its expected shape and dtype, for inputs the layer cannot take."""
        dtype = self.norm.weight.dtype
        _check_features("x", x, "N", self.hidden_dim, "hidden_dim", dtype)
        if x_src is not None:
            name = "src_dim" if self.bipartite else "hidden_dim"
            _check_features("x_src", x_src, "N_src", self.src_dim, name, dtype)
        if self.attention is None:  # fusion="mamba" reads neither edge_index nor edge_attr
            return
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(f"edge_index must have shape [2, E], got {list(edge_index.shape)}")
        if edge_index.is_floating_point() or edge_index.dtype == torch.bool:
            raise ValueError(f"edge_index must be int64 node indices, got {edge_index.dtype}: cast it with .long()")
        if edge_attr is not None and self.norm_edge is not None:
            _check_features("edge_attr", edge_attr, "E", self.edge_dim, "edge_dim", dtype)
            torch._check_value(
                edge_attr.size(0) == edge_index.size(1),
                lambda: (
                    f"edge_attr has {edge_attr.size(0)} rows but edge_index has {edge_index.size(1)} edges: "
                    "give one row of edge features per edge (column) of edge_index"
                ),
            )

    def _fuse(self, x: Tensor, p_attention: Tensor | None, p_mamba: Tensor | None) -> Tensor:
        if p_mamba is None:
            return p_attention
        if p_attention is None:
            return p_mamba
        if self.gate is None:  # "sum": P + A + M
            fused = p_attention + p_mamba - x  # [N, D]
        else:
            g = torch.sigmoid(self.gate(p_mamba + p_attention))  # [N, D] eq. 7
            fused = g * p_attention + (1 - g) * p_mamba  # [N, D]
        return fused + x if self.residual == "paper" else fused  # eq. 8 keeps the second P

    def _mamba_along(
        self, mamba: Mamba2, h: Tensor, sequences: Tensor, state: Mamba2State | None, return_state: bool
    ) -> tuple[Tensor, Mamba2State | None]:
        """Streaming: ``mamba`` over the rows of ``sequences`` of node features ``h [N, D]`` from the caches
        ``state`` (zeros when ``None``) -> ``[N, D]`` and the caches of the rows when ``return_state``; nodes
        in no row run as length-1 sequences from zero caches."""
        num_nodes = h.size(0)
        _check_sequences(sequences, num_nodes)
        valid = sequences >= 0  # [S, L]
        members = sequences[valid]  # [N_seq]
        covered = torch.zeros(num_nodes, dtype=torch.bool, device=h.device)
        covered[members] = True
        singles = torch.nonzero(~covered).flatten()  # [N - N_seq]
        index, values = [], []
        if state is not None and return_state and sequences.size(1) == 1 and bool(valid.all()):
            y, state = mamba.step(h[members], state)  # one streaming step per row: [S, D]
            index.append(members)
            values.append(y)
        else:
            y = mamba(h[sequences.clamp(min=0)], mask=valid, initial_state=state, return_state=return_state)
            if return_state:
                y, state = y
            index.append(members)
            values.append(y[valid])  # [N_seq, D]
        if singles.numel():
            index.append(singles)
            values.append(mamba(h[singles].unsqueeze(1)).squeeze(1))  # [N - N_seq, D]
        out = torch.zeros_like(h).index_copy(0, torch.cat(index), torch.cat(values))  # [N, D]
        return out, state if return_state else None


class SequenceLayout:
    """How :class:`GAMLayer` runs Mamba2 along ``sequences`` over ``num_nodes`` nodes, computed once.

    The layout depends only on the sequences (not on the features), so a forward pass builds it once
    and passes it, instead of the ``[S, L]`` tensor, to every GAM layer (every repetition, both stages)
    that scans the same sequences: the checks, the length buckets and the index tensors are not
    recomputed per layer. :meth:`run` is then one ``index_select`` into each Mamba2 call and one
    ``index_select`` out of their outputs.

    Attributes:
        sequences: the ``[S, L]`` int64 rows as given (``-1`` padded), see :class:`GAMLayer`.
        num_nodes: ``N``.
        readout: ``"each"`` (every valid entry gets its row's output there) or ``"last"`` (each row's
            output at its last valid entry goes to that node), see :class:`GAMLayer`.
        calls: one ``(nodes, mask, shape)`` per Mamba2 call: ``shape = (S_b, L_b)``, ``nodes [S_b * L_b]``
            the node read at each step (row-major; padding reads node 0, whose value the scan skips),
            ``mask [S_b, L_b]`` the valid steps (``None`` when all are valid). The rows of a call are
            compacted (valid entries first, in order) and of similar length (:func:`_length_buckets`);
            nodes whose output no row gives run last, as length-1 sequences ``(N_s, 1)``.
        inverse: ``[N]`` int64, where each node's output lies in the concatenation of the calls'
            outputs flattened over ``(S_b, L_b)``.
        one_call: the rows run as one padded Mamba2 call (exportable, see :meth:`to_tensors`).
        one_step: every node is its own length-1 row in node order (:meth:`steps`).
    """

    def __init__(
        self,
        sequences: Tensor | None,
        num_nodes: int,
        readout: Readout = "each",
        device: torch.device | None = None,
        *,
        one_call: bool = False,
    ) -> None:
        if readout not in ("each", "last"):
            raise ValueError(f"sequence_readout must be 'each' or 'last', got {readout!r}")
        self.num_nodes, self.readout = num_nodes, readout
        if sequences is None:  # every node a length-1 sequence
            sequences = torch.zeros(0, 0, dtype=torch.long, device=device)
        device = sequences.device
        _check_sequences(sequences, num_nodes, unique=readout == "each")
        self.sequences = sequences
        self._flipped: SequenceLayout | None = None
        self.one_call = one_call
        self.one_step = False
        if one_call:
            sequences = _with_single_rows(sequences, num_nodes, readout)  # every node's output in a row
        calls: list[tuple[Tensor, Tensor | None, tuple[int, int]]] = []
        nodes_out, positions = [], []  # the node each output position gives, and that position
        offset = 0
        buckets = (
            _length_buckets(sequences, sequences >= 0, max_buckets=1 if one_call else 4) if sequences.numel() else []
        )
        for rows in buckets:  # [S_b, L_b] right-padded
            valid = rows >= 0  # [S_b, L_b]
            position = offset + torch.arange(rows.numel(), device=device).view(rows.shape)  # [S_b, L_b]
            if readout == "each":
                nodes_out.append(rows[valid])
                positions.append(position[valid])
            else:
                ends = torch.arange(rows.size(0), device=device)  # [S_b]
                last = valid.sum(dim=1) - 1  # [S_b]
                nodes_out.append(rows[ends, last])  # the node each row ends at
                positions.append(position[ends, last])
            calls.append(
                (rows.clamp(min=0).flatten(), valid if one_call or not bool(valid.all()) else None, tuple(rows.shape))
            )
            offset += rows.numel()
        ended = torch.cat(nodes_out) if nodes_out else torch.zeros(0, dtype=torch.long, device=device)
        if readout == "last" and ended.numel() and int(torch.bincount(ended, minlength=num_nodes).max()) > 1:
            raise ValueError("a node ends more than one row of sequences (sequence_readout='last')")
        singles = _uncovered(ended, num_nodes)  # [N_s] nodes whose output no row gives
        if singles.numel():
            calls.append((singles, None, (singles.numel(), 1)))
            nodes_out.append(singles)
            positions.append(offset + torch.arange(singles.numel(), device=device))
        if one_call and not calls:  # no node: one empty call, so that every one-call layout has exactly one
            calls.append(
                (
                    torch.zeros(0, dtype=torch.long, device=device),
                    torch.zeros(0, 1, dtype=torch.bool, device=device),
                    (0, 1),
                )
            )
        self.calls = tuple(calls)
        self.inverse = torch.zeros(num_nodes, dtype=torch.long, device=device)  # [N]
        if nodes_out:
            self.inverse[torch.cat(nodes_out)] = torch.cat(positions)

    def to_tensors(self) -> dict[str, Tensor]:
        """A one-call layout as plain tensors (:meth:`from_tensors` rebuilds it, e.g. inside an exported
        graph): ``sequences [S, L]``, ``nodes [S' * L']``, ``mask [S', L']``, ``inverse [N]``, and the
        same of :meth:`flipped` under ``flipped.*`` where it was built.

        A call of length ``L' = 1`` is given one more, masked step (``L' = 2``; the scan skips it, the
        outputs are the same), so that an exported graph never meets a length-1 scan, which its
        tracer assumes away."""
        if not self.one_call:
            raise ValueError("to_tensors needs a SequenceLayout built with one_call=True")
        ((nodes, mask, _),) = self.calls
        inverse = self.inverse
        if mask.size(1) == 1:
            nodes = torch.stack([nodes, torch.zeros_like(nodes)], dim=1).flatten()  # [S' * 2]
            mask = torch.cat([mask, torch.zeros_like(mask)], dim=1)  # [S', 2]
            inverse = inverse * 2  # position s * 1 -> s * 2
        tensors = {"sequences": self.sequences, "nodes": nodes, "mask": mask, "inverse": inverse}
        if self._flipped is not None:
            tensors.update({f"flipped.{name}": value for name, value in self._flipped.to_tensors().items()})
        return tensors

    @classmethod
    def steps(cls, num_nodes: int, device: torch.device | None = None) -> SequenceLayout:
        """Every node its own row of length one, in node order (``one_step``): a streaming frame along
        time, where :class:`GAMLayer` takes one :meth:`Mamba2.step` per node from its caches. Built with
        no data-dependent step (traceable, also for a symbolic ``num_nodes``)."""
        nodes = torch.arange(num_nodes, device=device)  # [N]
        layout = cls.__new__(cls)
        layout.sequences, layout.readout, layout.one_call, layout.one_step = nodes.view(-1, 1), "each", True, True
        layout.num_nodes, layout.calls, layout.inverse, layout._flipped = (
            num_nodes,
            ((nodes, None, (num_nodes, 1)),),
            nodes,
            None,
        )
        return layout

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], readout: Readout = "each") -> SequenceLayout:
        """The layout of :meth:`to_tensors`, with no check and no data-dependent step (traceable)."""
        layout = cls.__new__(cls)
        layout.sequences, layout.readout, layout.one_call, layout.one_step = tensors["sequences"], readout, True, False
        layout.num_nodes = tensors["inverse"].size(0)
        mask = tensors["mask"]
        layout.calls = ((tensors["nodes"], mask, (mask.size(0), mask.size(1))),)
        layout.inverse = tensors["inverse"]
        flipped = {name[len("flipped.") :]: value for name, value in tensors.items() if name.startswith("flipped.")}
        layout._flipped = cls.from_tensors(flipped, readout) if flipped else None
        return layout

    def run(self, mamba: Mamba2, h: Tensor) -> Tensor:
        """``mamba`` along the sequences of the node features ``h [N, D]`` -> ``[N, D]``."""
        if h.size(0) != self.num_nodes:
            raise ValueError(f"the SequenceLayout is for {self.num_nodes} nodes, got features of {h.size(0)}")
        if not self.calls:
            return torch.zeros_like(h)
        outputs = [
            mamba(h.index_select(0, nodes).view(*shape, h.size(-1)), mask=mask).flatten(0, 1)
            for nodes, mask, shape in self.calls
        ]  # [S_b * L_b, D] each
        flat = outputs[0] if len(outputs) == 1 else torch.cat(outputs)  # [sum S_b * L_b, D]
        return flat.index_select(0, self.inverse)  # [N, D]

    def flipped(self) -> SequenceLayout:
        """The layout of the same rows scanned backwards (``readout="each"``), built on first use."""
        if self._flipped is None:
            self._flipped = SequenceLayout(
                self.sequences.flip(1), self.num_nodes, self.readout, self.sequences.device, one_call=self.one_call
            )
        return self._flipped


def _with_single_rows(sequences: Tensor, num_nodes: int, readout: Readout) -> Tensor:
    """``sequences [S, L]`` with one more row ``[node, -1, ..]`` for every node whose output no row gives
    (``[S + N_s, max(L, 1)]``), so that one Mamba2 call covers every node."""
    valid = sequences >= 0  # [S, L]
    if readout == "each":
        ended = sequences[valid]
    else:
        has_entry = valid.any(dim=1)  # [S]
        last = (valid.long() * torch.arange(valid.size(1), device=valid.device)).argmax(dim=1)  # [S]
        ended = sequences[has_entry, last[has_entry]]
    singles = _uncovered(ended, num_nodes)  # [N_s]
    rows = torch.full((singles.numel(), max(sequences.size(1), 1)), -1, dtype=torch.long, device=sequences.device)
    rows[:, 0] = singles
    if sequences.size(1) == 0:
        return rows
    return torch.cat([sequences, rows])  # [S + N_s, L]


def _uncovered(ended: Tensor, num_nodes: int) -> Tensor:
    """The nodes ``0..num_nodes-1`` not in ``ended`` (the nodes whose output no row gives), ascending."""
    covered = torch.zeros(num_nodes, dtype=torch.bool, device=ended.device)
    covered[ended] = True
    return torch.nonzero(~covered).flatten()


def _length_buckets(sequences: Tensor, valid: Tensor, max_buckets: int = 4, min_saving: float = 0.125) -> list[Tensor]:
    """The rows of ``sequences [S, L]`` compacted (valid entries first, in order) and grouped by
    length, so that little padding is scanned: sorted by length, a new group starts where the
    length falls to half the group's longest, provided that this scans at least ``min_saving`` of the
    group's padded steps fewer (a Mamba2 call costs about as much as a hundred steps, so splitting
    off a few short rows is slower than scanning their padding), at most ``max_buckets`` groups;
    empty rows dropped. Each group is ``[S_b, L_b]`` with ``L_b`` its longest row. A compacted row is
    the same sequence for :class:`~gamdtp.layers.Mamba2` (it skips padding), and rows are
    independent, so the outputs equal those of one call over all rows."""
    lengths = valid.sum(dim=1)  # [S]
    if not bool((valid[:, 1:] <= valid[:, :-1]).all()):  # not right-padded: move valid entries first
        order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices  # [S, L]
        sequences = sequences.gather(1, order)
    by_length = torch.argsort(lengths, descending=True, stable=True)  # [S]
    sorted_lengths = [length for length in lengths[by_length].tolist() if length > 0]
    count = len(sorted_lengths)
    buckets, start = [], 0
    while start < count:
        longest = sorted_lengths[start]
        stop = start + 1
        while stop < count and len(buckets) < max_buckets - 1:
            shorter = 2 * sorted_lengths[stop] <= longest
            if shorter and (count - stop) * (longest - sorted_lengths[stop]) >= min_saving * (count - start) * longest:
                break
            stop += 1
        if len(buckets) == max_buckets - 1:
            stop = count
        buckets.append(sequences[by_length[start:stop], :longest])
        start = stop
    return buckets


def _check_features(name: str, value: Tensor, rows: str, width: int, width_name: str, dtype: torch.dtype) -> None:
    """``value`` must be ``[rows, width]`` in ``dtype`` (any floating dtype under ``torch.autocast``, which
    casts for the layers itself)."""
    if value.dim() != 2 or value.size(1) != width:
        raise ValueError(f"{name} must have shape [{rows}, {width}] ({width_name}={width}), got {list(value.shape)}")
    if value.dtype != dtype and not (value.is_floating_point() and torch.is_autocast_enabled(value.device.type)):
        raise ValueError(
            f"{name} is {value.dtype} but the GAMLayer's parameters are {dtype}: "
            f"pass {name}.to({dtype}) or convert the layer (e.g. layer.to({value.dtype}))"
        )


def _check_sequences(sequences: Tensor, num_nodes: int, unique: bool = True) -> None:
    if sequences.dim() != 2 or sequences.dtype != torch.long:
        raise ValueError(f"sequences must be an int64 [S, L] tensor, got {sequences.dtype} {list(sequences.shape)}")
    if sequences.numel() == 0:
        return
    if int(sequences.min()) < -1 or int(sequences.max()) >= num_nodes:
        raise ValueError(f"sequences hold indices outside [-1, {num_nodes}) (N = {num_nodes} nodes)")
    members = sequences[sequences >= 0]
    if unique and members.numel() and int(torch.bincount(members, minlength=num_nodes).max()) > 1:
        raise ValueError("a node appears more than once in sequences")
