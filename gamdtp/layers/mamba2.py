"""The Mamba2 layer (Dao & Gu, 2024) in pure PyTorch, with padding masks and streaming inference.

Parameter names and shapes follow ``mamba_ssm.modules.mamba2.Mamba2`` (``in_proj``, ``conv1d``, ``dt_bias``,
``A_log``, ``D``, ``norm.weight``, ``out_proj``; no ``d_ssm`` MLP part, no biases in the projections), so a state
dict maps one to one.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gamdtp.layers.causal_conv import causal_depthwise_conv1d
from gamdtp.layers.ssd import cast, compute_dtype, ssd_step
from gamdtp.layers.ssd_backends import ssd_scan_auto

__all__ = ["GatedRMSNorm", "Mamba2", "Mamba2State"]

Mamba2State = tuple[Tensor, Tensor]
"""``(conv_state [batch, conv_dim, d_conv], ssm_state [batch, heads, head_dim, d_state])``."""


class GatedRMSNorm(nn.Module):
    r"""Gated RMS normalisation, ``norm(y * silu(z))`` applied per group of ``group_size`` channels:

    .. math::
        \mathbf{u} = \mathbf{y} \odot \mathrm{silu}(\mathbf{z}), \qquad
        \mathrm{out}_g = \frac{\mathbf{u}_g}{\sqrt{\mathrm{mean}(\mathbf{u}_g^2) + \epsilon}} \odot \mathbf{w}_g.

    Computed in at least fp32 (fp64 inputs stay fp64); returns the dtype of ``y``.

    Args:
        dim: number of channels.
        group_size: channels per normalisation group (``dim`` when ``None``); must divide ``dim``.
        eps: :math:`\epsilon`.
    """

    def __init__(self, dim: int, group_size: int | None = None, eps: float = 1e-5) -> None:
        super().__init__()
        group_size = dim if group_size is None else group_size
        if dim % group_size != 0:
            raise ValueError(f"GatedRMSNorm: group_size ({group_size}) must divide dim ({dim})")
        self.dim = dim
        self.group_size = group_size
        self.eps = eps
        self.weight = nn.Parameter(torch.empty(dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.ones_(self.weight)

    def forward(self, y: Tensor, z: Tensor) -> Tensor:
        """``y``, ``z``: ``[..., dim]`` -> ``[..., dim]``."""
        cdtype = compute_dtype(y.dtype)
        u = cast(y, cdtype) * F.silu(cast(z, cdtype))  # [..., dim]
        u = u.unflatten(-1, (self.dim // self.group_size, self.group_size))  # [..., groups, group_size]
        u = u * torch.rsqrt(u.pow(2).mean(dim=-1, keepdim=True) + self.eps)
        return cast(u.flatten(-2) * cast(self.weight, cdtype), y.dtype)  # [..., dim]


class Mamba2(nn.Module):
    r"""Mamba2 mixer: a gated, input-dependent state-space layer over sequences.

    For an input :math:`\mathbf{u} \in \mathbb{R}^{L \times d}` (``d_inner = expand * d_model``,
    :math:`H` = ``d_inner // head_dim`` heads of width :math:`P`, :math:`G` groups, state size :math:`N`):

    .. math::
        [\mathbf{z}, \mathbf{xBC}, \boldsymbol{\delta}] &= \mathbf{u} W_{\mathrm{in}},\\
        [\mathbf{x}, \mathbf{B}, \mathbf{C}] &= \mathrm{silu}(\mathrm{conv1d}_{\mathrm{causal}}(\mathbf{xBC})),\\
        \Delta &= \mathrm{softplus}(\boldsymbol{\delta} + \mathbf{b}_\Delta), \qquad A = -\exp(A_{\log}),\\
        \mathbf{y} &= \mathrm{SSD}(\mathbf{x}, \Delta, A, \mathbf{B}, \mathbf{C}) + D\,\mathbf{x},\\
        \mathrm{out} &= \mathrm{GatedRMSNorm}(\mathbf{y}, \mathbf{z})\, W_{\mathrm{out}},

    with the depthwise causal convolution of width ``d_conv`` over x, B and C only, and SSD the scan of
    :func:`~gamdtp.layers.ssd.ssd_scan` (:math:`\mathbf{h}_t = e^{\Delta_t A}\mathbf{h}_{t-1} + \Delta_t
    \mathbf{x}_t\mathbf{B}_t^\top`, :math:`\mathbf{y}_t = \mathbf{h}_t\mathbf{C}_t`). Here ``W_in`` is ``in_proj``
    with output order ``[z, x, B, C, dt]``.

    Padding (``mask``): invalid steps are *skipped*. The layer behaves exactly as if it ran on the compacted
    sequence of valid steps (valid steps are stably moved to the front of each row, which is a no-op for
    right-padded masks, and the outputs are moved back), so a left-, right- or middle-padded sequence gives the
    same outputs at its valid steps as the unpadded one; the outputs at invalid steps are exactly 0, and inputs
    there may hold any finite values. :meth:`step` skips invalid steps the same way (both caches are kept).

    Streaming: :meth:`allocate_state` gives zero caches, ``forward(..., initial_state=..., return_state=True)``
    continues from / returns the caches (prefill), and :meth:`step` advances them by one step; a prefill followed
    by steps equals one full forward.

    dt, A and the scan run in fp32 (fp64 when the module is fp64: nothing is downcast).

    Memory (``recompute=True``): a training forward keeps, for the backward, only the input, the
    input projection and the normalised output (activation checkpointing of everything between the
    two projections, :func:`torch.utils.checkpoint.checkpoint`): the convolution, the scan and the
    norm run a second time in the backward, which costs their forward time once more and spares
    their intermediates (the scan's ``[L, L]`` decay blocks per head among them). Outputs and
    gradients are the same; streaming and no-grad calls are unaffected.

    Args:
        d_model: input and output width.
        d_state: :math:`N`, SSM state size per head.
        d_conv: causal convolution width.
        expand: ``d_inner = expand * d_model``.
        head_dim: :math:`P`; ``d_inner`` must be a multiple of it.
        n_groups: :math:`G`, number of B/C groups; must divide the number of heads.
        chunk_size: SSD chunk length.
        dt_min, dt_max: range of the log-uniform initial :math:`\Delta` (through ``dt_bias``).
        dt_init_floor: lower clamp of the initial :math:`\Delta`.
        A_init_range: range of the uniform initial :math:`-A`.
        norm_eps: epsilon of the gated RMSNorm (groups of ``d_inner // n_groups`` channels).
        recompute: recompute the layer's inside in the backward instead of keeping it (see Memory).

    Shapes:
        - forward: ``x [batch, length, d_model]``, ``mask [batch, length]`` bool -> ``[batch, length, d_model]``
        - step: ``x_t [batch, d_model]``, ``mask_t [batch]`` bool -> ``[batch, d_model]``
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        d_conv: int = 4,
        expand: int = 2,
        head_dim: int = 64,
        n_groups: int = 1,
        chunk_size: int = 64,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        A_init_range: tuple[float, float] = (1, 16),
        norm_eps: float = 1e-5,
        recompute: bool = False,
    ) -> None:
        super().__init__()
        d_inner = expand * d_model
        if d_inner % head_dim != 0:
            raise ValueError(f"Mamba2: d_inner = expand * d_model = {d_inner} is not a multiple of head_dim {head_dim}")
        n_heads = d_inner // head_dim
        if n_heads % n_groups != 0:
            raise ValueError(f"Mamba2: the number of heads ({n_heads}) is not a multiple of n_groups ({n_groups})")
        if not 0 < dt_min <= dt_max:
            raise ValueError(f"Mamba2: need 0 < dt_min <= dt_max, got dt_min={dt_min}, dt_max={dt_max}")
        if not 0 < A_init_range[0] <= A_init_range[1]:
            raise ValueError(f"Mamba2: A_init_range must be positive and ordered, got {A_init_range}")
        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.d_inner = d_inner
        self.head_dim = head_dim
        self.n_heads = n_heads
        self.n_groups = n_groups
        self.chunk_size = chunk_size
        self.recompute = recompute
        self.dt_min, self.dt_max, self.dt_init_floor = dt_min, dt_max, dt_init_floor
        self.A_init_range = A_init_range
        self.conv_dim = d_inner + 2 * n_groups * d_state

        self.in_proj = nn.Linear(d_model, 2 * d_inner + 2 * n_groups * d_state + n_heads, bias=False)
        self.conv1d = nn.Conv1d(
            self.conv_dim, self.conv_dim, kernel_size=d_conv, groups=self.conv_dim, padding=d_conv - 1, bias=True
        )
        self.dt_bias = nn.Parameter(torch.empty(n_heads))
        self.A_log = nn.Parameter(torch.empty(n_heads))
        self.D = nn.Parameter(torch.empty(n_heads))
        for parameter in (self.dt_bias, self.A_log, self.D):
            parameter._no_weight_decay = True  # type: ignore[attr-defined]  # the mamba_ssm convention
        self.norm = GatedRMSNorm(d_inner, group_size=d_inner // n_groups, eps=norm_eps)
        self.out_proj = nn.Linear(d_inner, d_model, bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Linear and conv layers: PyTorch defaults; ``softplus(dt_bias)`` log-uniform in ``[dt_min, dt_max]``
        (clamped below at ``dt_init_floor``); ``-A`` uniform in ``A_init_range``; ``D = 1``; norm weight 1."""
        self.in_proj.reset_parameters()
        self.conv1d.reset_parameters()
        self.out_proj.reset_parameters()
        self.norm.reset_parameters()
        with torch.no_grad():
            log_min, log_max = math.log(self.dt_min), math.log(self.dt_max)
            dt = torch.exp(torch.rand(self.n_heads) * (log_max - log_min) + log_min).clamp(min=self.dt_init_floor)
            self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus: softplus(dt_bias) = dt
            self.A_log.copy_(torch.empty(self.n_heads).uniform_(*self.A_init_range).log())
            self.D.fill_(1.0)

    def allocate_state(
        self, batch: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> Mamba2State:
        """Zero caches for ``batch`` sequences: ``conv_state [batch, conv_dim, d_conv]`` (the last ``d_conv``
        pre-convolution x/B/C inputs) and ``ssm_state [batch, heads, head_dim, d_state]`` (in at least fp32)."""
        weight = self.in_proj.weight
        device = weight.device if device is None else device
        dtype = weight.dtype if dtype is None else dtype
        conv_state = torch.zeros(batch, self.conv_dim, self.d_conv, device=device, dtype=dtype)
        ssm_state = torch.zeros(
            batch,
            self.n_heads,
            self.head_dim,
            self.d_state,
            device=device,
            dtype=torch.promote_types(dtype, torch.float32),
        )
        return conv_state, ssm_state

    def forward(
        self,
        x: Tensor,
        mask: Tensor | None = None,
        initial_state: Mamba2State | None = None,
        return_state: bool = False,
    ) -> Tensor | tuple[Tensor, Mamba2State]:
        """Run the layer over whole sequences.

        Args:
            x: ``[batch, length, d_model]``.
            mask: valid steps, bool ``[batch, length]`` (all valid when ``None``); invalid steps are skipped.
            initial_state: caches to continue from (as returned by :meth:`allocate_state`, a previous forward
                with ``return_state=True`` or :meth:`step`); zero caches when ``None``.
            return_state: also return the caches after the last valid step of each row.

        Returns:
            ``[batch, length, d_model]`` (exactly 0 at invalid steps), and the caches when ``return_state``.
        """
        if x.dim() != 3 or x.shape[-1] != self.d_model:
            raise ValueError(f"Mamba2: x must be [batch, length, {self.d_model}], got {tuple(x.shape)}")
        if mask is not None and (mask.shape != x.shape[:2] or mask.dtype != torch.bool):
            raise ValueError(f"Mamba2: mask must be bool {tuple(x.shape[:2])}, got {mask.dtype} {tuple(mask.shape)}")
        if x.shape[1] == 0:  # nothing to run: an empty output and the caches unchanged
            state = self.allocate_state(x.shape[0], x.device, x.dtype) if initial_state is None else initial_state
            return (x.new_zeros(x.shape), state) if return_state else x.new_zeros(x.shape)
        order = None
        if mask is not None:
            if torch.compiler.is_compiling():  # exported or compiled: no branch on the values, always compact
                order = _compaction(mask)
            elif bool(mask.all()):
                mask = None
            elif not bool((mask[:, 1:] <= mask[:, :-1]).all()):  # not right-padded: compact valid steps first
                order = _compaction(mask)
        if order is not None:
            x = torch.zeros_like(x).scatter(1, order.unsqueeze(-1).expand_as(x), x)  # valid steps first, [b, L, d]
            mask = torch.arange(mask.size(1), device=mask.device) < mask.sum(dim=1, keepdim=True)  # right-padded
        out, state = self._forward_right_padded(x, mask, initial_state, return_state)  # [b, L, d_model]
        if mask is not None:
            out = out.masked_fill(~mask.unsqueeze(-1), 0.0)
        if order is not None:
            out = out.gather(1, order.unsqueeze(-1).expand_as(out))  # undo the compaction
        if return_state:
            assert state is not None
            return out, state
        return out

    def _forward_right_padded(
        self, x: Tensor, mask: Tensor | None, initial_state: Mamba2State | None, return_state: bool
    ) -> tuple[Tensor, Mamba2State | None]:
        """The layer for sequences whose valid steps form a prefix of each row (outputs after it are garbage)."""
        batch, length, _ = x.shape
        projected = self.in_proj(x)  # [z, xBC, dt], [b, L, 2 d_inner + 2 G N + H]
        if self.recompute and initial_state is None and not return_state and torch.is_grad_enabled():
            normed = checkpoint(self._mix, projected, mask, use_reentrant=False)[0]  # [b, L, d_inner]
            return self.out_proj(normed), None  # [b, L, d_model]
        normed, new_ssm_state = self._mix(projected, mask, initial_state, return_state)  # [b, L, d_inner]
        out = self.out_proj(normed)  # [b, L, d_model]
        if not return_state:
            return out, None
        # conv cache: the last d_conv inputs up to the last valid step (context columns, then the sequence)
        xBC = projected[..., self.d_inner : self.d_inner + self.conv_dim]  # [b, L, conv_dim]
        conv_state = xBC.new_zeros(batch, self.conv_dim, self.d_conv) if initial_state is None else initial_state[0]
        history = torch.cat([conv_state.to(xBC.dtype), xBC.transpose(1, 2)], dim=-1)  # [b, conv_dim, d_conv + L]
        n_valid = torch.full((batch,), length, device=x.device) if mask is None else mask.sum(dim=1)  # [b]
        window = n_valid.unsqueeze(-1) + torch.arange(self.d_conv, device=x.device)  # [b, d_conv]
        new_conv_state = history.gather(2, window.unsqueeze(1).expand(-1, self.conv_dim, -1))  # [b, conv_dim, d_conv]
        assert new_ssm_state is not None
        return out, (new_conv_state, new_ssm_state)

    def _mix(
        self,
        projected: Tensor,
        mask: Tensor | None,
        initial_state: Mamba2State | None = None,
        return_state: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """Everything between the two projections: ``projected [b, L, 2 d_inner + 2 G N + H]`` -> the
        gated, normalised SSD output ``[b, L, d_inner]`` (and the final SSM state when ``return_state``)."""
        z, xBC, dt = projected.split([self.d_inner, self.conv_dim, self.n_heads], dim=-1)  # xBC: [b, L, C]
        ssm_state = None
        if initial_state is not None:
            conv_state, ssm_state = initial_state
            context = conv_state[..., 1:].transpose(1, 2).to(xBC.dtype)  # last d_conv - 1 inputs, [b, d_conv - 1, C]
            extended = torch.cat([context, xBC], dim=1)  # [b, d_conv - 1 + L, conv_dim]
            conv_out = causal_depthwise_conv1d(extended, self.conv1d.weight, self.conv1d.bias)[:, self.d_conv - 1 :]
        else:
            conv_out = causal_depthwise_conv1d(xBC, self.conv1d.weight, self.conv1d.bias)  # zeros before t = 0
        x_ssm, B, C = F.silu(conv_out).split(
            [self.d_inner, self.n_groups * self.d_state, self.n_groups * self.d_state], dim=-1
        )  # [b, L, d_inner], [b, L, G·N], [b, L, G·N]
        x_ssm = x_ssm.unflatten(-1, (self.n_heads, self.head_dim))  # [b, L, H, P]
        y, new_ssm_state = ssd_scan_auto(  # mamba-ssm's fused scan on CUDA when installed
            x_ssm,
            self._dt(dt),
            self._A(),
            B.unflatten(-1, (self.n_groups, self.d_state)),
            C.unflatten(-1, (self.n_groups, self.d_state)),
            chunk_size=self.chunk_size,
            initial_state=ssm_state,
            mask=mask,
            return_final_state=return_state,
        )  # [b, L, H, P], [b, H, P, N] | None
        y = y + x_ssm * cast(self.D, x_ssm.dtype).unsqueeze(-1)  # D skip, [b, L, H, P]
        normed = self.norm(y.flatten(-2), z)  # [b, L, d_inner]
        return normed, new_ssm_state

    def step(self, x_t: Tensor, state: Mamba2State, mask_t: Tensor | None = None) -> tuple[Tensor, Mamba2State]:
        """Advance by one step from cached states (streaming inference).

        Args:
            x_t: ``[batch, d_model]``.
            state: ``(conv_state, ssm_state)`` from :meth:`allocate_state`, :meth:`forward` or :meth:`step`.
            mask_t: bool ``[batch]``; where ``False`` the step is skipped (caches kept, output 0).

        Returns:
            ``(y_t [batch, d_model], new_state)``; the input caches are not modified.
        """
        if x_t.dim() != 2 or x_t.shape[-1] != self.d_model:
            raise ValueError(f"Mamba2.step: x_t must be [batch, {self.d_model}], got {tuple(x_t.shape)}")
        conv_state, ssm_state = state
        batch = x_t.shape[0]
        z, xBC, dt = self.in_proj(x_t).split([self.d_inner, self.conv_dim, self.n_heads], dim=-1)
        window = torch.cat([conv_state[..., 1:].to(xBC.dtype), xBC.unsqueeze(-1)], dim=-1)  # [b, conv_dim, d_conv]
        conv_out = (window * self.conv1d.weight.squeeze(1)).sum(dim=-1) + self.conv1d.bias  # [b, conv_dim]
        x_ssm, B, C = F.silu(conv_out).split(
            [self.d_inner, self.n_groups * self.d_state, self.n_groups * self.d_state], dim=-1
        )
        x_ssm = x_ssm.unflatten(-1, (self.n_heads, self.head_dim))  # [b, H, P]
        y, new_ssm_state = ssd_step(
            x_ssm,
            self._dt(dt),
            self._A(),
            B.view(batch, self.n_groups, self.d_state),
            C.view(batch, self.n_groups, self.d_state),
            ssm_state,
            mask_t,
        )  # [b, H, P], [b, H, P, N]
        y = y + x_ssm * cast(self.D, x_ssm.dtype).unsqueeze(-1)  # [b, H, P]
        out = self.out_proj(self.norm(y.flatten(-2), z))  # [b, d_model]
        if mask_t is not None:
            window = torch.where(mask_t[:, None, None], window, conv_state.to(window.dtype))
            out = out.masked_fill(~mask_t.unsqueeze(-1), 0.0)
        return out, (window, new_ssm_state)

    def _dt(self, dt: Tensor) -> Tensor:
        """Δ = softplus(δ + dt_bias) in at least fp32, ``[..., heads]``."""
        cdtype = compute_dtype(dt.dtype)
        return F.softplus(cast(dt, cdtype) + cast(self.dt_bias, cdtype))

    def _A(self) -> Tensor:
        """A = -exp(A_log) in at least fp32, ``[heads]``."""
        return -torch.exp(cast(self.A_log, compute_dtype(self.A_log.dtype)))

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, d_state={self.d_state}, d_conv={self.d_conv}, d_inner={self.d_inner}, "
            f"head_dim={self.head_dim}, n_heads={self.n_heads}, n_groups={self.n_groups}, chunk_size={self.chunk_size}"
            + (", recompute=True" if self.recompute else "")
        )


def _compaction(mask: Tensor) -> Tensor:
    """Where each step of ``mask [b, L]`` goes when the valid steps are moved first (in order, then the
    invalid ones in order): ``[b, L]`` int64, a permutation of each row (no sort: exportable)."""
    valid = mask.long()  # [b, L]
    count = valid.sum(dim=1, keepdim=True)  # [b, 1]
    return torch.where(mask, valid.cumsum(1) - 1, count + (1 - valid).cumsum(1) - 1)  # [b, L]
