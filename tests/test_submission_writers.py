"""Submission writers: each format written from known Predictions reads back to the same numbers."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from gamdtp.prediction import Predictions
from gamdtp.submission import (
    challenge_predictions,
    concatenate,
    drop_duplicate_scenarios,
    interaction_location,
    load_part,
    merge_parts,
    read_argoverse1_h5,
    read_argoverse2_parquet,
    read_interaction_submission,
    save_part,
    write_argoverse1_h5,
    write_argoverse2_parquet,
    write_interaction_zip,
)
from gamdtp.yaw import trajectory_yaw


def make_predictions(
    dataset: str,
    scenario_ids: list[str],
    agents_per_scenario: int = 2,
    num_modes: int = 6,
    num_steps: int = 30,
    case_ids: list[int] | None = None,
    with_yaw: bool = False,
    seed: int = 0,
    float32_probabilities: bool = False,
) -> Predictions:
    """Random but distinct predictions; agent 0 of each scenario is focal, agent 1 the ego."""
    generator = torch.Generator().manual_seed(seed)
    b, n = len(scenario_ids), agents_per_scenario
    a = b * n
    start = 1000.0 * torch.rand(a, 1, 1, 2, generator=generator, dtype=torch.float64)
    steps = torch.randn(a, num_modes, num_steps, 2, generator=generator, dtype=torch.float64)
    logits = torch.randn(a, num_modes, generator=generator)
    probabilities = torch.softmax(logits, -1) if float32_probabilities else torch.softmax(logits.double(), -1)
    rank = torch.arange(a) % n
    return Predictions(
        dataset=dataset,
        scenario_ids=scenario_ids,
        case_ids=case_ids if case_ids is not None else [-1] * b,
        track_ids=[str(10 * i + 3) for i in range(a)],
        batch=torch.arange(b).repeat_interleave(n),
        trajectories=start + torch.cumsum(steps, dim=2),
        probabilities=probabilities.double() if not float32_probabilities else probabilities.to(torch.float64),
        focal_mask=rank == 0,
        ego_mask=rank == 1,
        yaw=torch.rand(a, num_modes, num_steps, generator=generator, dtype=torch.float64) if with_yaw else None,
    )


# ----------------------------------------------------------------------------- Argoverse 1
def test_argoverse1_h5_round_trip_and_layout(tmp_path: Path) -> None:
    h5py = pytest.importorskip("h5py")
    predictions = make_predictions("argoverse1", ["101", "7", "2500"], agents_per_scenario=3)
    path = write_argoverse1_h5(predictions, tmp_path / "sub.h5")
    with h5py.File(path) as file:
        assert list(file) == ["argoverse_forecasting"]
        dataset = file["argoverse_forecasting"]
        assert dataset.dtype == np.float64 and dataset.shape == (3 * 6 * 30, 4)
        assert dataset.compression == "gzip" and dataset.compression_opts == 9
    back = read_argoverse1_h5(path)
    assert list(back) == [101, 7, 2500]
    fast = read_argoverse1_h5(write_argoverse1_h5(predictions, tmp_path / "fast.h5", compression_level=1))
    assert all(np.array_equal(fast[s][0], back[s][0]) and np.array_equal(fast[s][1], back[s][1]) for s in back)
    for i, seq in enumerate([101, 7, 2500]):
        row = 3 * i  # the focal agent
        order = torch.argsort(predictions.probabilities[row], descending=True, stable=True)
        trajectories, probabilities = back[seq]
        expected = predictions.trajectories[row, order].numpy().astype(np.float32)
        np.testing.assert_array_equal(trajectories, expected)
        np.testing.assert_array_equal(probabilities, predictions.probabilities[row, order].numpy())
        assert (np.diff(probabilities) <= 0).all()


def test_argoverse1_rejects_bad_predictions(tmp_path: Path) -> None:
    pytest.importorskip("h5py")
    with pytest.raises(ValueError, match="not an integer"):
        write_argoverse1_h5(make_predictions("argoverse1", ["abc"]), tmp_path / "a.h5")
    two_focal = make_predictions("argoverse1", ["1"])
    two_focal.focal_mask[:] = True
    with pytest.raises(ValueError, match="2 focal agents"):
        write_argoverse1_h5(two_focal, tmp_path / "b.h5")
    with pytest.raises(ValueError, match="30 future steps"):
        write_argoverse1_h5(make_predictions("argoverse1", ["1"], num_steps=60), tmp_path / "c.h5")
    assert not any(tmp_path.iterdir())  # nothing half-written


# ----------------------------------------------------------------------------- Argoverse 2
@pytest.mark.parametrize("tracks", ["focal", "all"])
def test_argoverse2_parquet_round_trip_through_challenge_submission(tmp_path: Path, tracks: str) -> None:
    pytest.importorskip("av2")
    ids = ["0a1b2c3d-0000-4000-8000-000000000001", "ffff0000-1111-4222-8333-444455556666"]
    predictions = make_predictions("av2", ids, agents_per_scenario=3, num_steps=60, float32_probabilities=True)
    path = write_argoverse2_parquet(predictions, tmp_path / "sub.parquet", tracks=tracks)
    submission = read_argoverse2_parquet(path)
    assert sorted(submission.predictions) == sorted(ids)
    for i, scenario in enumerate(ids):
        rows = [3 * i] if tracks == "focal" else [3 * i, 3 * i + 1, 3 * i + 2]
        expected_prob = predictions.probabilities[rows].mean(0).double()
        order = torch.argsort(expected_prob, descending=True)
        probabilities, trajectories = submission.predictions[scenario]
        assert probabilities.dtype == np.float64 and np.isclose(probabilities.sum(), 1.0)
        np.testing.assert_allclose(
            probabilities, (expected_prob[order] / expected_prob.sum()).numpy(), rtol=0, atol=1e-8
        )  # tie break
        assert sorted(trajectories) == sorted(predictions.track_ids[r] for r in rows)
        for r in rows:
            np.testing.assert_array_equal(
                trajectories[predictions.track_ids[r]], predictions.trajectories[r, order].numpy()
            )


def test_argoverse2_tied_probabilities_keep_their_worlds(tmp_path: Path, monkeypatch) -> None:
    pytest.importorskip("av2")
    import gamdtp.submission.argoverse2 as argoverse2

    predictions = make_predictions("av2", [f"s{i}" for i in range(20)], agents_per_scenario=3, num_steps=60)
    predictions.probabilities[:] = torch.tensor([0.3, 0.2, 0.2, 0.1, 0.1, 0.1], dtype=torch.float64)
    path = write_argoverse2_parquet(predictions, tmp_path / "tied.parquet", tracks="all")  # verified inside
    probabilities, trajectories = read_argoverse2_parquet(path).predictions["s3"]
    np.testing.assert_allclose(probabilities, [0.3, 0.2, 0.2, 0.1, 0.1, 0.1], atol=1e-8)
    for row in range(9, 12):
        np.testing.assert_array_equal(trajectories[predictions.track_ids[row]], predictions.trajectories[row].numpy())
    monkeypatch.setattr(argoverse2, "TIE_BREAK", 0.0)  # without the tie break av2 mixes the worlds up
    with pytest.raises(ValueError, match="worlds mixed up"):
        write_argoverse2_parquet(predictions, tmp_path / "mixed.parquet", tracks="all")
    assert not (tmp_path / "mixed.parquet").exists() and len(list(tmp_path.iterdir())) == 1


def test_argoverse2_renormalises_float32_probabilities() -> None:
    predictions = make_predictions("av2", ["s"], num_steps=60)
    predictions.probabilities[0] = torch.tensor([0.3, 0.3, 0.2, 0.1, 0.05, 0.0499], dtype=torch.float64)
    probabilities, _ = challenge_predictions(predictions)["s"]
    assert probabilities.dtype == np.float64 and probabilities.sum() == pytest.approx(1.0, abs=1e-15)


# ----------------------------------------------------------------------------- INTERACTION
# Location names here are invented ones shaped like the dataset's (``DR_<country>_<kind>_<site>``, some sites
# ending in a digit): the writers only split them; the real example is discovered from the layout below.
def _interaction_predictions(with_yaw: bool = True) -> Predictions:
    return make_predictions(
        "interaction",
        ["DR_XYZ_Roundabout_AB_1", "DR_XYZ_Roundabout_AB_2", "DR_XYZ_Merging_CD0_1"],
        agents_per_scenario=3,
        case_ids=[1, 2, 1],
        with_yaw=with_yaw,
    )


def test_interaction_zip_round_trip(tmp_path: Path) -> None:
    predictions = _interaction_predictions()
    path = write_interaction_zip(predictions, tmp_path / "sub.zip")
    with zipfile.ZipFile(path) as archive:
        assert sorted(archive.namelist()) == ["DR_XYZ_Merging_CD0_sub.csv", "DR_XYZ_Roundabout_AB_sub.csv"]
    tables = read_interaction_submission(path)
    for scenario, (scenario_id, case_id) in enumerate(zip(predictions.scenario_ids, predictions.case_ids)):
        table = tables[f"{interaction_location(scenario_id, case_id)}_sub.csv"]
        rows = [3 * scenario + j for j in range(3)]
        order = torch.argsort(predictions.probabilities[rows].mean(0), descending=True, stable=True)
        for r in rows:
            mine = table[(table.case_id == case_id) & (table.track_id == int(predictions.track_ids[r]))]
            assert mine.frame_id.tolist() == list(range(11, 41))
            assert (mine.timestamp_ms == mine.frame_id * 100).all()
            assert (mine.interesting_agent == float(predictions.ego_mask[r])).all() and (
                mine.track_to_predict == 1
            ).all()
            for mode in range(6):
                k = int(order[mode])
                np.testing.assert_array_equal(mine[f"x{mode + 1}"], predictions.trajectories[r, k, :, 0].numpy())
                np.testing.assert_array_equal(mine[f"y{mode + 1}"], predictions.trajectories[r, k, :, 1].numpy())
                np.testing.assert_array_equal(mine[f"psi_rad{mode + 1}"], predictions.yaw[r, k].numpy())
    assert sum(len(t) for t in tables.values()) == 9 * 30


def _example_submission(samples: Path) -> Path:
    """The first ``*_sub.csv`` of the layout's ``interaction/submission_example/`` (skips without one)."""
    examples = sorted((samples / "interaction" / "submission_example").glob("*_sub.csv"))
    if not examples:
        pytest.skip(f"no *_sub.csv under {samples / 'interaction' / 'submission_example'}")
    return examples[0]


def test_interaction_columns_match_the_official_example(tmp_path: Path, sample_layout: Path) -> None:
    example_path = _example_submission(sample_layout)
    location = example_path.name.removesuffix("_sub.csv")
    example = pd.read_csv(example_path)
    predictions = make_predictions(
        "interaction", [f"{location}_1", f"{location}_2"], agents_per_scenario=3, case_ids=[1, 2], with_yaw=True
    )
    path = write_interaction_zip(predictions, tmp_path / "sub.zip")
    ours = read_interaction_submission(path)[example_path.name]
    assert list(ours.columns) == list(example.columns)
    assert dict(ours.dtypes) == dict(example.dtypes)
    with zipfile.ZipFile(path) as archive:
        first_line = archive.read(example_path.name).decode().splitlines()[1]
    example_line = example_path.read_text().splitlines()[1]
    assert first_line.split(",")[0] == "1.0" and example_line.split(",")[0].endswith(".0")  # case_id as a float
    assert first_line.split(",")[4:7] == ["car", "1.0", "0.0"]  # agent_type, track_to_predict, interesting_agent
    # the example's structure: every (case, track) has frames 11..40, one interesting agent per case
    for frame in (example, ours):
        assert (
            frame.groupby(["case_id", "track_id"]).frame_id.apply(sorted).map(lambda f: f == list(range(11, 41)))
        ).all()
        assert (frame.drop_duplicates(["case_id", "track_id"]).groupby("case_id").interesting_agent.sum() == 1).all()


def test_interaction_yaw_is_the_predictions_own(tmp_path: Path) -> None:
    predictions = _interaction_predictions(with_yaw=True)
    order = torch.argsort(predictions.probabilities[6:9].mean(0), descending=True, stable=True)
    row = int(predictions.batch[6])
    file_name = f"{interaction_location(predictions.scenario_ids[row], predictions.case_ids[row])}_sub.csv"
    table = read_interaction_submission(write_interaction_zip(predictions, tmp_path / "y.zip"))
    mine = table[file_name]
    mine = mine[mine.track_id == int(predictions.track_ids[6])]
    np.testing.assert_allclose(mine["psi_rad1"], predictions.yaw[6, int(order[0])].numpy(), rtol=0, atol=1e-12)
    predictions = _interaction_predictions(with_yaw=False)  # built by hand: the default rule of the trajectories
    tables = read_interaction_submission(write_interaction_zip(predictions, tmp_path / "s.zip"))
    expected = trajectory_yaw(predictions.trajectories)  # [A, K, F]
    table = tables[file_name]
    mine = table[table.track_id == int(predictions.track_ids[6])]
    np.testing.assert_allclose(mine["psi_rad1"], expected[6, int(order[0])].numpy(), rtol=0, atol=1e-12)
    predictions.ego_mask[:] = False
    with pytest.raises(ValueError, match="0 interesting agents"):
        write_interaction_zip(predictions, tmp_path / "e.zip")


def test_interaction_keeps_the_six_most_confident_joint_modes() -> None:
    from gamdtp.submission import interaction_tables

    predictions = make_predictions("interaction", ["L_1"], agents_per_scenario=2, num_modes=8, case_ids=[1])
    table = interaction_tables(predictions)["L"]
    assert [c for c in table.columns if c.startswith("x")] == [f"x{k}" for k in range(1, 7)]
    best = int(predictions.probabilities.mean(0).argmax())
    np.testing.assert_array_equal(table.x1[:30], predictions.trajectories[0, best, :, 0].numpy())


def test_interaction_location_names() -> None:
    assert interaction_location("DR_XYZ_Roundabout_AB_12", 12) == "DR_XYZ_Roundabout_AB"
    assert interaction_location("DR_XYZ_Merging_CD0/3", 3) == "DR_XYZ_Merging_CD0"
    assert interaction_location("DR_XYZ_Merging_CD0", 0) == "DR_XYZ_Merging_CD0"  # "CD0" is not a "_0" suffix
    assert interaction_location("DR_XYZ_Intersection_EF0", 1) == "DR_XYZ_Intersection_EF0"


# ----------------------------------------------------------------------------- parts and merging
def test_part_round_trip_without_pickle(tmp_path: Path) -> None:
    predictions = _interaction_predictions()
    save_part(tmp_path / "rank000-000000.npz", predictions)
    back = load_part(tmp_path / "rank000-000000.npz")
    for name in ("dataset", "scenario_ids", "case_ids", "track_ids"):
        assert getattr(back, name) == getattr(predictions, name)
    for name in ("batch", "trajectories", "probabilities", "focal_mask", "ego_mask", "yaw"):
        assert torch.equal(getattr(back, name), getattr(predictions, name)), name
    (tmp_path / "junk.npz").write_bytes(b"not numpy")
    with pytest.raises(ValueError, match="junk.npz"):
        load_part(tmp_path / "junk.npz")


def test_drop_duplicate_scenarios_keeps_first_copies() -> None:
    a = make_predictions("av2", ["s0", "s1"], num_steps=60, seed=1)
    b = make_predictions("av2", ["s1", "s2"], num_steps=60, seed=2)
    merged, dropped = drop_duplicate_scenarios(concatenate([a, b]))
    assert dropped == 1 and merged.scenario_ids == ["s0", "s1", "s2"]
    assert merged.batch.tolist() == [0, 0, 1, 1, 2, 2]
    assert torch.equal(merged.trajectories[:4], a.trajectories) and torch.equal(
        merged.trajectories[4:], b.trajectories[2:]
    )
    assert merged.track_ids == a.track_ids + b.track_ids[2:]


@pytest.mark.parametrize(
    ("dataset", "name", "steps", "reader"),
    [("argoverse1", "sub.h5", 30, "h5"), ("av2", "sub.parquet", 60, "av2"), ("interaction", "sub.zip", 30, "zip")],
)
def test_merge_parts_equals_one_writer_over_all_data(
    tmp_path: Path, dataset: str, name: str, steps: int, reader: str
) -> None:
    if reader == "h5":
        pytest.importorskip("h5py")
    if reader == "av2":
        pytest.importorskip("av2")
    ids = ["11", "12", "13", "14"]
    full = make_predictions(
        dataset,
        [f"L_{i}" if dataset == "interaction" else i for i in ids],
        num_steps=steps,
        case_ids=[int(i) for i in ids] if dataset == "interaction" else None,
        with_yaw=True,
    )
    rank0 = full.scenario(0), full.scenario(1), full.scenario(2)
    rank1 = full.scenario(3), full.scenario(0)  # a padded repeat of scenario 0
    for rank, parts in enumerate((rank0, rank1)):
        for i, part in enumerate(parts):
            save_part(tmp_path / "parts" / f"rank{rank:03d}-{i:06d}.npz", part)
    result = merge_parts(sorted((tmp_path / "parts").glob("*.npz")), tmp_path / name, dataset)
    assert result.num_scenarios == 4 and result.num_duplicates == 1
    direct = {"argoverse1": write_argoverse1_h5, "av2": write_argoverse2_parquet, "interaction": write_interaction_zip}[
        dataset
    ]
    direct(full, tmp_path / f"direct-{name}")
    if reader == "h5":
        merged, expected = read_argoverse1_h5(result.path), read_argoverse1_h5(tmp_path / f"direct-{name}")
        assert sorted(merged) == sorted(expected)
        for key in expected:
            np.testing.assert_array_equal(merged[key][0], expected[key][0])
    elif reader == "av2":
        merged = read_argoverse2_parquet(result.path).predictions
        expected = read_argoverse2_parquet(tmp_path / f"direct-{name}").predictions
        assert sorted(merged) == sorted(expected)
        for key in expected:
            np.testing.assert_array_equal(merged[key][0], expected[key][0])
    else:
        merged = read_interaction_submission(result.path)["L_sub.csv"]
        expected = read_interaction_submission(tmp_path / f"direct-{name}")["L_sub.csv"]
        pd.testing.assert_frame_equal(merged, expected)
    with pytest.raises(ValueError, match="cannot go into"):
        merge_parts(
            sorted((tmp_path / "parts").glob("*.npz")),
            tmp_path / "x",
            "argoverse1" if dataset != "argoverse1" else "av2",
        )
