"""The synthetic Argoverse 2 generator: real-format files, a connected road network, realistic motion.

Every expectation is derived from the generated data or from the generator's declared constants
(lane width, noise levels, speed and acceleration limits), never from particular numbers of a scene.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from datamodules import synthetic
from datamodules.graph import build_graph
from datamodules.readers.av2 import read_av2_scenario
from datamodules.scenario import AGENT_CATEGORIES, AGENT_TYPES, RawScenario
from datamodules.transforms import TargetBuilder

map_api = pytest.importorskip("av2.map.map_api")
NUM_SCENES = 10
H, T = synthetic.NUM_HISTORICAL_STEPS, synthetic.NUM_STEPS
VEHICLE = AGENT_TYPES.index("vehicle")


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic_av2")
    synthetic.write_synthetic_av2_split(root, "train", NUM_SCENES, seed=3)
    synthetic.write_synthetic_av2_split(root, "test", 2, seed=3)
    return root


@pytest.fixture(scope="module")
def scenarios(root: Path) -> list[RawScenario]:
    return [read_av2_scenario(folder, split="train") for folder in sorted((root / "train").iterdir())]


@pytest.fixture(scope="module")
def scenes() -> list[synthetic.Scene]:
    return [synthetic.generate_scene(seed) for seed in range(NUM_SCENES)]


def _segment_distance(points: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """``[P]`` distance from each point to the nearest segment of any polyline."""
    starts = np.concatenate([line[:-1] for line in polylines])  # [S, 2]
    ends = np.concatenate([line[1:] for line in polylines])  # [S, 2]
    delta = ends - starts  # [S, 2]
    u = ((points[:, None] - starts) * delta).sum(-1) / np.maximum((delta * delta).sum(-1), 1e-12)  # [P, S]
    closest = starts + np.clip(u, 0.0, 1.0)[..., None] * delta  # [P, S, 2]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def _centerlines(raw: RawScenario) -> list[np.ndarray]:
    offsets = raw.lane_centerline_offsets
    return [raw.lane_centerline_points[offsets[i] : offsets[i + 1]] for i in range(raw.num_lanes)]


def _moving_tracks(raw: RawScenario, types: tuple[str, ...] = ("vehicle",)) -> list[int]:
    wanted = [AGENT_TYPES.index(name) for name in types]
    return [n for n in range(raw.num_agents) if raw.agent_type[n] in wanted and raw.agent_visible[n].sum() >= 3]


# --- the files -----------------------------------------------------------------------------


@pytest.mark.slow
def test_layout_schema_and_av2_loading(root: Path, scenarios: list[RawScenario]) -> None:
    folders = sorted((root / "train").iterdir())
    assert len(folders) == NUM_SCENES
    for folder, raw in zip(folders, scenarios):
        parquet = folder / f"scenario_{folder.name}.parquet"
        archive = folder / f"log_map_archive_{folder.name}.json"
        assert sorted(p.name for p in folder.iterdir()) == sorted([parquet.name, archive.name])
        assert pq.read_schema(parquet).remove_metadata() == synthetic.SCHEMA
        static_map = map_api.ArgoverseStaticMap.from_json(archive)
        content = json.loads(archive.read_text())
        assert len(static_map.vector_lane_segments) == len(content["lane_segments"]) == raw.num_lanes
        assert len(static_map.vector_pedestrian_crossings) == len(content["pedestrian_crossings"]) > 0
        assert len(static_map.vector_drivable_areas) == len(content["drivable_areas"]) > 0
        assert raw.scenario_id == folder.name and raw.av_index >= 0 and raw.focal_index >= 0
        assert raw.agent_track_ids[raw.av_index] == "AV"
        assert np.allclose(np.diff(raw.timestamps), synthetic.DT)


def test_av2_loader_agrees(root: Path) -> None:
    serialization = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
    folder = min((root / "train").iterdir())
    scenario = serialization.load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
    table = pq.read_table(folder / f"scenario_{folder.name}.parquet").to_pandas()
    assert len(scenario.tracks) == table["track_id"].nunique()
    assert scenario.focal_track_id == table["focal_track_id"].iloc[0]
    assert len(scenario.timestamps_ns) == synthetic.NUM_STEPS


def test_test_split_has_only_the_observed_steps(root: Path) -> None:
    for folder in sorted((root / "test").iterdir()):
        table = pq.read_table(folder / f"scenario_{folder.name}.parquet").to_pandas()
        assert table["timestep"].max() == H - 1 and table["observed"].all()
        assert (table["num_timestamps"] == T).all()
        raw = read_av2_scenario(folder, split="test")
        assert raw.agent_visible[raw.focal_index, H - 1]
        assert not raw.agent_visible[:, H:].any()


def test_deterministic_and_splits_differ(tmp_path: Path) -> None:
    first = synthetic.write_synthetic_av2_split(tmp_path / "a", "train", 2, seed=11)
    again = synthetic.write_synthetic_av2_split(tmp_path / "b", "train", 2, seed=11)
    other = synthetic.write_synthetic_av2_split(tmp_path / "c", "val", 2, seed=11)
    assert [f.name for f in first] == [f.name for f in again]
    for x, y in zip(first, again):
        for name in (f"scenario_{x.name}.parquet", f"log_map_archive_{x.name}.json"):
            assert (x / name).read_bytes() == (y / name).read_bytes()
    assert not {f.name for f in first} & {f.name for f in other}


# --- the road network ----------------------------------------------------------------------


def test_lanes_connect_and_neighbours_share_boundaries(root: Path) -> None:
    folder = min((root / "train").iterdir())
    lanes = map_api.ArgoverseStaticMap.from_json(folder / f"log_map_archive_{folder.name}.json").vector_lane_segments
    joins = 0
    for lane in lanes.values():
        for successor_id in lane.successors:
            successor = lanes[successor_id]
            assert lane.id in successor.predecessors
            for side in ("left_lane_boundary", "right_lane_boundary"):
                np.testing.assert_allclose(
                    getattr(lane, side).xyz[-1, :2], getattr(successor, side).xyz[0, :2], atol=2e-3
                )
            joins += 1
        for side, other_side in (("left", "right"), ("right", "left")):
            neighbour_id = getattr(lane, f"{side}_neighbor_id")
            if neighbour_id is None:
                continue
            neighbour = lanes[neighbour_id]
            assert getattr(neighbour, f"{other_side}_neighbor_id") == lane.id
            own = getattr(lane, f"{side}_lane_boundary").xyz[:, :2]
            shared = getattr(neighbour, f"{other_side}_lane_boundary").xyz[:, :2]
            assert _segment_distance(own, [shared]).max() < 0.05
    assert joins >= len(lanes) - 8  # only the outermost segments of the four arms have no successor


def test_intersection_has_straight_left_and_right_lanes(scenarios: list[RawScenario]) -> None:
    for raw in scenarios:
        turns = []
        for row, centerline in enumerate(_centerlines(raw)):
            if raw.lane_is_intersection[row] != 1:
                continue
            start, end = centerline[1] - centerline[0], centerline[-1] - centerline[-2]
            turns.append(np.degrees(np.arctan2(start[0] * end[1] - start[1] * end[0], np.dot(start, end))))
            predecessors = raw.lane_predecessor[0, raw.lane_predecessor[1] == row]
            successors = raw.lane_successor[0, raw.lane_successor[1] == row]
            assert len(predecessors) == 1 and len(successors) == 1
            assert raw.lane_is_intersection[predecessors[0]] == 0 and raw.lane_is_intersection[successors[0]] == 0
        turns = np.array(turns)
        assert (np.abs(turns) < 30).any() and (turns > 60).any() and (turns < -60).any()
        assert raw.lane_is_intersection.sum() < raw.num_lanes


def test_roads_curve(scenarios: list[RawScenario]) -> None:
    curved = 0
    for raw in scenarios:
        for row, centerline in enumerate(_centerlines(raw)):
            if raw.lane_is_intersection[row] == 0:
                delta = np.diff(centerline, axis=0)
                change = np.abs(np.diff(np.unwrap(np.arctan2(delta[:, 1], delta[:, 0])))).sum()
                curved += change > np.radians(10)
    assert curved > 0


# --- the agents ----------------------------------------------------------------------------


def test_categories(scenarios: list[RawScenario]) -> None:
    for raw in scenarios:
        category = raw.agent_category
        assert (category == AGENT_CATEGORIES.index("focal")).sum() == 1
        assert category[raw.focal_index] == AGENT_CATEGORIES.index("focal")
        assert category[raw.av_index] == AGENT_CATEGORIES.index("unscored") and raw.agent_visible[raw.av_index].all()
        chosen = np.flatnonzero(np.isin(category, [AGENT_CATEGORIES.index("scored"), AGENT_CATEGORIES.index("focal")]))
        assert (raw.agent_type[chosen] == VEHICLE).all()
        assert raw.agent_visible[chosen][:, H - 1 :].all()
        fragments = category == AGENT_CATEGORIES.index("track_fragment")
        assert (raw.agent_visible[fragments].sum(axis=1) < raw.agent_visible[~fragments].sum(axis=1).min()).all()
    types = {AGENT_TYPES[t] for raw in scenarios for t in raw.agent_type}
    assert {"vehicle", "pedestrian"} <= types


def test_vehicles_stay_on_lanes_and_change_lanes(scenarios: list[RawScenario]) -> None:
    noise = 4 * (synthetic.TRACKING_DRIFT + synthetic.POSITION_NOISE)
    between_lanes = 0
    for raw in scenarios:
        centerlines = _centerlines(raw)
        for n in _moving_tracks(raw, ("vehicle", "cyclist")):
            distance = _segment_distance(raw.agent_position[n][raw.agent_visible[n]], centerlines)
            assert distance.max() < synthetic.LANE_WIDTH / 2 + noise
            between_lanes += (distance > synthetic.LANE_WIDTH / 2 - noise).sum()
    assert between_lanes > 0  # some vehicles change lanes (half-way they are between two lanes)


def test_speeds_and_accelerations_are_realistic(scenes: list[synthetic.Scene]) -> None:
    accelerations = []
    for scene in scenes:
        for track in scene.true_tracks:
            steps = np.flatnonzero(track.visible)
            if track.object_type == "pedestrian" or len(steps) < 3:
                continue
            assert np.all(np.diff(steps) == 1)  # tracks do not blink
            speed = np.linalg.norm(track.velocity[steps], axis=1)
            assert speed.min() >= 0 and speed.max() <= synthetic.MAX_SPEED
            distance = np.linalg.norm(np.diff(track.position[steps], axis=0), axis=1)
            # positions are interpolated on routes sampled every 0.5 m: chords and arcs differ by < 1 mm
            np.testing.assert_allclose(distance, (speed[1:] + speed[:-1]) / 2 * synthetic.DT, atol=1e-3)
            accelerations.append(np.diff(speed) / synthetic.DT)
    acceleration = np.concatenate(accelerations)
    assert acceleration.max() <= synthetic.MAX_ACCELERATION + 1e-9
    assert acceleration.min() >= -synthetic.MAX_DECELERATION - 1e-9
    assert np.percentile(np.abs(acceleration), 99) < synthetic.MAX_DECELERATION / 2  # hard braking is rare
    assert acceleration.min() < -1.0 and acceleration.max() > 1.0  # vehicles brake and accelerate


def test_measurements_agree_with_motion(scenarios: list[RawScenario]) -> None:
    """Heading, velocity and position columns agree within the declared noise levels."""
    drift_step = synthetic.TRACKING_DRIFT * np.sqrt(
        2 * (1 - 0.95**2)
    )  # tracking error change over 2 steps (upper bound)
    normalised, velocity_error = [], []
    for raw in scenarios:
        for n in _moving_tracks(raw):
            visible = raw.agent_visible[n]
            inner = visible[1:-1] & visible[:-2] & visible[2:]  # [T - 2]
            displacement = raw.agent_position[n, 2:] - raw.agent_position[n, :-2]  # [T - 2, 2]
            length = np.linalg.norm(displacement, axis=1)
            speed = np.linalg.norm(raw.agent_velocity[n, 1:-1], axis=1)
            moving = inner & (speed > 2.0)
            angle = np.arctan2(displacement[:, 1], displacement[:, 0]) - raw.agent_heading[n, 1:-1]
            angle = np.abs(np.arctan2(np.sin(angle), np.cos(angle)))
            expected = np.sqrt(
                synthetic.HEADING_NOISE**2 + (2 * synthetic.POSITION_NOISE**2 + drift_step**2) / length**2
            )
            normalised.append((angle / expected)[moving])
            velocity_error.append(np.abs(length / (2 * synthetic.DT) - speed)[moving])
    normalised = np.concatenate(normalised)
    assert len(normalised) > 1000
    assert np.median(normalised) < 1.0 and np.percentile(normalised, 99.9) < 6.0
    noise = np.sqrt(
        2 * synthetic.VELOCITY_NOISE**2 + (2 * synthetic.POSITION_NOISE**2 + drift_step**2) / (2 * synthetic.DT) ** 2
    )
    # speed along a 2-step chord of a curve or with acceleration differs by much less than the noise
    assert np.median(np.concatenate(velocity_error)) < 2 * noise


def test_constant_velocity_error_is_clearly_non_zero(scenarios: list[RawScenario]) -> None:
    from gamdtp.baselines import ConstantVelocity

    baseline = ConstantVelocity(num_historical_steps=H, num_future_steps=T - H)
    errors, turned, braked = [], 0, 0
    for raw in scenarios:
        data = TargetBuilder(1)(build_graph(raw))
        trajectories, _ = baseline.forecast(data)  # [N, 1, F, 2]
        focal = int(data["agent"].focal_mask.nonzero())
        errors.append(float(torch.linalg.norm(trajectories[focal, 0, -1] - data["agent"].target[focal, H - 1, -1])))
        heading = np.unwrap(raw.agent_heading[raw.focal_index, H - 1 :])
        speed = np.linalg.norm(raw.agent_velocity[raw.focal_index, H - 1 :], axis=1)
        turned += abs(heading[-1] - heading[0]) > np.radians(45)
        braked += speed.min() < 0.5 * speed[0]
    # a velocity error at the noise level would move the end point by only horizon * noise
    noise_floor = (T - H) * synthetic.DT * synthetic.VELOCITY_NOISE * np.sqrt(2)
    assert np.mean(errors) > 10 * noise_floor
    assert turned > 0 and braked > 0


def test_traffic_scales_the_number_of_agents() -> None:
    light = [len(synthetic.generate_scene(seed, traffic=0.4).tracks) for seed in range(4)]
    normal = [len(synthetic.generate_scene(seed).tracks) for seed in range(4)]
    assert np.mean(light) < 0.75 * np.mean(normal)
    assert min(light) >= 2  # the AV and the focal vehicle at least
