"""The Mamba2 state-space scan (SSD, "state-space duality"), in pure PyTorch.

Every head :math:`h` carries a state :math:`\\mathbf{h}_t \\in \\mathbb{R}^{P \\times N}` updated by the scalar-decay
recurrence

.. math::
    \\mathbf{h}_t = \\exp(\\Delta_t A)\\, \\mathbf{h}_{t-1} + \\Delta_t\\, \\mathbf{x}_t \\mathbf{B}_t^\\top,
    \\qquad \\mathbf{y}_t = \\mathbf{h}_t \\mathbf{C}_t,

with :math:`\\Delta_t > 0`, :math:`A < 0`, :math:`\\mathbf{x}_t \\in \\mathbb{R}^P` and
:math:`\\mathbf{B}_t, \\mathbf{C}_t \\in \\mathbb{R}^N` shared by the ``heads // groups`` heads of a group (no
:math:`D` skip term here: :class:`~gamdtp.layers.mamba2.Mamba2` adds it).

:func:`ssd_scan` evaluates it chunk by chunk (the "chunk-recurrent" SSD, the fastest form on CPU, see
``docs`` / the reference notes): inside a chunk of length :math:`Q` it uses the quadratic "attention" form, and only
one carried state crosses chunk boundaries. :func:`ssd_step` is one step of the recurrence (streaming inference) and
:func:`ssd_scan_reference` the naive sequential loop used by the tests and the benchmark. :func:`ssd_scan_quadratic`
is the same scan as one chunk, with no Python loop over the length (the form an exported graph holds,
valid for any length).

A later backend (for example ``mamba-ssm``'s fused GPU kernels) plugs in by replacing :func:`ssd_scan` alone:
:class:`~gamdtp.layers.mamba2.Mamba2` calls nothing else for the sequence scan.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cast", "compute_dtype", "ssd_scan", "ssd_scan_quadratic", "ssd_scan_reference", "ssd_step"]


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """fp32 for half precision and fp32 inputs, fp64 for fp64 inputs (never downcast); plain Python, so that a
    traced graph holds no node for it."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def cast(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` in ``dtype``: ``x`` itself where it already is, so that a traced graph holds no cast for it."""
    return x if x.dtype == dtype else x.to(dtype)


def _log_decay_cutoff(dtype: torch.dtype) -> float:
    """The smallest log-decay kept: ``exp`` of anything lower would be within a factor e^10 of the smallest
    normal number, and products of it would fall into the denormal range (slow on CPUs)."""
    return math.log(torch.finfo(dtype).tiny) + 10.0  # fp32: -77.3, fp64: -698.4


def _flushed_exp(log_decay: Tensor, cutoff: float) -> Tensor:
    """``exp(log_decay)`` with arguments below ``cutoff`` flushed to 0 (see :func:`_log_decay_cutoff`)."""
    return log_decay.masked_fill(log_decay < cutoff, float("-inf")).exp()


def _check_inputs(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    initial_state: Tensor | None,
    mask: Tensor | None,
) -> None:
    """Raise a ``ValueError`` naming the first argument whose shape does not fit the others."""
    if x.dim() != 4:
        raise ValueError(f"ssd_scan: x must be [batch, length, heads, head_dim], got shape {tuple(x.shape)}")
    batch, length, heads, head_dim = x.shape
    if dt.shape != (batch, length, heads):
        raise ValueError(f"ssd_scan: dt must be {(batch, length, heads)} (like x), got {tuple(dt.shape)}")
    if A.shape != (heads,):
        raise ValueError(f"ssd_scan: A must be ({heads},), got {tuple(A.shape)}")
    if B.dim() != 4 or B.shape[:2] != (batch, length):
        raise ValueError(f"ssd_scan: B must be [{batch}, {length}, groups, d_state], got {tuple(B.shape)}")
    if C.shape != B.shape:
        raise ValueError(f"ssd_scan: C must have the shape of B {tuple(B.shape)}, got {tuple(C.shape)}")
    groups, d_state = B.shape[2:]
    if groups == 0 or heads % groups != 0:
        raise ValueError(f"ssd_scan: heads ({heads}) must be a multiple of groups ({groups})")
    state_shape = (batch, heads, head_dim, d_state)
    if initial_state is not None and initial_state.shape != state_shape:
        raise ValueError(f"ssd_scan: initial_state must be {state_shape}, got {tuple(initial_state.shape)}")
    if mask is not None and (mask.shape != (batch, length) or mask.dtype != torch.bool):
        raise ValueError(
            f"ssd_scan: mask must be a bool tensor of shape {(batch, length)}, got {mask.dtype} {tuple(mask.shape)}"
        )


def ssd_scan(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    *,
    chunk_size: int = 64,
    initial_state: Tensor | None = None,
    mask: Tensor | None = None,
    return_final_state: bool = True,
) -> tuple[Tensor, Tensor | None]:
    r"""Chunked SSD scan of :math:`\mathbf{h}_t = e^{\Delta_t A}\mathbf{h}_{t-1} + \Delta_t\mathbf{x}_t
    \mathbf{B}_t^\top`, :math:`\mathbf{y}_t = \mathbf{h}_t\mathbf{C}_t`.

    With the log-decay :math:`a_t = \Delta_t A \le 0`, the scaled input :math:`\tilde{\mathbf{x}}_t = \Delta_t
    \mathbf{x}_t` and, inside a chunk :math:`[t_0, t_0 + Q)`, the cumulative log-decay
    :math:`s_l = \sum_{k=t_0}^{l} a_k` and the carried state :math:`\mathbf{h}_{t_0-1}`:

    1. diagonal block (intra-chunk, quadratic form), with the segment sum
       :math:`\mathrm{seg}_{ls} = s_l - s_s` for :math:`l \ge s` and :math:`-\infty` above the diagonal:
       :math:`\mathbf{Y}^{\mathrm{diag}} = (e^{\mathrm{seg}} \circ \mathbf{C}\mathbf{B}^\top)\,\tilde{\mathbf{X}}`;
    2. state to output: :math:`\mathbf{y}^{\mathrm{off}}_l = e^{s_l}\, \mathbf{h}_{t_0-1}\mathbf{C}_l`;
    3. chunk state and inter-chunk recurrence:
       :math:`\mathbf{h}_{t_0+Q-1} = e^{s_{\mathrm{last}}}\,\mathbf{h}_{t_0-1}
       + \sum_s e^{s_{\mathrm{last}} - s_s}\, \tilde{\mathbf{x}}_s \mathbf{B}_s^\top`.

    The segment sums are differences of cumulative sums *within one chunk* (bounded by :math:`Q` steps), computed
    in at least fp32. Before ``exp`` they are clamped to at most 0 (as the fused kernels do; the upper triangle is
    zeroed in :math:`\mathbf{C}\mathbf{B}^\top` instead), so large :math:`|\Delta A|` can neither overflow nor
    produce ``0 * inf = NaN`` gradients. Log-decays below :math:`\log\epsilon` (:math:`-77` in fp32, :math:`-698`
    in fp64, i.e. decays :math:`< 3 \cdot 10^{-34}`) are set to :math:`-\infty`, a decay of exactly 0: this keeps
    the products out of the denormal range, where CPU arithmetic is several times slower. The last chunk may be
    shorter than ``chunk_size`` (no padding). The final state is only computed when asked for.

    Masking: at a step with ``mask == False``, :math:`\Delta_t` is set to 0, i.e. :math:`e^{\Delta_t A} = 1` and
    no input is added, so the state is carried unchanged, and the output there is set to exactly 0. Hence a
    padded sequence gives, at its valid steps, the outputs of the compacted sequence of valid steps, whatever the
    padding layout (left, right or holes). Inputs at invalid steps may hold any *finite* values.

    Args:
        x: inputs, ``[batch, length, heads, head_dim]``.
        dt: step sizes :math:`\Delta`, positive, ``[batch, length, heads]``.
        A: decay rates, negative, ``[heads]``.
        B: input projections, ``[batch, length, groups, d_state]``, ``heads % groups == 0``; head ``h`` uses
            group ``h // (heads // groups)``.
        C: output projections, same shape as ``B``.
        chunk_size: chunk length :math:`Q` (64 is the CPU sweet spot for ``d_state = head_dim = 64``).
        initial_state: :math:`\mathbf{h}_{-1}`, ``[batch, heads, head_dim, d_state]`` (zeros when ``None``).
        mask: valid steps, bool ``[batch, length]`` (all valid when ``None``).
        return_final_state: also return :math:`\mathbf{h}_{L-1}` (costs extra time; off in training).

    Returns:
        ``(y, final_state)``: ``y`` ``[batch, length, heads, head_dim]`` in the dtype of ``x``; ``final_state``
        ``[batch, heads, head_dim, d_state]`` in the compute dtype (fp32, or fp64 for fp64 inputs), or ``None``
        when ``return_final_state`` is ``False``.
    """
    if chunk_size < 1:
        raise ValueError(f"ssd_scan: chunk_size must be >= 1, got {chunk_size}")
    return _scan(x, dt, A, B, C, chunk_size, initial_state, mask, return_final_state)


def _scan(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    chunk_size: int | None,
    initial_state: Tensor | None,
    mask: Tensor | None,
    return_final_state: bool,
) -> tuple[Tensor, Tensor | None]:
    """The scan of :func:`ssd_scan` in chunks of ``chunk_size``, or as one chunk when it is ``None``."""
    _check_inputs(x, dt, A, B, C, initial_state, mask)
    batch, length, heads, head_dim = x.shape
    groups, d_state = B.shape[2:]
    rep = heads // groups  # heads per group
    cdtype = compute_dtype(x.dtype)

    dt = cast(dt, cdtype)  # [b, L, H]
    if mask is not None:
        dt = dt * mask.unsqueeze(-1).to(cdtype)  # Δ_t = 0 at invalid steps: decay 1, no input
    a = (dt * cast(A, cdtype)).view(batch, length, groups, rep).permute(0, 2, 3, 1)  # a_t = Δ_t A, [b, G, R, L]
    x_dt = (cast(x, cdtype) * dt.unsqueeze(-1)).view(batch, length, groups, rep, head_dim)  # x̃_t = Δ_t x_t
    x_dt = x_dt.permute(0, 2, 3, 1, 4).contiguous()  # [b, G, R, L, P]
    B = cast(B, cdtype).transpose(1, 2)  # [b, G, L, N]
    C = cast(C, cdtype).transpose(1, 2)  # [b, G, L, N]
    state = None
    if initial_state is not None:
        state = cast(initial_state, cdtype).reshape(batch, groups, rep, head_dim, d_state)  # [b, G, R, P, N]

    cutoff = _log_decay_cutoff(cdtype)
    chunk = length if chunk_size is None else chunk_size
    causal = torch.ones(chunk, chunk, dtype=torch.bool, device=x.device).tril()  # [Q, Q]
    ys: list[Tensor] = []
    if length == 0:
        chunks = []
    elif chunk_size is None:  # one chunk, no split: no shape here depends on the length's value
        chunks = [(x_dt, a, B, C)]
    else:  # split (not slicing) so that the backward joins the chunk gradients with one cat
        chunks = list(
            zip(x_dt.split(chunk_size, 3), a.split(chunk_size, -1), B.split(chunk_size, 2), C.split(chunk_size, 2))
        )
    for index, (x_c, a_c, B_c, C_c) in enumerate(chunks):  # [b, G, R, q, P], [b, G, R, q], [b, G, q, N] x 2
        q = x_c.shape[3]
        s = a_c.cumsum(-1)  # s_l = Σ_{k≤l} a_k, [b, G, R, q]
        # 1. diagonal block: Y = (exp(seg) ∘ C Bᵀ) X̃ with seg_ls = s_l − s_s, and C Bᵀ zero above the diagonal
        seg = s.unsqueeze(-1) - s.unsqueeze(-2)  # [b, G, R, q, q]
        seg = F.threshold_(seg.clamp_(max=0.0), cutoff, float("-inf"))  # ≤ 0 (no overflow), −inf below the cutoff
        decay = seg.exp_()  # the upper triangle is zeroed through the scores
        scores = (C_c @ B_c.transpose(-1, -2)).masked_fill_(~causal[:q, :q], 0.0)  # C_l · B_s (l ≥ s), [b, G, q, q]
        y = (decay * scores.unsqueeze(2)) @ x_c  # [b, G, R, q, P]
        if state is not None:
            # 2. state to output: y_l += h_{t0−1} (exp(s_l) C_l)
            C_w = C_c.unsqueeze(2) * _flushed_exp(s, cutoff).unsqueeze(-1)  # [b, G, R, q, N]
            y = y + C_w @ state.transpose(-1, -2)  # [b, G, R, q, P]
        ys.append(y.permute(0, 3, 1, 2, 4))  # [b, q, G, R, P]
        if index < len(chunks) - 1 or return_final_state:
            # 3. chunk state: h_end = exp(s_last) h_{t0−1} + Σ_s exp(s_last − s_s) x̃_s B_sᵀ
            B_w = B_c.unsqueeze(2) * _flushed_exp(s[..., -1:] - s, cutoff).unsqueeze(-1)  # [b, G, R, q, N]
            chunk_state = x_c.transpose(-1, -2) @ B_w  # Σ_s x̃_s (exp(s_last − s_s) B_s)ᵀ, [b, G, R, P, N]
            if state is None:
                state = chunk_state
            else:
                state = state * _flushed_exp(s[..., -1], cutoff)[..., None, None] + chunk_state  # [b, G, R, P, N]

    if ys:
        y = torch.cat(ys, dim=1).view(batch, length, heads, head_dim)  # [b, L, H, P]
    else:
        y = x_dt.new_zeros(batch, length, heads, head_dim)
    if mask is not None:
        y = y.masked_fill(~mask[:, :, None, None], 0.0)  # outputs at invalid steps are exactly 0
    final_state = None
    if return_final_state:
        if state is None:
            state = x_dt.new_zeros(batch, groups, rep, head_dim, d_state)
        final_state = state.reshape(batch, heads, head_dim, d_state).to(cdtype)  # [b, H, P, N] (bf16 under autocast)
    return cast(y, x.dtype), final_state


def ssd_scan_quadratic(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    *,
    chunk_size: int = 64,
    initial_state: Tensor | None = None,
    mask: Tensor | None = None,
    return_final_state: bool = True,
) -> tuple[Tensor, Tensor | None]:
    r""":func:`ssd_scan` with the whole sequence as one chunk (``chunk_size`` is accepted and ignored): steps 1-3
    of :func:`ssd_scan` once, over ``[L, L]`` blocks, with :math:`s_l = \sum_{k \le l} a_k` over the whole row.

    No shape depends on the values and there is no loop over the length, so a graph traced once
    (``torch.export``) holds for every length; it costs :math:`O(L^2)` per row, against :math:`O(LQ)` for
    :func:`ssd_scan`: the same where :math:`L \le Q` (one chunk), more for the agent sequences of crowded scenes.
    Same arguments, masking and results as :func:`ssd_scan` (to rounding)."""
    return _scan(x, dt, A, B, C, None, initial_state, mask, return_final_state)


def ssd_step(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    state: Tensor,
    mask: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    r"""One step of the recurrence: :math:`\mathbf{h} \leftarrow e^{\Delta A}\mathbf{h} + \Delta\,\mathbf{x}
    \mathbf{B}^\top`, :math:`\mathbf{y} = \mathbf{h}\mathbf{C}`.

    Where ``mask`` is ``False`` the state is kept and the output is 0 (as in :func:`ssd_scan`).

    Args:
        x: ``[batch, heads, head_dim]``.
        dt: ``[batch, heads]``, positive.
        A: ``[heads]``, negative.
        B: ``[batch, groups, d_state]``.
        C: ``[batch, groups, d_state]``.
        state: ``[batch, heads, head_dim, d_state]``.
        mask: bool ``[batch]`` or ``None``.

    Returns:
        ``(y, new_state)``: ``y`` ``[batch, heads, head_dim]`` in the dtype of ``x``, ``new_state`` like ``state``
        in the compute dtype.
    """
    heads, groups = x.shape[1], B.shape[1]
    cdtype = compute_dtype(x.dtype)
    dt = cast(dt, cdtype)  # [b, H]
    B_h = cast(B, cdtype).repeat_interleave(heads // groups, dim=1)  # B of each head, [b, H, N]
    C_h = cast(C, cdtype).repeat_interleave(heads // groups, dim=1)  # [b, H, N]
    decay = torch.exp(dt * cast(A, cdtype))  # exp(Δ A), [b, H]
    x_dt = dt.unsqueeze(-1) * cast(x, cdtype)  # Δ x, [b, H, P]
    new_state = torch.addcmul(decay[:, :, None, None] * cast(state, cdtype), x_dt.unsqueeze(-1), B_h.unsqueeze(-2))
    if mask is not None:
        new_state = torch.where(mask[:, None, None, None], new_state, cast(state, cdtype))
    y = (new_state @ C_h.unsqueeze(-1)).squeeze(-1)  # h C, [b, H, P]
    if mask is not None:
        y = y.masked_fill(~mask[:, None, None], 0.0)
    return cast(y, x.dtype), new_state


def ssd_scan_reference(
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    *,
    chunk_size: int = 64,
    initial_state: Tensor | None = None,
    mask: Tensor | None = None,
    return_final_state: bool = True,
) -> tuple[Tensor, Tensor | None]:
    """The same contract as :func:`ssd_scan`, computed by the naive sequential loop over time with
    :func:`ssd_step` (``chunk_size`` is accepted and ignored). For tests and benchmarks: slow, and its autograd
    graph keeps one state per step."""
    _check_inputs(x, dt, A, B, C, initial_state, mask)
    batch, length, heads, head_dim = x.shape
    cdtype = compute_dtype(x.dtype)
    state = x.new_zeros(batch, heads, head_dim, B.shape[-1], dtype=cdtype)  # [b, H, P, N]
    if initial_state is not None:
        state = initial_state.to(cdtype)
    ys = []
    for t in range(length):
        mask_t = None if mask is None else mask[:, t]
        y_t, state = ssd_step(x[:, t], dt[:, t], A, B[:, t], C[:, t], state, mask_t)  # [b, H, P]
        ys.append(y_t)
    y = torch.stack(ys, dim=1) if ys else x.new_zeros(x.shape)  # [b, L, H, P]
    return y, (state if return_final_state else None)
