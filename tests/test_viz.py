"""gamdtp.viz: plot_scenario / plot_scenarios on generated scenes, and `gamdtp plot` end to end."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

pytest.importorskip("matplotlib")
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.collections import LineCollection
from raw_scenarios import hand_made_raw, random_raw
from synthetic_av2 import write_av2_scenario

from datamodules.benchmarks import make_source
from datamodules.graph import build_graph
from datamodules.scenario import POLYLINE_SIDES
from datamodules.transforms import TargetBuilder
from gamdtp.baselines import ConstantVelocity
from gamdtp.model import GAMDTPModule
from gamdtp.viz import mode_alphas, plot_scenario, plot_scenarios
from gamdtp.viz.cli import build_parser, load_model, main
from gamdtp.viz.plot import _lane_surfaces

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _scene(raw):
    return TargetBuilder(1)(build_graph(raw))


def _mode_lines(ax) -> list:
    return [line for line in ax.get_lines() if line.get_gid() == "mode"]


def _predicted_rows(data) -> np.ndarray:
    agent, current = data["agent"], int(data.num_historical_steps) - 1
    return ((agent.focal_mask | agent.scored_mask) & agent.visible_mask[:, current]).nonzero().flatten().numpy()


def _random_modes(data, k: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    n, f = data["agent"].num_nodes, data["agent"].target.shape[2]
    trajectories = torch.randn(n, k, f, 2, generator=generator) * 10  # [N, K, F, 2]
    probabilities = torch.softmax(torch.randn(n, k, generator=generator) * 2, dim=-1)  # [N, K]
    return trajectories, probabilities


def _match(line, candidates: np.ndarray) -> int:
    """Index of the candidate [C, F, 2] equal to the line's points after its start."""
    xy = np.asarray(line.get_xydata())[1:]  # [F, 2]
    errors = np.abs(candidates - xy[None]).reshape(len(candidates), -1).max(-1)  # [C]
    assert errors.min() < 1e-6, "a mode line matches no predicted trajectory"
    return int(errors.argmin())


def test_scene_without_prediction_draws_map_agents_scale_and_no_modes():
    data = _scene(hand_made_raw())
    ax = plot_scenario(data)
    assert isinstance(ax, matplotlib.axes.Axes)
    assert _mode_lines(ax) == []
    assert ax.get_aspect() == 1.0
    assert any(artist.get_gid() == "scale_bar" for artist in ax.artists)
    assert "hand-made" in ax.figure.get_suptitle()
    # the history of every agent is one line, in world coordinates (origin added back)
    h = int(data.num_historical_steps)
    world = (data["agent"].position.double() + data.origin.view(1, 1, 2)).numpy()  # [N, T, 2]
    visible = data["agent"].visible_mask.numpy()
    histories = [c for c in ax.collections if isinstance(c, LineCollection) and c.get_zorder() == 3]
    assert len(histories) == 1
    drawn = histories[0].get_segments()
    assert len(drawn) == data["agent"].num_nodes
    expected = {tuple(np.round(world[i, t], 6)) for i in range(len(world)) for t in range(h) if visible[i, t]}
    got = {tuple(np.round(p, 6)) for segment in drawn for p in segment if np.isfinite(p).all()}
    assert got == expected


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_lane_polylines_are_rebuilt_from_the_pieces(seed: int):
    """Every raw polyline with two points or more comes back as one drawn line, point for point."""
    raw = random_raw(seed)
    data = _scene(raw)
    ax = plot_scenario(data, legend=False)
    lanes = [c for c in ax.collections if isinstance(c, LineCollection) and c.get_zorder() == 1]
    drawn = [np.asarray(s) for c in lanes for s in c.get_segments()]
    offsets = raw.polyline_offsets
    expected = [raw.polyline_points[a:b] for a, b in itertools.pairwise(offsets) if b - a >= 2]
    assert len(drawn) == len(expected)
    for line in expected:  # float32 origin-relative storage: millimetre agreement
        assert any(len(d) == len(line) and np.allclose(d, line, atol=1e-3) for d in drawn)
    center = POLYLINE_SIDES.index("center")
    dashed = [c for c in lanes if c.get_linestyle()[0][1] is not None]
    num_centerlines = sum(
        1 for i, (a, b) in enumerate(itertools.pairwise(offsets)) if b - a >= 2 and raw.polyline_side[i] == center
    )
    assert sum(len(c.get_segments()) for c in dashed) == num_centerlines


def test_lane_surface_runs_along_the_left_boundary_and_back_along_the_right():
    left_side, center_side, right_side = (POLYLINE_SIDES.index(s) for s in ("left", "center", "right"))
    left = np.array([[0.0, 1.0], [5.0, 1.0], [10.0, 1.0]])
    right_reversed = np.array([[10.0, -1.0], [0.0, -1.0]])
    center = np.array([[0.0, 0.0], [10.0, 0.0]])
    lines = [left, right_reversed, center, left + 5, left + 9]
    (surface,) = _lane_surfaces(lines, [left_side, right_side, center_side, left_side, left_side], [0, 0, 0, 1, 1])
    np.testing.assert_allclose(surface, [[0, 1], [5, 1], [10, 1], [10, -1], [0, -1]])


def test_one_surface_per_lane_with_one_left_and_one_right_boundary(tmp_path: Path):
    """On a generated Argoverse 2 scene (every lane has both boundaries) and on random scenes."""
    write_av2_scenario(tmp_path / "val", seed=6, split="val", num_lanes_across=3)
    source = make_source("av2", tmp_path, "val")
    left_side, right_side = POLYLINE_SIDES.index("left"), POLYLINE_SIDES.index("right")
    generated = source.read(source.keys()[0])
    counts = []
    for raw in [generated, random_raw(1), random_raw(4)]:
        drawable = np.diff(raw.polyline_offsets) >= 2  # [P]
        expected = sum(
            1
            for lane in range(len(raw.lane_ids))
            if all(
                np.count_nonzero(drawable & (raw.polyline_lane == lane) & (raw.polyline_side == side)) == 1
                for side in (left_side, right_side)
            )
        )
        ax = plot_scenario(_scene(raw), legend=False)
        surfaces = [c for c in ax.collections if c.get_zorder() == 0.5]
        assert sum(len(c.get_paths()) for c in surfaces) == expected
        counts.append(expected)
    assert counts[0] == len(generated.lane_ids) > 0


@pytest.mark.parametrize("frame", ["world", "agent"])
@pytest.mark.parametrize("seed", [0, 5])
def test_tuple_prediction_one_line_per_mode_and_alpha_follows_probability(frame: str, seed: int):
    data = _scene(random_raw(seed))
    k = 4
    trajectories, probabilities = _random_modes(data, k, seed)
    rows = _predicted_rows(data)
    ax = plot_scenario(data, (trajectories, probabilities), frame=frame)
    lines = _mode_lines(ax)
    assert len(lines) == k * len(rows)
    if frame != "world":
        return
    candidates = (trajectories[rows].double() + data.origin.view(1, 1, 1, 2)).reshape(-1, trajectories.shape[2], 2)
    alpha = np.full(len(candidates), np.nan)
    for line in lines:
        alpha[_match(line, candidates.numpy())] = line.get_alpha()
    alpha = alpha.reshape(len(rows), k)
    p = probabilities[rows].numpy()
    assert np.isfinite(alpha).all()
    for a in range(len(rows)):
        assert np.argsort(alpha[a]).tolist() == np.argsort(p[a]).tolist()
        assert alpha[a].max() == pytest.approx(1.0)


def test_mode_alphas_monotone_and_bounded():
    p = np.array([[0.1, 0.6, 0.3], [0.0, 0.5, 0.5]])
    alpha = mode_alphas(p)
    assert alpha[0].argsort().tolist() == [0, 2, 1]
    assert alpha[0, 1] == pytest.approx(1.0) and alpha[1, 0] == pytest.approx(0.2)
    assert ((alpha >= 0.2) & (alpha <= 1.0)).all()


def test_agent_frame_puts_the_agent_at_the_origin_heading_along_x():
    """A mode straight ahead along the agent's heading ends on the +x axis, at its length."""
    data = _scene(random_raw(7))
    agent, current = data["agent"], int(data.num_historical_steps) - 1
    row = 0  # the focal agent of random_raw, visible at the current step
    heading = float(agent.heading[row, current])
    distance = torch.arange(1, int(data.num_future_steps) + 1, dtype=torch.float32) * 2.0  # [F]
    ahead = agent.position[row, current] + distance[:, None] * torch.tensor([math.cos(heading), math.sin(heading)])
    trajectories = torch.zeros(agent.num_nodes, 1, int(data.num_future_steps), 2)
    trajectories[row, 0] = ahead
    probabilities = torch.ones(agent.num_nodes, 1)
    ax = plot_scenario(data, (trajectories, probabilities), frame="agent", agent=row)
    line = next(line for line in _mode_lines(ax) if np.allclose(line.get_xydata()[0], 0, atol=1e-4))
    xy = np.asarray(line.get_xydata())  # [F + 1, 2]
    np.testing.assert_allclose(xy[1:, 0], distance.numpy(), atol=1e-3)
    np.testing.assert_allclose(xy[1:, 1], 0.0, atol=1e-3)
    xlim, ylim = ax.get_xlim(), ax.get_ylim()
    assert xlim[0] < 0 < xlim[1] and ylim[0] < 0 < ylim[1]


def test_agent_frame_of_an_agent_unseen_at_the_current_step_uses_its_last_observation():
    for seed in range(20):
        data = _scene(random_raw(seed))
        agent, h = data["agent"], int(data.num_historical_steps)
        rows = (~agent.visible_mask[:, h - 1]).nonzero().flatten()
        if len(rows):
            break
    row = int(rows[0])
    last = int(agent.visible_mask[row, :h].nonzero().flatten()[-1])
    ax = plot_scenario(data, frame="agent", agent=row, radius=10.0)
    assert ax.get_xlim() == pytest.approx((-10.0, 10.0)) and ax.get_ylim() == pytest.approx((-10.0, 10.0))
    history = next(c for c in ax.collections if isinstance(c, LineCollection) and c.get_zorder() == 3)
    # the agent's own history passes through the frame origin at its last observed step
    points = np.concatenate([s for s in history.get_segments()])
    assert np.isclose(points, 0.0, atol=1e-4).all(-1).any()
    assert last < h - 1


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_default_window_holds_the_scored_agents_and_an_explicit_agent_zooms_in(seed: int):
    data = _scene(random_raw(seed))
    agent = data["agent"]
    world = (agent.position.double() + data.origin.view(1, 1, 2)).numpy()  # [N, T, 2]
    visible = agent.visible_mask.numpy()
    trajectories, probabilities = _random_modes(data, 2, seed)
    predicted_world = (trajectories.double() + data.origin.view(1, 1, 1, 2)).numpy()  # [N, K, F, 2]

    def inside(ax, points: np.ndarray) -> bool:
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        return bool(((points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)).all())

    whole = plot_scenario(data, (trajectories, probabilities))
    emphasised = (agent.focal_mask | agent.scored_mask).numpy()
    assert inside(whole, world[emphasised][visible[emphasised]])
    assert inside(whole, predicted_world[_predicted_rows(data)].reshape(-1, 2))
    row = int(_predicted_rows(data)[-1])
    zoomed = plot_scenario(data, (trajectories, probabilities), agent=row)
    assert inside(zoomed, world[row][visible[row]]) and inside(zoomed, predicted_world[row].reshape(-1, 2))
    width = np.diff(zoomed.get_xlim())[0]
    assert 50.0 <= width <= np.diff(whole.get_xlim())[0] + 1e-9


def test_predictions_record_draws_the_same_modes_as_the_forecast_tuple():
    scenes = [_scene(random_raw(seed)) for seed in (0, 3)]
    batch = Batch.from_data_list(scenes)
    model = ConstantVelocity(num_historical_steps=5, num_future_steps=4)
    trajectories, probabilities = _random_modes(batch, 3)
    predictions = model.to_predictions(batch, trajectories, probabilities, model.submitted_agents(batch))
    for index, data in enumerate(scenes):
        rows = (batch["agent"].batch == index).nonzero().flatten()
        own = (trajectories[rows], probabilities[rows])
        from_tuple = [np.asarray(line.get_xydata()) for line in _mode_lines(plot_scenario(data, own))]
        from_record = [np.asarray(line.get_xydata()) for line in _mode_lines(plot_scenario(data, predictions))]
        assert len(from_tuple) == len(from_record) == 3 * len(_predicted_rows(data))
        single = Batch.from_data_list([data])
        from_batch = [np.asarray(line.get_xydata()) for line in _mode_lines(plot_scenario(single, predictions))]
        assert [xy.round(4).tobytes() for xy in from_batch] == [xy.round(4).tobytes() for xy in from_record]
        assert sorted(xy.round(4).tobytes() for xy in from_tuple) == sorted(xy.round(4).tobytes() for xy in from_record)


def test_bad_inputs_are_named():
    data = _scene(random_raw(2))
    trajectories, probabilities = _random_modes(data, 2)
    with pytest.raises(ValueError, match="trajectories must be"):
        plot_scenario(data, (trajectories[1:], probabilities[1:]))
    with pytest.raises(ValueError, match="frame must be"):
        plot_scenario(data, frame="ego")
    with pytest.raises(ValueError, match="agent=99"):
        plot_scenario(data, agent=99)
    with pytest.raises(ValueError, match="plot_scenarios"):
        plot_scenario(Batch.from_data_list([data, data]))


def test_plot_scenarios_grid_and_radius():
    scenes = [_scene(random_raw(seed)) for seed in range(4)]
    figure = plot_scenarios(scenes, ncols=3, radius=15.0, frame="agent")
    axes = figure.get_axes()
    assert len(axes) == 6 and sum(ax.axison for ax in axes) == 4
    for ax in axes[:4]:
        assert ax.get_xlim() == pytest.approx((-15.0, 15.0))
    assert len(figure.legends) == 1


def _joint_scene(seed: int):
    """A generated scene with at least two predicted agents, read as an INTERACTION (joint) scene."""
    for candidate in range(seed, seed + 50):
        data = _scene(random_raw(candidate))
        if len(_predicted_rows(data)) >= 2:
            data.dataset = "interaction"
            return data
    raise AssertionError("no generated scene with two predicted agents")


def _legend_labels(ax) -> list[str]:
    legend = ax.figure.legends[0] if ax.figure.legends else ax.get_legend()
    return [text.get_text() for text in legend.get_texts()]


def test_joint_modes_have_one_colour_each_and_their_probability_in_the_legend():
    data = _joint_scene(0)
    k = 4
    trajectories, probabilities = _random_modes(data, k, seed=1)
    rows = _predicted_rows(data)
    ax = plot_scenario(data, (trajectories, probabilities), frame="world")
    candidates = (trajectories[rows].double() + data.origin.view(1, 1, 1, 2)).reshape(-1, trajectories.shape[2], 2)
    colour, alpha = {}, {}
    for line in _mode_lines(ax):
        agent, mode = divmod(_match(line, candidates.numpy()), k)
        colour[agent, mode] = matplotlib.colors.to_hex(line.get_color())
        alpha[agent, mode] = line.get_alpha()
    assert len(colour) == k * len(rows)
    for mode in range(k):  # the same colour and opacity for every agent of a joint mode ...
        assert len({colour[a, mode] for a in range(len(rows))}) == 1
        assert len({round(alpha[a, mode], 9) for a in range(len(rows))}) == 1
    assert len({colour[0, mode] for mode in range(k)}) == k  # ... and one colour per joint mode
    joint_p = probabilities[rows].double().mean(0).numpy()  # [K]
    labels = _legend_labels(ax)
    expected = [f"joint mode {m + 1}: p = {joint_p[m]:.2f}" for m in np.argsort(-joint_p, kind="stable")]
    assert [label for label in labels if label.startswith("joint mode ")] == expected
    assert any("mean over agents" in label for label in labels)
    assert not [t for t in ax.texts if t.get_gid() == "mode_probability"]  # the legend holds the probabilities
    # the marginal colouring of the same scene: orange / purple by agent, labels p=...
    marginal = plot_scenario(data, (trajectories, probabilities), joint=False)
    assert {matplotlib.colors.to_hex(line.get_color()) for line in _mode_lines(marginal)} <= {"#ff7f0e", "#9467bd"}


def test_predictions_are_drawn_above_the_agent_boxes_and_below_the_ground_truth():
    data = _scene(random_raw(0))
    ax = plot_scenario(data, _random_modes(data, 3))
    boxes = [c for c in ax.collections if isinstance(c, matplotlib.collections.PolyCollection) and c.get_zorder() > 1]
    assert boxes
    truth = [c for c in ax.collections if c.get_gid() == "ground_truth"]
    lowest_mode = min(line.get_zorder() for line in _mode_lines(ax))
    highest_mode = max(line.get_zorder() for line in _mode_lines(ax))
    assert max(c.get_zorder() for c in boxes) < lowest_mode
    assert all(c.get_zorder() > highest_mode for c in truth)


def test_marginal_probability_labels_say_what_they_are_and_the_title_names_the_folder():
    data = _scene(random_raw(5))
    ax = plot_scenario(data, _random_modes(data, 3))
    labels = [t.get_text() for t in ax.texts if t.get_gid() == "mode_probability"]
    assert labels and all(label.startswith("p=") for label in labels)
    assert any("p=, opacity: mode probability" in label for label in _legend_labels(ax))
    title = ax.figure.get_suptitle()
    assert title.startswith(f"av2 {data.scenario_id}") and title.endswith(f"\nread from {data.split}/")


def test_plot_scenarios_of_joint_scenes_give_each_panel_its_probabilities():
    scenes = [_joint_scene(seed) for seed in (0, 10)]
    predictions = [_random_modes(scene, 3, seed) for seed, scene in enumerate(scenes)]
    figure = plot_scenarios(scenes, predictions, ncols=2)
    shared = [text.get_text() for text in figure.legends[0].get_texts()]
    assert [label for label in shared if label.startswith("joint mode ")] == [
        "joint mode 1",
        "joint mode 2",
        "joint mode 3",
    ]
    for ax, scene, (_, probabilities) in zip(figure.get_axes(), scenes, predictions):
        joint_p = probabilities[_predicted_rows(scene)].double().mean(0).numpy()
        panel = [text.get_text() for text in ax.get_legend().get_texts()]
        assert f"joint mode {int(joint_p.argmax()) + 1}: p = {joint_p.max():.2f}" == panel[1]


# ---------------------------------------------------------------------------------------------
# gamdtp plot


def _run(capsys, dataset: str, root: Path, split: str, *options: str) -> tuple[int, list[str], str]:
    """``gamdtp plot`` in this process: exit code, printed paths, stderr."""
    code = main(["--dataset", dataset, "--root", str(root), "--split", split, *options])
    captured = capsys.readouterr()
    return code, captured.out.split(), captured.err


def _assert_pngs(paths: list[str], output: Path) -> None:
    assert paths
    for path in map(Path, paths):
        assert path.parent == output and path.suffix == ".png"
        assert path.read_bytes()[:8] == PNG_MAGIC


BASELINE = ("--model", "gamdtp.baselines.ConstantVelocity")


@pytest.mark.slow
def test_cli_constant_velocity_on_generated_av2(tmp_path: Path, capsys):
    root = tmp_path / "av2"
    ids = [write_av2_scenario(root / "val", seed=seed, split="val").name for seed in (1, 2)]
    output = tmp_path / "plots"
    code, paths, err = _run(
        capsys, "av2", root, "val", *BASELINE, "--output", str(output), "--frame", "agent", "--dpi", "60"
    )
    assert code == 0, err
    assert sorted(Path(p).name for p in paths) == sorted(f"av2_val_{i}.png" for i in ids)
    _assert_pngs(paths, output)
    cached = tmp_path / "cached"
    code, paths, err = _run(
        capsys,
        "av2",
        root,
        "val",
        "--scenario",
        ids[1],
        "--cache-dir",
        str(tmp_path / "cache"),
        "--output",
        str(cached),
    )
    assert code == 0, err
    assert [Path(p).name for p in paths] == [f"av2_val_{ids[1]}.png"]
    _assert_pngs(paths, cached)
    code, _, err = _run(capsys, "av2", root, "val", "--scenario", "nope", "--output", str(output))
    assert code == 2 and "no scenario 'nope'" in err
    code, _, err = _run(capsys, "av2", root, "val", "--model", "torch.nn.Linear")
    assert code == 2 and "ForecastingModule" in err


TINY_GAMDTP = {"hidden_dim": 16, "num_heads": 2, "num_modes": 3, "num_rep": 1, "lane_hops": 1, "history_window": 10}
TINY_GAMDTP |= {"prediction_window": 5, "mamba_kwargs": {"d_state": 8, "head_dim": 8, "chunk_size": 8}}


def test_cli_reports_a_skipped_scenario_and_draws_the_rest(tmp_path: Path, capsys, monkeypatch):
    from datamodules.errors import ScenarioSkipped
    from datamodules.sources import AV2Source

    root = tmp_path / "av2"
    ids = [write_av2_scenario(root / "val", seed=seed, split="val").name for seed in (4, 5)]
    read = AV2Source.read

    def read_or_skip(self, key):
        if key == ids[0]:
            raise ScenarioSkipped(self.path(key), "nothing to predict")
        return read(self, key)

    monkeypatch.setattr(AV2Source, "read", read_or_skip)
    code, paths, err = _run(capsys, "av2", root, "val", "--output", str(tmp_path / "plots"), "--dpi", "40")
    assert code == 0, err
    assert [Path(p).name for p in paths] == [f"av2_val_{ids[1]}.png"]
    assert f"skipped {ids[0]}" in err and "nothing to predict" in err


@pytest.mark.slow
def test_cli_gamdtp_checkpoint(tmp_path: Path, capsys):
    """A GAMDTPModule checkpoint (Lightning layout, loaded with weights_only=True) draws its K modes."""
    import lightning

    root = tmp_path / "av2"
    scenario = write_av2_scenario(root / "val", seed=3, split="val").name
    model = GAMDTPModule(**TINY_GAMDTP)
    checkpoint = tmp_path / "tiny.ckpt"
    torch.save(
        {
            "state_dict": model.state_dict(),
            "hyper_parameters": dict(model.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        checkpoint,
    )
    output = tmp_path / "plots"
    options = ("--scenario", scenario, "--checkpoint", str(checkpoint), "--output", str(output), "--dpi", "60")
    code, paths, err = _run(capsys, "av2", root, "val", *options)
    assert code == 0, err
    _assert_pngs(paths, output)
    args = build_parser().parse_args(["--dataset", "av2", "--root", str(root), "--split", "val", *options])
    loaded = load_model(args, "av2", 50, 60)
    assert isinstance(loaded, GAMDTPModule) and not loaded.training
    for name, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    with pytest.raises(ValueError, match="num_future_steps=60"):
        load_model(args, "av2", 50, 30)


SAMPLE_SPLITS = {"av2": "val", "argoverse1": "train", "interaction": "train"}


@pytest.mark.parametrize("dataset", sorted(SAMPLE_SPLITS))
def test_cli_real_samples(dataset: str, sample_data: Path, tmp_path: Path, capsys):
    root = sample_data / dataset
    split = SAMPLE_SPLITS[dataset]
    keys = make_source(dataset, root, split).keys()[:2]
    output = tmp_path / dataset
    code, paths, err = _run(
        capsys, dataset, root, split, "--scenario", *keys, *BASELINE, "--output", str(output), "--dpi", "50"
    )
    assert code == 0, err
    assert len(paths) == len(keys)
    _assert_pngs(paths, output)
