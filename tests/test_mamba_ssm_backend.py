"""The optional mamba-ssm fused scan against the pure-PyTorch SSD scan (GPU + mamba-ssm only)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gamdtp.layers.ssd import ssd_scan
from gamdtp.layers.ssd_backends import (
    mamba_ssm_available,
    ssd_scan_auto,
    ssd_scan_mamba_ssm,
)


def _inputs(device: str, batch: int = 3, length: int = 37, heads: int = 4, head_dim: int = 16, state: int = 8):
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(batch, length, heads, head_dim, generator=generator)
    dt = F.softplus(torch.randn(batch, length, heads, generator=generator) - 2)
    A = -(torch.rand(heads, generator=generator) * 15 + 1)
    B = torch.randn(batch, length, 2, state, generator=generator)
    C = torch.randn(batch, length, 2, state, generator=generator)
    h0 = torch.randn(batch, heads, head_dim, state, generator=generator)
    mask = torch.rand(batch, length, generator=generator) > 0.2
    return [t.to(device) for t in (x, dt, A, B, C, h0, mask)]


def test_auto_uses_the_pure_torch_scan_on_cpu() -> None:
    x, dt, A, B, C, h0, mask = _inputs("cpu")
    expected = ssd_scan(x, dt, A, B, C, chunk_size=16, initial_state=h0, mask=mask)
    got = ssd_scan_auto(x, dt, A, B, C, chunk_size=16, initial_state=h0, mask=mask)
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


def test_fused_scan_refuses_cpu_tensors_clearly() -> None:
    x, dt, A, B, C, _, _ = _inputs("cpu")
    with pytest.raises((RuntimeError, ValueError), match="mamba-ssm|CUDA"):
        ssd_scan_mamba_ssm(x, dt, A, B, C)


@pytest.mark.skipif(
    not mamba_ssm_available(),
    reason=f"needs a CUDA GPU and mamba-ssm (pip install mamba-ssm); CUDA available: {torch.cuda.is_available()}",
)
@pytest.mark.parametrize("masked", [False, True])
def test_fused_scan_matches_the_pure_torch_scan(masked: bool) -> None:
    x, dt, A, B, C, h0, mask = _inputs("cuda")
    mask = mask if masked else None
    expected, expected_state = ssd_scan(x, dt, A, B, C, chunk_size=16, initial_state=h0, mask=mask)
    got, state = ssd_scan_mamba_ssm(x, dt, A, B, C, chunk_size=16, initial_state=h0, mask=mask)
    torch.testing.assert_close(got, expected, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(state, expected_state, rtol=1e-3, atol=1e-3)
