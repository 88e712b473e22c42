"""Optional fused backends of the SSD scan, with the contract of :func:`gamdtp.layers.ssd.ssd_scan`.

:func:`ssd_scan_mamba_ssm` runs ``mamba_ssm.ops.triton.ssd_combined.mamba_chunk_scan_combined``
(the fused Triton kernels of ``mamba-ssm``, CUDA only) and adapts it to ``ssd_scan``'s arguments:
``dt`` is the final step size (already through softplus and the bias, so the kernel's
``dt_softplus`` stays off and no ``dt_bias`` is passed), no ``D`` skip term (``Mamba2`` adds it),
and the padding ``mask`` is applied as ``ssd_scan`` defines it: ``dt = 0`` at invalid steps (the
state is carried unchanged, nothing is added) and outputs exactly 0 there.

:func:`ssd_scan_auto` picks it for CUDA inputs in fp32 / bf16 / fp16 when ``mamba-ssm`` imports,
and the pure-PyTorch chunked scan otherwise (CPU, fp64, or no ``mamba-ssm``), so a caller can use it
everywhere. ``pip install mamba-ssm`` (needs a CUDA toolchain) enables the fused path.
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from torch import Tensor

from gamdtp.layers.ssd import ssd_scan, ssd_scan_quadratic

__all__ = ["mamba_ssm_available", "ssd_scan_auto", "ssd_scan_mamba_ssm"]

_FUSED_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


@functools.cache
def _mamba_chunk_scan_combined() -> Any | None:
    try:
        from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined
    except Exception:  # noqa: BLE001 - ImportError, or a Triton / CUDA error raised while importing
        return None
    return mamba_chunk_scan_combined


def mamba_ssm_available() -> bool:
    """Whether the fused scan can run here: ``mamba-ssm`` imports and a CUDA device is present."""
    return torch.cuda.is_available() and _mamba_chunk_scan_combined() is not None


def ssd_scan_mamba_ssm(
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
    """:func:`~gamdtp.layers.ssd.ssd_scan` on ``mamba-ssm``'s fused kernel (same shapes and results)."""
    kernel = _mamba_chunk_scan_combined()
    if kernel is None:
        raise RuntimeError("ssd_scan_mamba_ssm needs mamba-ssm (pip install mamba-ssm, on a machine with CUDA)")
    if not x.is_cuda:
        raise ValueError(f"ssd_scan_mamba_ssm runs on CUDA tensors only, got x on {x.device}")
    if x.dtype not in _FUSED_DTYPES:
        raise ValueError(f"ssd_scan_mamba_ssm supports {_FUSED_DTYPES}, got {x.dtype}")
    dt = dt.float()
    if mask is not None:
        dt = dt.masked_fill(~mask.unsqueeze(-1), 0.0)  # [b, L, H] carry the state over invalid steps
    state = None if initial_state is None else initial_state.float().contiguous()
    result = kernel(
        x.contiguous(),
        dt.contiguous(),
        A.float().contiguous(),
        B.to(x.dtype).contiguous(),
        C.to(x.dtype).contiguous(),
        chunk_size,
        initial_states=state,
        return_final_states=return_final_state,
    )
    y, final = result if return_final_state else (result, None)
    if mask is not None:
        y = y.masked_fill(~mask[..., None, None], 0.0)
    return y.to(x.dtype), final


def ssd_scan_auto(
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
    """The fused scan where it applies (CUDA, fp32/bf16/fp16, mamba-ssm), else the pure-PyTorch one; under
    ``torch.export`` the loop-free :func:`~gamdtp.layers.ssd.ssd_scan_quadratic` (a graph for every length)."""
    if torch.compiler.is_exporting():
        scan = ssd_scan_quadratic
    elif x.is_cuda and x.dtype in _FUSED_DTYPES and mamba_ssm_available():
        scan = ssd_scan_mamba_ssm
    else:
        scan = ssd_scan
    return scan(
        x,
        dt,
        A,
        B,
        C,
        chunk_size=chunk_size,
        initial_state=initial_state,
        mask=mask,
        return_final_state=return_final_state,
    )
