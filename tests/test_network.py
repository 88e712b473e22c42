"""Tests of the assembled GAMDTP network (gamdtp/network.py) on small generated scenes.

Scenes are generated as :class:`RawScenario` records in world coordinates and go through the real
``build_graph`` and ``TargetBuilder``, so the network is exercised on the exact data layout.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from datamodules.graph import build_graph
from datamodules.scenario import RawScenario
from datamodules.transforms import TargetBuilder
from gamdtp.losses import GAMDTPLoss
from gamdtp.network import GAMDTP, MAMBA_DEFAULTS, GAMDTPConfig, GAMDTPOutput
from gamdtp.optim import parameter_groups
from gamdtp.prediction import output_predictions
from gamdtp.yaw import yaw_from_current_step

H, F, K = 6, 4, 3
TINY = {
    "num_historical_steps": H,
    "num_future_steps": F,
    "hidden_dim": 16,
    "num_heads": 2,
    "num_modes": K,
    "num_rep": 1,
    "history_window": 3,
    "prediction_window": 3,
    "dropout": 0.0,
    "lane_radius": 30.0,
    "agent_radius": 30.0,
    "mamba_kwargs": {"d_state": 8, "head_dim": 8, "chunk_size": 8},
}


def make_raw(seed: int, num_agents: int = 5, num_lanes: int = 4, focal: bool = True) -> RawScenario:
    """A random scene: agents on smooth arcs with visibility gaps, straight lanes with boundaries."""
    rng = np.random.default_rng(seed)
    t = H + F
    start = rng.normal(0, 8, (num_agents, 2)) + np.array([2500.0, -700.0])
    speed = rng.uniform(1, 6, num_agents)
    yaw = rng.uniform(-math.pi, math.pi, num_agents)[:, None] + rng.normal(0, 0.08, num_agents)[:, None] * np.arange(t)
    velocity = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None, None]  # [N, T, 2]
    position = start[:, None] + np.cumsum(velocity * 0.1, axis=1)
    visible = rng.random((num_agents, t)) > 0.15
    visible[:, H - 1] = True
    visible[-1, : H - 2] = False  # an agent that appears late
    nan2 = np.where(visible[..., None], 0.0, np.nan)
    lane_start = rng.normal(0, 10, (num_lanes, 2)) + np.array([2500.0, -700.0])
    lane_dir = rng.uniform(-math.pi, math.pi, num_lanes)
    unit = np.stack([np.cos(lane_dir), np.sin(lane_dir)], -1)
    normal = np.stack([-unit[:, 1], unit[:, 0]], -1)
    steps = np.linspace(0, 20, 5)
    center = lane_start[:, None] + steps[None, :, None] * unit[:, None]  # [M, 5, 2]
    polylines = [c + side * 1.8 * n for c, n in zip(center, normal) for side in (1, -1)]
    ring = np.arange(num_lanes)
    relation = np.stack([ring, (ring + 1) % num_lanes])
    return RawScenario(
        dataset="av2",
        split="train",
        scenario_id=f"scene{seed}",
        city="synthetic",
        num_historical_steps=H,
        num_future_steps=F,
        timestamps=np.arange(t) * 0.1 + 3.0,
        agent_track_ids=[f"track{i}" for i in range(num_agents)],
        agent_ids=np.arange(num_agents, dtype=np.int64),
        agent_position=position + nan2,
        agent_heading=np.where(visible, yaw, np.nan),
        agent_velocity=velocity + nan2,
        agent_visible=visible,
        agent_type=rng.integers(0, 4, num_agents),
        agent_category=np.full(num_agents, 2),
        agent_length=np.full(num_agents, 4.5),
        agent_width=np.full(num_agents, 2.0),
        focal_index=0 if focal else -1,
        av_index=1,
        agent_scored=np.ones(num_agents, dtype=bool),
        lane_ids=np.arange(num_lanes, dtype=np.int64) + 100,
        lane_centerline_offsets=np.arange(num_lanes + 1, dtype=np.int64) * 5,
        lane_centerline_points=center.reshape(-1, 2),
        lane_type=rng.integers(-1, 3, num_lanes),
        lane_is_intersection=rng.integers(-1, 2, num_lanes),
        lane_turn_direction=rng.integers(-1, 3, num_lanes),
        lane_traffic_control=rng.integers(-1, 2, num_lanes),
        polyline_offsets=np.arange(2 * num_lanes + 1, dtype=np.int64) * 5,
        polyline_points=np.concatenate(polylines),
        polyline_lane=np.repeat(ring, 2),
        polyline_side=np.tile([0, 2], num_lanes),
        lane_left=relation[:, :1],
        lane_right=relation[::-1, :1],
        lane_predecessor=relation,
        lane_successor=relation[::-1],
    )


def transform_raw(raw: RawScenario, angle: float, shift: np.ndarray) -> RawScenario:
    """The same scene rotated by ``angle`` about the world origin and shifted by ``shift``."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def move(points: np.ndarray) -> np.ndarray:
        return points @ rot.T + shift

    moved = RawScenario(**raw.__dict__)
    moved.agent_position = move(raw.agent_position)
    moved.agent_velocity = raw.agent_velocity @ rot.T
    moved.agent_heading = raw.agent_heading + angle
    moved.lane_centerline_points = move(raw.lane_centerline_points)
    moved.polyline_points = move(raw.polyline_points)
    return moved


def graph(raw: RawScenario):
    return TargetBuilder(2)(build_graph(raw))


def tiny_model(**overrides) -> GAMDTP:
    torch.manual_seed(0)
    return GAMDTP(GAMDTPConfig(**{**TINY, **overrides})).eval()


def test_output_shapes_and_masks() -> None:
    raws = [make_raw(0), make_raw(1, num_agents=3, focal=False)]
    batch = Batch.from_data_list([graph(r) for r in raws])
    out = tiny_model()(batch)
    n = batch["agent"].num_nodes
    assert isinstance(out, GAMDTPOutput)
    assert out.proposal.shape == out.refinement.shape == (n, H, K, F, 2)
    assert out.logits.shape == out.score.shape == (n, H, K)
    assert torch.equal(out.valid_mask, batch["agent"].visible_mask[:, :H])
    invalid = ~out.valid_mask
    assert invalid.any()
    for tensor in (out.proposal, out.refinement, out.logits, out.score):
        assert torch.all(tensor[invalid] == 0) and torch.isfinite(tensor).all()
    assert torch.allclose(out.frame_position[out.valid_mask], batch["agent"].position[:, :H][out.valid_mask])


def test_rotating_and_translating_the_scene_moves_the_predictions() -> None:
    model = tiny_model()
    raw = make_raw(3)
    angle, shift = 2.1, np.array([-321.5, 77.25])
    pred = output_predictions(model(graph(raw)), graph(raw))
    moved = transform_raw(raw, angle, shift)
    out_moved = model(graph(moved))
    pred_moved = output_predictions(out_moved, graph(moved))
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    expected = pred.trajectories @ rot.T + torch.from_numpy(shift)
    assert torch.allclose(pred_moved.trajectories, expected, atol=2e-4), (
        (pred_moved.trajectories - expected).abs().max()
    )
    assert torch.allclose(pred_moved.probabilities, pred.probabilities, atol=1e-5)
    # the proposal too, and the (scene-frame) outputs rotate about the new origin
    out = model(graph(raw))
    rot32 = rot.float()
    assert torch.allclose(out_moved.proposal, out.proposal @ rot32.T, atol=2e-4)
    assert torch.allclose(out_moved.score, out.score, atol=1e-4)


@pytest.mark.parametrize("order", ["forward", "reverse", "bidirectional", "neighbourhood"])
def test_batched_equals_per_scene(order: str) -> None:
    model = tiny_model(agent_order=order, mode_order=order)
    graphs = [graph(make_raw(4)), graph(make_raw(5, num_agents=4, focal=False))]
    together = model(Batch.from_data_list(graphs))
    start = 0
    for g in graphs:
        alone = model(Batch.from_data_list([g]))
        rows = slice(start, start + g["agent"].num_nodes)
        assert torch.allclose(together.refinement[rows], alone.refinement, atol=1e-5)
        assert torch.allclose(together.score[rows], alone.score, atol=1e-5)
        start += g["agent"].num_nodes


@pytest.mark.slow
def test_predictions_at_a_step_ignore_later_steps() -> None:
    """Causality along time (what streaming inference needs): changing every state after step t0
    leaves all predictions made at steps <= t0 unchanged."""
    model = tiny_model()
    raw = make_raw(6)
    changed = RawScenario(**raw.__dict__)
    t0 = 2
    changed.agent_position = raw.agent_position.copy()
    changed.agent_position[:, t0 + 1 : H - 1] += np.random.default_rng(0).normal(0, 2, (raw.num_agents, H - t0 - 2, 2))
    changed.agent_velocity = raw.agent_velocity * 1.5
    changed.agent_velocity[:, : t0 + 1] = raw.agent_velocity[:, : t0 + 1]
    out, out_changed = model(graph(raw)), model(graph(changed))
    # both graphs share the origin (the focal agent at the current step is untouched)
    assert torch.allclose(out_changed.refinement[:, : t0 + 1], out.refinement[:, : t0 + 1], atol=1e-5)
    assert torch.allclose(out_changed.score[:, : t0 + 1], out.score[:, : t0 + 1], atol=1e-5)
    assert not torch.allclose(out_changed.refinement[:, t0 + 1 :], out.refinement[:, t0 + 1 :], atol=1e-3)


def test_output_predictions_world_coordinates_and_selection() -> None:
    raws = [make_raw(7), make_raw(8, num_agents=3)]
    batch = Batch.from_data_list([graph(r) for r in raws])
    out = tiny_model()(batch)
    pred = output_predictions(out, batch, yaw="diff")
    agent = batch["agent"]
    rows = (agent.scored_mask & agent.visible_mask[:, H - 1]).nonzero().flatten()
    track_ids = [track for scene in agent.track_id for track in scene]
    assert pred.track_ids == [track_ids[i] for i in rows.tolist()]
    assert pred.scenario_ids == ["scene7", "scene8"]
    origin = batch.origin[agent.batch[rows]].view(-1, 1, 1, 2)
    assert torch.allclose(pred.trajectories, out.refinement[rows, H - 1].double() + origin)
    assert pred.trajectories.dtype == torch.float64 and not pred.trajectories.requires_grad
    assert torch.allclose(pred.probabilities.sum(-1), torch.ones(len(rows), dtype=torch.float64))
    assert pred.yaw.shape == (len(rows), K, F)
    expected = yaw_from_current_step(
        out.refinement[rows, H - 1].double(), agent.position[rows, H - 1], agent.heading[rows, H - 1], "diff"
    )
    assert torch.allclose(pred.yaw, expected)
    keep_all = output_predictions(out, batch, keep_proposal_below=float("inf"))
    assert torch.allclose(keep_all.trajectories, out.proposal[rows, H - 1].double() + origin)


@pytest.mark.parametrize(
    "overrides",
    [{"fusion": "attention", "num_mamba_layers": 0}, {"fusion": "sum", "num_mamba_layers": 3}, {"use_score": False}],
)
def test_ablation_switches(overrides: dict) -> None:
    model = tiny_model(**overrides)
    out = model(graph(make_raw(9)))
    assert torch.isfinite(out.refinement).all()
    assert (out.score is None) == (not model.config.use_score)
    assert len(model.proposal.backbone.mamba_block.layers) == model.config.num_mamba_layers


def test_mode_anchors_shift_each_proposal_in_its_agent_frame() -> None:
    """With ``mode_anchor_std`` every proposal is the anchor-free proposal plus its mode's anchor,
    rotated into the agent's frame at ``t``; the initial anchors are straight lines from 0."""
    model = tiny_model(mode_anchor_std=2.0)
    anchors = model.mode_anchors.detach().clone()  # [K, F, 2]
    steps = torch.arange(1, F + 1).view(1, F, 1) / F
    torch.testing.assert_close(anchors, anchors[:, -1:] * steps)
    assert anchors[:, -1].norm(dim=-1).min() > 0
    g = graph(make_raw(6))
    with_anchors = model(g)
    with torch.no_grad():
        model.mode_anchors.zero_()
    without = model(g)
    valid = with_anchors.valid_mask
    cos, sin = with_anchors.frame_heading.cos(), with_anchors.frame_heading.sin()  # [N, H]
    rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # [N, H, 2, 2]
    expected = without.proposal + torch.einsum("nhij,kfj->nhkfi", rotation, anchors)
    torch.testing.assert_close(with_anchors.proposal[valid], expected[valid], atol=1e-4, rtol=0)
    assert not torch.allclose(with_anchors.refinement[valid], without.refinement[valid])
    decay, no_decay = parameter_groups(model, 1e-4)
    assert any(p is model.mode_anchors for p in no_decay["params"])


def test_mamba_defaults_merge_under_the_configured_arguments() -> None:
    """Every Mamba2 of the network takes ``MAMBA_DEFAULTS`` (expand 1) unless mamba_kwargs overrides it."""
    from gamdtp.layers.mamba2 import Mamba2

    def inner_sizes(model: GAMDTP) -> set[tuple[int, int]]:
        return {(m.d_inner // m.d_model, m.d_state) for m in model.modules() if isinstance(m, Mamba2)}

    assert MAMBA_DEFAULTS == {"expand": 1}
    assert inner_sizes(tiny_model(mamba_kwargs={"d_state": 4, "head_dim": 8})) == {(1, 4)}
    assert inner_sizes(tiny_model(mamba_kwargs={"d_state": 4, "head_dim": 8, "expand": 2})) == {(2, 4)}


def test_config_errors() -> None:
    with pytest.raises(ValueError, match="mode_anchor_std"):
        GAMDTPConfig(mode_anchor_std=0.0)
    with pytest.raises(ValueError, match="fusion"):
        GAMDTPConfig(fusion="gated")
    with pytest.raises(ValueError, match="divisible"):
        GAMDTPConfig(hidden_dim=10, num_heads=4)
    with pytest.raises(ValueError, match="historical steps"):
        GAMDTP(GAMDTPConfig(**{**TINY, "num_historical_steps": 20}))(graph(make_raw(0)))


@pytest.mark.slow
def test_overfitting_a_tiny_scene_drives_the_loss_down() -> None:
    torch.manual_seed(0)
    model = GAMDTP(GAMDTPConfig(**TINY)).train()
    batch = Batch.from_data_list([graph(make_raw(10)), graph(make_raw(11, num_agents=3))])
    agent = batch["agent"]
    loss_fn = GAMDTPLoss(score_target_max=10.0)
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(40):
        loss = loss_fn(model(batch), agent.target, agent.target_mask, agent.predict_mask, agent.batch)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        losses.append((loss.total.item(), loss.proposal.item() + loss.refinement.item()))
    assert all(math.isfinite(total) for total, _ in losses)
    assert losses[-1][1] < 0.3 * losses[0][1], losses
    assert losses[-1][0] < 0.5 * losses[0][0], losses


def test_single_agent_without_lanes_or_history() -> None:
    raw = make_raw(12, num_agents=1, num_lanes=1)
    empty_lanes = {
        "lane_ids": np.zeros(0, dtype=np.int64),
        "lane_centerline_offsets": np.zeros(1, dtype=np.int64),
        "lane_centerline_points": np.zeros((0, 2)),
        "polyline_offsets": np.zeros(1, dtype=np.int64),
        "polyline_points": np.zeros((0, 2)),
        **{name: np.zeros(0, dtype=np.int64) for name in ("polyline_lane", "polyline_side")},
        **{name: np.zeros(0, dtype=np.int64) for name in ("lane_type", "lane_is_intersection")},
        **{name: np.zeros(0, dtype=np.int64) for name in ("lane_turn_direction", "lane_traffic_control")},
        **{name: np.zeros((2, 0), dtype=np.int64) for name in ("lane_left", "lane_right")},
        **{name: np.zeros((2, 0), dtype=np.int64) for name in ("lane_predecessor", "lane_successor")},
    }
    visible = np.zeros_like(raw.agent_visible)
    visible[0, H - 2 :] = True  # seen at the last two historical steps and in the future
    raw = RawScenario(**{**raw.__dict__, **empty_lanes, "agent_visible": visible, "av_index": -1})
    raw.agent_position = np.where(visible[..., None], np.full((1, H + F, 2), 1234.5), np.nan)
    raw.agent_velocity = np.where(visible[..., None], np.zeros((1, H + F, 2)), np.nan)  # standing still
    raw.agent_heading = np.full(visible.shape, np.nan)  # heading unknown
    data = graph(raw)
    model = tiny_model().train()
    out = model(data)
    agent = data["agent"]
    loss = GAMDTPLoss()(out, agent.target, agent.target_mask, agent.predict_mask)
    loss.total.backward()
    assert out.valid_mask.sum() == 2 and loss.num_pairs == 1 and math.isfinite(loss.total.item())
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(grad).all() for grad in grads)


def real_samples(root) -> list:
    """One scenario of each dataset's real sample (read with the package's readers)."""
    from datamodules.readers.argoverse1 import read_argoverse1_scenario
    from datamodules.readers.av2 import read_av2_scenario
    from datamodules.readers.interaction import read_interaction_cases

    av2 = min((root / "av2" / "val").iterdir())
    av1 = min((root / "argoverse1" / "val" / "data").glob("*.csv"))
    interaction = min((root / "interaction" / "train").glob("*_train.csv"))
    return [
        read_av2_scenario(av2, split="val"),
        read_argoverse1_scenario(av1, split="val"),
        read_interaction_cases(interaction)[0],
    ]


@pytest.mark.slow
@pytest.mark.sample_data
def test_real_samples_forward_and_backward(sample_data) -> None:
    for raw in real_samples(sample_data):
        h, f = raw.num_historical_steps, raw.num_future_steps
        torch.manual_seed(0)
        model = GAMDTP(GAMDTPConfig(**{**TINY, "num_historical_steps": h, "num_future_steps": f})).train()
        data = graph(raw)
        out = model(Batch.from_data_list([data]))
        observed = raw.agent_visible[:, :h]
        n = int(observed.any(axis=1).sum())  # the graph keeps the agents seen in the history
        assert out.refinement.shape == (n, h, K, f, 2), raw.dataset
        assert int(out.valid_mask.sum()) == int(observed.sum()), raw.dataset
        agent = data["agent"]
        loss = GAMDTPLoss(joint=raw.dataset == "interaction")(out, agent.target, agent.target_mask, agent.predict_mask)
        loss.total.backward()
        assert loss.num_pairs > 0 and math.isfinite(loss.total.item()), raw.dataset
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None), raw.dataset
        pred = output_predictions(out, data)
        assert len(pred.track_ids) == int((agent.scored_mask & agent.visible_mask[:, h - 1]).sum()) > 0


@pytest.mark.parametrize("order", ["forward", "reverse", "bidirectional", "neighbourhood"])
def test_permuting_the_agents_permutes_the_predictions(order: str) -> None:
    """The agent Mamba runs in distance order, not row order, so the network is equivariant to
    the order in which a reader lists the agents, in every sequence order."""
    model = tiny_model(agent_order=order, mode_order=order)
    raw = make_raw(13, num_agents=6)
    order = np.array([3, 0, 5, 1, 4, 2])
    fields = ("agent_position", "agent_heading", "agent_velocity", "agent_visible", "agent_type", "agent_category")
    fields += ("agent_length", "agent_width", "agent_ids", "agent_scored")
    permuted = RawScenario(**{**raw.__dict__, **{name: getattr(raw, name)[order] for name in fields}})
    permuted.agent_track_ids = [raw.agent_track_ids[i] for i in order]
    permuted.focal_index = int(np.flatnonzero(order == raw.focal_index)[0])
    permuted.av_index = int(np.flatnonzero(order == raw.av_index)[0])
    out, out_permuted = model(graph(raw)), model(graph(permuted))
    assert torch.allclose(out_permuted.refinement, out.refinement[torch.from_numpy(order)], atol=1e-5)
    assert torch.allclose(out_permuted.logits, out.logits[torch.from_numpy(order)], atol=1e-5)


def test_random_scenes_give_finite_outputs_and_gradients() -> None:
    """Varied sizes (including no lanes, agents seen at one step) from the shared random scenes."""
    from raw_scenarios import random_raw

    model = tiny_model(num_historical_steps=5, num_future_steps=4).train()
    graphs = [graph(random_raw(seed)) for seed in range(8)]
    batch = Batch.from_data_list(graphs)
    assert min(g["lane"].num_nodes for g in graphs) == 0  # the draw includes a scene without lanes
    out = model(batch)
    agent = batch["agent"]
    loss = GAMDTPLoss(score_target_max=10.0)(out, agent.target, agent.target_mask, agent.predict_mask, agent.batch)
    loss.total.backward()
    assert torch.isfinite(out.refinement).all() and torch.isfinite(out.score).all()
    assert math.isfinite(loss.total.item()) and loss.num_pairs > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_gam_residual_reaches_every_fused_layer() -> None:
    from gamdtp.layers import GAMLayer

    for residual in ("paper", "single"):
        net = GAMDTP(
            hidden_dim=16, num_heads=2, num_rep=1, gam_residual=residual, mamba_kwargs={"d_state": 8, "head_dim": 8}
        )
        fused = [m for m in net.modules() if isinstance(m, GAMLayer) and m.fusion != "attention"]
        assert fused and all(m.residual == residual for m in fused)
