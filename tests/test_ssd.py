"""The chunked SSD scan against the naive sequential recurrence (float64), gradients, precision and masks."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from gamdtp.layers.ssd import ssd_scan, ssd_scan_reference, ssd_step

HEADS = 4


def make_inputs(
    batch: int,
    length: int,
    groups: int,
    *,
    head_dim: int = 3,
    d_state: int = 5,
    dtype: torch.dtype = torch.float64,
    dt_shift: float = -1.0,
) -> dict[str, torch.Tensor]:
    """Random scan inputs with Δ = softplus(N(0, 1) + dt_shift) > 0 and A in [-16, -1]."""
    return {
        "x": torch.randn(batch, length, HEADS, head_dim, dtype=dtype),
        "dt": F.softplus(torch.randn(batch, length, HEADS, dtype=dtype) + dt_shift),
        "A": -torch.empty(HEADS, dtype=dtype).uniform_(1.0, 16.0),
        "B": torch.randn(batch, length, groups, d_state, dtype=dtype),
        "C": torch.randn(batch, length, groups, d_state, dtype=dtype),
    }


def mixed_mask(length: int) -> torch.Tensor:
    """One row per padding kind: none, left, right, holes in the middle, and all invalid."""
    steps = torch.arange(length)
    return torch.stack(
        [
            torch.ones(length, dtype=torch.bool),
            steps >= length // 3,  # left-padded (the agent appears mid-history)
            steps < length - length // 3,  # right-padded
            (steps % 3 != 1) | (steps == 0),  # holes in the middle
            torch.zeros(length, dtype=torch.bool),
        ]
    )


def naive_recurrence(inputs: dict[str, torch.Tensor], h0: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_tᵀ, y_t = h_t C_t written out per (batch, head) with Python loops."""
    x, dt, A, B, C = (inputs[k] for k in ("x", "dt", "A", "B", "C"))
    batch, length, heads, head_dim = x.shape
    rep = heads // B.shape[2]
    y = torch.zeros_like(x)
    h = torch.zeros(batch, heads, head_dim, B.shape[-1], dtype=x.dtype) if h0 is None else h0.clone()
    for n in range(batch):
        for head in range(heads):
            g = head // rep
            for t in range(length):
                h[n, head] = torch.exp(dt[n, t, head] * A[head]) * h[n, head] + dt[n, t, head] * torch.outer(
                    x[n, t, head], B[n, t, g]
                )
                y[n, t, head] = h[n, head] @ C[n, t, g]
    return y, h


def test_reference_matches_handwritten_recurrence() -> None:
    inputs = make_inputs(2, 7, 2)
    h0 = torch.randn(2, HEADS, 3, 5, dtype=torch.float64)
    y_ref, h_ref = ssd_scan_reference(**inputs, initial_state=h0)
    y, h = naive_recurrence(inputs, h0)
    torch.testing.assert_close(y_ref, y, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h_ref, h, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("length", [1, 5, 16, 17, 50, 110])
@pytest.mark.parametrize("groups", [1, 2, 4])
def test_chunked_equals_sequential_float64(length: int, groups: int) -> None:
    mask = mixed_mask(length)
    inputs = make_inputs(mask.shape[0], length, groups)
    h0 = torch.randn(mask.shape[0], HEADS, 3, 5, dtype=torch.float64)
    for initial_state in (None, h0):
        for m in (None, mask):
            y_ref, h_ref = ssd_scan_reference(**inputs, initial_state=initial_state, mask=m)
            for chunk_size in (8, 13, 16, 32, 64):
                y, h = ssd_scan(**inputs, chunk_size=chunk_size, initial_state=initial_state, mask=m)
                assert y.dtype == h.dtype == torch.float64
                torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
                torch.testing.assert_close(h, h_ref, rtol=1e-10, atol=1e-10)


def test_masked_steps_equal_compacted_sequences_and_zero_outputs() -> None:
    length = 23
    mask = mixed_mask(length)
    inputs = make_inputs(mask.shape[0], length, 2)
    inputs["x"][~mask] = 1e3  # finite garbage at invalid steps must not leak
    inputs["B"][~mask] = -7.0
    h0 = torch.randn(mask.shape[0], HEADS, 3, 5, dtype=torch.float64)
    y, h = ssd_scan(**inputs, chunk_size=8, initial_state=h0, mask=mask)
    assert torch.all(y[~mask] == 0)
    for row in range(mask.shape[0]):
        keep = mask[row]
        compact = {k: (v if k == "A" else v[row : row + 1, keep]) for k, v in inputs.items()}
        y_row, h_row = ssd_scan_reference(**compact, initial_state=h0[row : row + 1])
        torch.testing.assert_close(y[row, keep], y_row[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(h[row], h_row[0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h[-1], h0[-1], rtol=0, atol=0)  # an all-invalid row carries its state unchanged


def test_split_scan_with_initial_state_equals_single_pass() -> None:
    inputs = make_inputs(3, 40, 2)
    y, h = ssd_scan(**inputs, chunk_size=16)
    first = {k: (v if k == "A" else v[:, :19]) for k, v in inputs.items()}
    second = {k: (v if k == "A" else v[:, 19:]) for k, v in inputs.items()}
    y1, h1 = ssd_scan(**first, chunk_size=16)
    y2, h2 = ssd_scan(**second, chunk_size=16, initial_state=h1)
    torch.testing.assert_close(torch.cat([y1, y2], dim=1), y, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h2, h, rtol=1e-12, atol=1e-12)


def test_initial_state_may_be_a_broadcast_view() -> None:
    inputs = make_inputs(3, 40, 2)
    h0 = torch.randn(1, HEADS, 3, 5, dtype=torch.float64).expand(3, -1, -1, -1)  # a learnt state shared by rows
    y, h = ssd_scan(**inputs, chunk_size=16, initial_state=h0)
    y_ref, h_ref = ssd_scan_reference(**inputs, initial_state=h0.contiguous())
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(h, h_ref, rtol=1e-10, atol=1e-10)


def test_final_state_only_on_demand() -> None:
    inputs = make_inputs(2, 70, 1)
    y, h = ssd_scan(**inputs, chunk_size=32, return_final_state=False)
    assert h is None
    y_ref, _ = ssd_scan_reference(**inputs)
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)


def test_step_is_one_step_of_the_scan() -> None:
    inputs = make_inputs(3, 1, 2)
    h0 = torch.randn(3, HEADS, 3, 5, dtype=torch.float64)
    mask = torch.tensor([True, False, True])
    y, h = ssd_scan(**inputs, initial_state=h0, mask=mask[:, None])
    y_t, h_t = ssd_step(
        inputs["x"][:, 0], inputs["dt"][:, 0], inputs["A"], inputs["B"][:, 0], inputs["C"][:, 0], h0, mask
    )
    torch.testing.assert_close(y_t, y[:, 0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(h_t, h, rtol=1e-12, atol=1e-12)


def test_empty_sequence() -> None:
    inputs = make_inputs(2, 0, 1)
    h0 = torch.randn(2, HEADS, 3, 5, dtype=torch.float64)
    y, h = ssd_scan(**inputs, initial_state=h0)
    assert y.shape == (2, 0, HEADS, 3)
    torch.testing.assert_close(h, h0)


def test_gradcheck_small_case() -> None:
    length = 9
    inputs = make_inputs(1, length, 2, head_dim=2, d_state=2)
    h0 = torch.randn(1, HEADS, 2, 2, dtype=torch.float64)
    mask = torch.ones(1, length, dtype=torch.bool)
    mask[0, :2] = False  # leading padding
    mask[0, 5:7] = False  # a hole across the chunk boundary
    names = ("x", "dt", "A", "B", "C")

    def scan(x, dt, A, B, C, h):  # type: ignore[no-untyped-def]
        y, final = ssd_scan(x, dt, A, B, C, chunk_size=4, initial_state=h, mask=mask)
        return y, final

    args = tuple(inputs[k].clone().requires_grad_() for k in names) + (h0.clone().requires_grad_(),)
    assert torch.autograd.gradcheck(scan, args)


def test_gradients_equal_sequential_gradients() -> None:
    inputs = make_inputs(3, 37, 2)
    h0 = torch.randn(3, HEADS, 3, 5, dtype=torch.float64)
    mask = mixed_mask(37)[:3]
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    h0_leaf = h0.clone().requires_grad_()
    weights = torch.randn(3, 37, HEADS, 3, dtype=torch.float64)
    state_weights = torch.randn_like(h0)

    def grads(fn):  # type: ignore[no-untyped-def]
        y, h = fn(**leaves, chunk_size=16, initial_state=h0_leaf, mask=mask)
        loss = (y * weights).sum() + (h * state_weights).sum()
        return torch.autograd.grad(loss, [*leaves.values(), h0_leaf])

    for g, g_ref in zip(grads(ssd_scan), grads(ssd_scan_reference)):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("chunk_size", [16, 64])
@pytest.mark.parametrize("dt_shift", [-2.0, 1.0])
def test_float32_within_1e4_of_float64(chunk_size: int, dt_shift: float) -> None:
    inputs = make_inputs(16, 110, 1, head_dim=16, d_state=16, dt_shift=dt_shift)
    h0 = torch.randn(16, HEADS, 16, 16, dtype=torch.float64)
    y64, h64 = ssd_scan_reference(**inputs, initial_state=h0)
    y32, h32 = ssd_scan(**{k: v.float() for k, v in inputs.items()}, chunk_size=chunk_size, initial_state=h0.float())
    assert y32.dtype == h32.dtype == torch.float32
    assert (y32.double() - y64).abs().max() <= 1e-4 * y64.abs().max()
    assert (h32.double() - h64).abs().max() <= 1e-4 * h64.abs().max()


def test_large_decay_gives_finite_gradients() -> None:
    """ΔA down to -400 per step: exp of an unmasked segment sum would overflow and make the backward NaN."""
    inputs = make_inputs(4, 50, 2, dtype=torch.float32)
    inputs["dt"] = torch.full_like(inputs["dt"], 25.0)
    inputs["dt"][:, ::7] = 1e-3  # mix tiny and huge steps inside a chunk
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    h0 = torch.randn(4, HEADS, 3, 5, requires_grad=True)
    y, h = ssd_scan(**leaves, chunk_size=32, initial_state=h0)
    (y.sum() + h.sum()).backward()
    for tensor in [*leaves.values(), h0]:
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all()
    y_ref, _ = ssd_scan_reference(**{k: v.double() for k, v in inputs.items()}, initial_state=h0.detach().double())
    assert (y.detach().double() - y_ref).abs().max() <= 1e-4 * y_ref.abs().max()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"dt": torch.rand(2, 5, 3)}, "dt must be"),
        ({"A": -torch.rand(3)}, "A must be"),
        ({"B": torch.randn(2, 5, 3, 5), "C": torch.randn(2, 5, 3, 5)}, "multiple of groups"),
        ({"C": torch.randn(2, 5, 1, 4)}, "C must have the shape of B"),
        ({"initial_state": torch.randn(2, HEADS, 3, 4)}, "initial_state must be"),
        ({"mask": torch.ones(2, 5)}, "mask must be a bool"),
        ({"chunk_size": 0}, "chunk_size must be"),
    ],
)
def test_bad_shapes_raise_clear_errors(change: dict[str, object], message: str) -> None:
    arguments: dict[str, object] = {**make_inputs(2, 5, 1, dtype=torch.float32), **change}
    with pytest.raises(ValueError, match=message):
        ssd_scan(**arguments)  # type: ignore[arg-type]


def test_benchmark_script_runs(capsys: pytest.CaptureFixture[str]) -> None:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ssd.py"
    spec = importlib.util.spec_from_file_location("bench_ssd", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--nseq", "2", "--lengths", "3", "--repeats", "1", "--chunk-size", "2"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 3 |")]
    assert len(rows) == 2  # one row in the wall-clock table, one in the CPU-time table


def test_compute_dtype_is_torchs_promotion_with_float32() -> None:
    from gamdtp.layers.ssd import cast, compute_dtype

    for dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
        assert compute_dtype(dtype) == torch.promote_types(dtype, torch.float32)
    x = torch.randn(3)
    assert cast(x, torch.float32) is x and cast(x, torch.float64).dtype == torch.float64
