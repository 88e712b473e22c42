"""Streaming inference equals the full forward pass over the history, frame by frame."""

from __future__ import annotations

import re

import pytest
import torch
from torch_geometric.data import Batch

from gamdtp.network import GAMDTP, GAMDTPConfig
from gamdtp.streaming import Frame, StreamingPredictor
from tests.test_network import TINY, graph, make_raw


def _double(data):
    for store in data.stores:
        for key, value in store.items():
            if torch.is_tensor(value) and value.is_floating_point():
                store[key] = value.double()
    return data


def _stream_and_compare(model: GAMDTP, data, atol: float) -> None:
    full = model(data)
    predictor = StreamingPredictor(model, data)
    h = model.config.num_historical_steps
    compared = 0
    for t in range(h):
        pred = predictor.step(Frame.from_data(data, t))
        rows = pred.agent
        assert torch.equal(full.valid_mask[:, t].nonzero().flatten(), rows)
        for name in ("proposal", "refinement", "logits", "score"):
            expected = getattr(full, name)
            if expected is None:
                assert getattr(pred, name) is None
                continue
            assert torch.allclose(getattr(pred, name), expected[rows, t], atol=atol, rtol=0), (name, t)
        compared += rows.numel()
    assert compared == int(full.valid_mask.sum()) > 0


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"fusion": "attention"},
        {"num_rep": 2, "num_mamba_layers": 2, "history_window": 2, "prediction_window": 4},
        {"use_score": False, "fusion": "sum", "num_mamba_layers": 0},
        {"agent_order": "reverse", "mode_order": "reverse"},
        {"agent_order": "bidirectional", "mode_order": "bidirectional"},
        {"agent_order": "neighbourhood", "mode_order": "neighbourhood"},
        {"fusion": "attention", "num_mamba_layers": 0, "use_score": False},  # the HPNet configuration
    ],
)
def test_streaming_equals_the_full_pass_float64(overrides: dict) -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**{**TINY, **overrides})).double().eval()
    data = _double(Batch.from_data_list([graph(make_raw(3, num_agents=6))]))
    _stream_and_compare(model, data, atol=1e-9)


def test_streaming_float32_tolerance_and_reset() -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).eval()
    data = Batch.from_data_list([graph(make_raw(4, num_agents=5))])
    _stream_and_compare(model, data, atol=1e-5)
    predictor = StreamingPredictor(model, data)
    first = predictor.step(Frame.from_data(data, 0))
    predictor.step(Frame.from_data(data, 1))
    predictor.reset()
    again = predictor.step(Frame.from_data(data, 0))
    assert torch.equal(first.refinement, again.refinement)


def test_streaming_runs_past_the_history_length_and_through_empty_frames() -> None:
    """Windows slide: frames beyond num_historical_steps and frames with nobody visible work."""
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).double().eval()
    data = _double(Batch.from_data_list([graph(make_raw(5, num_agents=4))]))
    predictor = StreamingPredictor(model, data)
    frame = Frame.from_data(data, 0)
    empty = Frame(frame.position, frame.velocity, frame.heading, torch.zeros_like(frame.visible), frame.timestamp)
    assert predictor.step(empty).agent.numel() == 0
    steps = data["agent"].position.size(1)  # history and future: more frames than the model's H
    for t in range(steps):
        out = predictor.step(Frame.from_data(data, t))
        assert torch.isfinite(out.refinement).all()
    assert predictor.num_frames == steps + 1
    assert len(predictor.frames) == max(TINY["history_window"], TINY["prediction_window"])


def test_streaming_cache_keys_are_names_not_numbers() -> None:
    """The per-frame records and the Mamba2 caches are keyed by what they hold, never by a position."""
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**{**TINY, "num_rep": 2, "num_mamba_layers": 2})).eval()
    data = Batch.from_data_list([graph(make_raw(3, num_agents=6))])
    predictor = StreamingPredictor(model, data)
    for t in range(2):
        assert predictor.step(Frame.from_data(data, t)).agent.numel() > 0
    keys = set(predictor.states).union(*predictor.frames)
    assert not sorted(key for key in keys if re.search(r"\.\d+$", key))
    assert {"agent_rows", "state.embedding", "state.position", "state.heading", "state.time"} <= keys
    for stage in ("proposal", "refinement"):
        assert {f"{stage}.rows.{name}" for name in ("position", "heading", "time")} <= keys
        assert {f"{stage}.{name}" for name in ("history", "lane")} <= keys
        assert {f"{stage}.{name}.layer{i}" for name in ("historical", "mamba_block") for i in range(2)} <= keys
    assert "quality" in keys
