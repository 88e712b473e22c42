"""Property-based robustness of the whole pipeline on adversarial scenes (hypothesis).

Each generated :class:`RawScenario` (see :mod:`scene_strategies`: one agent, no lanes, 500 agents,
agents ~5 km outside the map, coordinates of 1e5 m, agents standing still with no heading, agents
seen at a single step, arbitrary and exhaustive visibility patterns) goes through ``build_graph``,
the training transforms, a tiny GAMDTP forward, the loss and the backward pass. Properties:

* no NaN or Inf in any network output, loss term or parameter gradient;
* a batch of scenes gives, for each scene, the outputs of that scene run alone (eval mode,
  float32 tolerance), and the batch's loss terms are the pair-weighted means of the scenes' terms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scene_strategies import every_visibility_pattern, make_scenario, raw_scenarios
from torch_geometric.data import Batch
from torch_geometric.transforms import Compose

from datamodules.graph import build_graph
from datamodules.transforms import AgentOcclusion, HorizontalFlip, LaneOcclusion, TargetBuilder
from gamdtp.losses import GAMDTPLoss, LossOutput
from gamdtp.network import GAMDTP, GAMDTPConfig, GAMDTPOutput

H, F = 4, 3
CONFIG = {
    "num_historical_steps": H,
    "num_future_steps": F,
    "hidden_dim": 16,
    "num_heads": 2,
    "num_modes": 3,
    "num_rep": 1,
    "history_window": H,
    "prediction_window": H,
    "lane_radius": 40.0,
    "agent_radius": 40.0,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8, "chunk_size": 4},
}
SETTINGS = {"deadline": None, "derandomize": True, "suppress_health_check": [HealthCheck.too_slow]}
LOSS_TERMS = ("proposal", "refinement", "classification", "score")


def _model(**overrides: object) -> GAMDTP:
    torch.manual_seed(0)
    return GAMDTP(GAMDTPConfig(**{**CONFIG, **overrides}))


MODEL = _model()


def _transform(flip: bool, agent_occlusion: float, lane_occlusion: float) -> Compose:
    return Compose(
        [
            HorizontalFlip(1.0 if flip else 0.0),
            AgentOcclusion(agent_occlusion),
            LaneOcclusion(lane_occlusion),
            TargetBuilder(2),
        ]
    )


def _loss(output: GAMDTPOutput, data: Batch, joint: bool = False) -> LossOutput:
    agent = data["agent"]
    return GAMDTPLoss(joint=joint, score_target_max=1.0)(
        output, agent.target, agent.target_mask, agent.predict_mask, agent.batch
    )


def _outputs(output: GAMDTPOutput) -> dict[str, torch.Tensor]:
    names = ("proposal", "refinement", "logits", "score", "frame_position", "frame_heading")
    return {name: getattr(output, name) for name in names if getattr(output, name) is not None}


def _assert_finite_step(model: GAMDTP, data: Batch, joint: bool = False) -> LossOutput:
    """Forward, loss and backward; every output, loss term and gradient is finite."""
    model.zero_grad(set_to_none=True)
    output = model(data)
    for name, tensor in _outputs(output).items():
        assert torch.isfinite(tensor).all(), f"non-finite {name}"
    loss = _loss(output, data, joint)
    for name in ("total", *LOSS_TERMS):
        assert math.isfinite(getattr(loss, name).item()), f"non-finite loss term {name}"
    loss.total.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is None or torch.isfinite(parameter.grad).all(), f"non-finite gradient of {name}"
    return loss


@pytest.mark.slow
@settings(max_examples=50, **SETTINGS)
@given(
    raw=raw_scenarios(H, F),
    flip=st.booleans(),
    agent_occlusion=st.sampled_from([0.0, 0.3, 1.0]),
    lane_occlusion=st.sampled_from([0.0, 0.5, 1.0]),
    joint=st.booleans(),
)
def test_training_step_is_finite(raw, flip: bool, agent_occlusion: float, lane_occlusion: float, joint: bool) -> None:
    data = Batch.from_data_list([_transform(flip, agent_occlusion, lane_occlusion)(build_graph(raw))])
    _assert_finite_step(MODEL.train(), data, joint)


@pytest.mark.slow
def test_every_visibility_pattern_is_finite_and_batch_independent() -> None:
    """All 2**T visibility patterns at once, also far from the world origin and standing still."""
    scenes = [
        every_visibility_pattern(H, F, seed=1),
        every_visibility_pattern(H, F, seed=2, centre="far", motion="stationary", heading_known="unknown", num_lanes=0),
        every_visibility_pattern(H, F, seed=3, far_agents=True, velocity_known="unknown"),
    ]
    graphs = [TargetBuilder(2)(build_graph(raw)) for raw in scenes]
    kept = graphs[0]["agent"].visible_mask[:, :H].any(-1)
    assert graphs[0]["agent"].num_nodes == 2 ** (H + F) - 2**F and bool(kept.all())
    loss = _assert_finite_step(MODEL.train(), Batch.from_data_list(graphs))
    assert loss.num_pairs > 0
    _assert_batch_equals_scenes(graphs)


@pytest.mark.slow
@settings(max_examples=2, **SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), centre=st.sampled_from(["city", "far"]))
def test_500_agents(seed: int, centre: str) -> None:
    rng = np.random.default_rng(seed)
    visible = rng.random((500, 3)) < 0.7
    visible[:, 1] = True
    raw = make_scenario(visible, 2, num_lanes=2, centre=centre, seed=seed)
    model = _model(
        num_historical_steps=2, num_future_steps=1, history_window=2, prediction_window=2, num_modes=2
    ).train()
    data = Batch.from_data_list([TargetBuilder(1)(build_graph(raw))])
    assert data["agent"].num_nodes == 500
    _assert_finite_step(model, data)


def _assert_batch_equals_scenes(graphs: list) -> None:
    model = MODEL.eval()
    batch = Batch.from_data_list(graphs)
    with torch.no_grad():
        together = _outputs(model(batch))
        batch_loss = _loss(model(batch), batch)
        start, weighted, pairs = 0, dict.fromkeys(LOSS_TERMS, 0.0), 0
        for graph in graphs:
            single = Batch.from_data_list([graph])
            alone_output = model(single)
            rows = slice(start, start + graph["agent"].num_nodes)
            for name, tensor in _outputs(alone_output).items():
                scale = max(1.0, float(tensor.abs().max())) if tensor.numel() else 1.0
                torch.testing.assert_close(together[name][rows], tensor, atol=1e-4 * scale, rtol=1e-4, msg=name)
            alone = _loss(alone_output, single)
            for name in LOSS_TERMS:
                weighted[name] += getattr(alone, name).item() * alone.num_pairs
            pairs += alone.num_pairs
            start += graph["agent"].num_nodes
    assert batch_loss.num_pairs == pairs
    for name in LOSS_TERMS:
        expected = weighted[name] / pairs if pairs else 0.0
        assert getattr(batch_loss, name).item() == pytest.approx(expected, rel=1e-4, abs=1e-5), name


@pytest.mark.slow
@settings(max_examples=25, **SETTINGS)
@given(scenes=st.lists(raw_scenarios(H, F, max_agents=4), min_size=2, max_size=3))
def test_batched_equals_per_scene(scenes) -> None:
    _assert_batch_equals_scenes([TargetBuilder(2)(build_graph(raw)) for raw in scenes])


@pytest.mark.parametrize("centre", ["origin", "far"])
def test_single_standing_agent_without_lanes(centre: str) -> None:
    """The smallest scene: one agent, seen at one step, standing still, no heading, no lanes."""
    visible = np.zeros((1, H + F), dtype=bool)
    visible[0, H - 1] = True
    raw = make_scenario(visible, H, num_lanes=0, centre=centre, motion="stationary", heading_known="unknown")
    data = Batch.from_data_list([TargetBuilder(2)(build_graph(raw))])
    loss = _assert_finite_step(MODEL.train(), data)
    assert loss.num_pairs == 0 and loss.total.item() == 0.0
