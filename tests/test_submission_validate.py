"""gamdtp validate-submission: accepts the writers' files, rejects broken ones with one line per problem."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from test_submission_writers import make_predictions

from gamdtp.cli import main as gamdtp_main
from gamdtp.prediction import Predictions
from gamdtp.submission import write_argoverse1_h5, write_argoverse2_parquet, write_interaction_zip
from gamdtp.submission.validate import main


def _run(capsys, *argv: str) -> tuple[int, list[str]]:
    code = main(list(argv))
    return code, capsys.readouterr().out.strip().splitlines()


# ----------------------------------------------------------------------------- Argoverse 1
@pytest.fixture
def av1_file(tmp_path: Path) -> Path:
    pytest.importorskip("h5py")
    return write_argoverse1_h5(make_predictions("argoverse1", ["1", "2", "3"]), tmp_path / "sub.h5")


def _rewrite_h5(path: Path, table: np.ndarray) -> Path:
    import h5py

    with h5py.File(path, "w") as file:
        file.create_dataset("argoverse_forecasting", data=table)
    return path


def _h5_table(path: Path) -> np.ndarray:
    import h5py

    with h5py.File(path) as file:
        return file["argoverse_forecasting"][()]


def test_av1_good_file(av1_file: Path, capsys) -> None:
    code, lines = _run(capsys, str(av1_file))
    assert code == 0 and lines == [f"{av1_file}: OK (argoverse1, 3 sequences)"]
    assert gamdtp_main(["validate-submission", str(av1_file)]) == 0


def test_av1_broken_files(av1_file: Path, tmp_path: Path, capsys) -> None:
    table = _h5_table(av1_file)  # 3 sequences x 6 modes x 30 rows
    cases = {
        "wrong_modes": (np.delete(table, np.s_[:30], axis=0), "sequence 1: 5 trajectories, expected 6 modes"),
        "missing_frames": (np.delete(table, np.s_[200:201], axis=0), "sequence 2: 179 rows, not a multiple of 30"),
        "probabilities": (table * np.array([1, 1, 1, 0.5]), "probabilities sum to 0.5, not 1"),
        "duplicate_ids": (
            np.concatenate([table, table[:180]]),
            "sequences appear in several blocks (duplicate ids): 1",
        ),
    }
    for name, (broken, message) in cases.items():
        path = _rewrite_h5(tmp_path / f"{name}.h5", broken)
        code, lines = _run(capsys, str(path))
        assert code == 1, name
        assert any(message in line for line in lines), (name, lines)
        assert all(line.startswith(f"{path}: ") for line in lines)
    code, lines = _run(capsys, str(av1_file), "--num-modes", "5")
    assert code == 1 and len(lines) == 3  # one line per sequence


def test_av1_expected_ids(av1_file: Path, tmp_path: Path, capsys) -> None:
    inputs = tmp_path / "test_obs"
    inputs.mkdir()
    for seq in (1, 2, 3, 4):
        (inputs / f"{seq}.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")
    code, lines = _run(capsys, str(av1_file), "--expected", str(inputs))
    assert code == 1 and lines == [f"{av1_file}: 1 expected sequences missing: 4"]


# ----------------------------------------------------------------------------- Argoverse 2
@pytest.fixture
def av2_file(tmp_path: Path) -> Path:
    pytest.importorskip("av2")
    predictions = make_predictions("av2", ["s0", "s1"], agents_per_scenario=2, num_steps=60)
    return write_argoverse2_parquet(predictions, tmp_path / "sub.parquet", tracks="all")


def test_av2_good_file(av2_file: Path, capsys) -> None:
    code, lines = _run(capsys, str(av2_file))
    assert code == 0 and lines == [f"{av2_file}: OK (av2, 2 scenarios, 4 tracks)"]


def test_av2_broken_files(av2_file: Path, tmp_path: Path, capsys) -> None:
    table = pd.read_parquet(av2_file)
    short = table.copy()
    short.loc[0, "predicted_trajectory_x"] = short.loc[0, "predicted_trajectory_x"][:59]
    halved = table.copy()
    halved["probability"] = halved["probability"] / 2
    mixed = table.copy()
    one_track = (mixed.scenario_id == "s1") & (mixed.track_id == mixed.track_id[mixed.scenario_id == "s1"].iloc[0])
    mixed.loc[one_track, "probability"] = [0.5, 0.1, 0.1, 0.1, 0.1, 0.1]
    cases = {
        "wrong_modes": (table.drop(index=[0]), "scenario s0 track 3: 5 modes, expected 6"),
        "missing_frames": (short, "1 trajectories do not have 60 points"),
        "probabilities": (halved, "scenario s0: probabilities sum to 0.5, not 1"),
        "duplicate_ids": (pd.concat([table, table.iloc[:6]]), "6 repeated rows (duplicate ids)"),
        "mixed_probabilities": (mixed, "scenario s1: tracks carry different probabilities"),
    }
    for name, (broken, message) in cases.items():
        path = tmp_path / f"{name}.parquet"
        broken.reset_index(drop=True).to_parquet(path)
        code, lines = _run(capsys, str(path))
        assert code == 1, name
        assert any(message in line for line in lines), (name, lines)
    tied = table.copy()
    tied["probability"] = np.tile([0.3, 0.2, 0.2, 0.1, 0.1, 0.1], len(table) // 6)
    tied.to_parquet(tmp_path / "tied.parquet")
    code, lines = _run(capsys, str(tmp_path / "tied.parquet"))
    assert code == 1 and sum("worlds are ambiguous" in line for line in lines) == 2
    halved.to_parquet(tmp_path / "official.parquet")
    _, lines = _run(capsys, str(tmp_path / "official.parquet"))
    assert any("the official av2 loader rejects the file" in line for line in lines)


# ----------------------------------------------------------------------------- INTERACTION
def _interaction(num_modes: int = 6) -> Predictions:
    return make_predictions(
        "interaction", ["DR_X_1", "DR_X_2"], agents_per_scenario=3, case_ids=[1, 2], num_modes=num_modes, with_yaw=True
    )


def _rezip(path: Path, tables: dict[str, pd.DataFrame]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, table in tables.items():
            archive.writestr(name, table.to_csv(index=False))
    return path


def test_interaction_good_file(tmp_path: Path, capsys) -> None:
    path = write_interaction_zip(_interaction(), tmp_path / "sub.zip")
    code, lines = _run(capsys, str(path))
    assert code == 0 and lines == [f"{path}: OK (interaction, 1 scenario files, 2 cases)"]
    assert _run(capsys, str(path), "--num-modes", "6")[0] == 0
    three = write_interaction_zip(_interaction(num_modes=3), tmp_path / "three.zip")
    assert _run(capsys, str(three))[0] == 0  # fewer than 6 modes are allowed
    code, lines = _run(capsys, str(three), "--num-modes", "6")
    assert code == 1 and lines == [f"{three}: DR_X_sub.csv: 3 modes, expected 6"]


def test_interaction_broken_files(tmp_path: Path, capsys) -> None:
    path = write_interaction_zip(_interaction(), tmp_path / "sub.zip")
    table = pd.read_csv(zipfile.ZipFile(path).open("DR_X_sub.csv"))
    two_egos = table.copy()
    two_egos.loc[two_egos.track_id == int(table.track_id.iloc[0]), "interesting_agent"] = 1.0
    nan = table.copy()
    nan.loc[5, "x2"] = np.nan
    cases = {
        "wrong_modes": (table.drop(columns=["psi_rad3"]), "incomplete modes, missing columns ['psi_rad3']"),
        "missing_frames": (table.drop(index=[3, 4]), "case 1 track 3: missing frames 14, 15"),
        "duplicate_ids": (pd.concat([table, table.iloc[:1]]), "1 repeated rows (duplicate ids)"),
        "two_egos": (two_egos, "case 1 has 2 interesting_agent tracks, expected exactly 1"),
        "not_finite": (nan, "1 rows with non-finite x, y or yaw"),
    }
    for name, (broken, message) in cases.items():
        broken_path = _rezip(tmp_path / f"{name}.zip", {"DR_X_sub.csv": broken})
        code, lines = _run(capsys, str(broken_path))
        assert code == 1, name
        assert any(message in line for line in lines), (name, lines)
    nested = _rezip(tmp_path / "nested.zip", {"sub/DR_X_sub.csv": table})
    assert any("inside folders" in line for line in _run(capsys, str(nested))[1])
    badly_named = _rezip(tmp_path / "named.zip", {"DR_X.csv": table})
    assert any("<scenario>_sub.csv" in line for line in _run(capsys, str(badly_named))[1])


def _predictions_for_inputs(observed: pd.DataFrame, location: str) -> Predictions:
    """Constant-position predictions for every track_to_predict agent of every case of an _obs.csv."""
    targets = observed[observed.track_to_predict == 1]
    last = targets.sort_values("frame_id").groupby(["case_id", "track_id"], sort=True).last().reset_index()
    cases = sorted(last.case_id.unique())
    positions = torch.tensor(last[["x", "y"]].to_numpy(), dtype=torch.float64)  # [A, 2]
    a = len(last)
    return Predictions(
        dataset="interaction",
        scenario_ids=[f"{location}_{int(c)}" for c in cases],
        case_ids=[int(c) for c in cases],
        track_ids=[str(t) for t in last.track_id],
        batch=torch.tensor([cases.index(c) for c in last.case_id]),
        trajectories=positions[:, None, None].expand(a, 6, 30, 2).clone(),
        probabilities=torch.full((a, 6), 1 / 6, dtype=torch.float64),
        focal_mask=torch.zeros(a, dtype=torch.bool),
        ego_mask=torch.tensor(last.interesting_agent.to_numpy() == 1),
        yaw=torch.tensor(last.psi_rad.to_numpy(), dtype=torch.float64)[:, None, None].expand(a, 6, 30).clone(),
    )


def test_interaction_against_real_test_inputs(tmp_path: Path, sample_data: Path, capsys) -> None:
    inputs = sample_data / "interaction" / "test_multi-agent"
    files = sorted(inputs.glob("*_obs.csv"))
    assert files
    local = tmp_path / "inputs"
    local.mkdir()
    parts = []
    for file in files:
        shutil.copy(file, local / file.name)
        parts.append(_predictions_for_inputs(pd.read_csv(file), file.name[: -len("_obs.csv")]))
    from gamdtp.submission import concatenate

    predictions = concatenate(parts)
    path = write_interaction_zip(predictions, tmp_path / "sub.zip")
    code, lines = _run(capsys, str(path), "--expected", str(local))
    assert code == 0, lines
    keep = torch.ones(len(predictions.track_ids), dtype=torch.bool)
    keep[int((~predictions.ego_mask).nonzero()[0])] = False  # one target agent, not the ego
    dropped = Predictions(
        dataset="interaction",
        scenario_ids=predictions.scenario_ids,
        case_ids=predictions.case_ids,
        track_ids=[t for t, k in zip(predictions.track_ids, keep.tolist()) if k],
        batch=predictions.batch[keep],
        trajectories=predictions.trajectories[keep],
        probabilities=predictions.probabilities[keep],
        focal_mask=predictions.focal_mask[keep],
        ego_mask=predictions.ego_mask[keep],
        yaw=predictions.yaw[keep],
    )
    path = write_interaction_zip(dropped, tmp_path / "missing.zip")
    code, lines = _run(capsys, str(path), "--expected", str(local))
    assert code == 1 and any("expected (case, track) agents missing" in line for line in lines), lines
    (local / "DR_Elsewhere_obs.csv").write_text((local / files[0].name).read_text())
    code, lines = _run(capsys, str(tmp_path / "sub.zip"), "--expected", str(local))
    assert code == 1 and lines == [f"{tmp_path / 'sub.zip'}: no {'_sub.csv'} file for the inputs of DR_Elsewhere"]


def test_usage_errors(tmp_path: Path, capsys) -> None:
    assert _run(capsys, str(tmp_path / "absent.h5"))[0] == 1
    odd = tmp_path / "sub.txt"
    odd.write_text("x")
    code, lines = _run(capsys, str(odd))
    assert code == 2 and "pass --dataset" in lines[0]
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an h5 file")
    pytest.importorskip("h5py")
    code, lines = _run(capsys, str(garbage))
    assert code == 1 and "not a readable h5 file" in lines[0]


# ----------------------------------------------------------------------------- hostile files
GIB = 2**30


def _zip_bomb(path: Path, member: str, size: int) -> Path:
    """A real zip bomb: one deflated member of ``size`` zero bytes (a multiple of 1 MiB, < 4 GiB), a few MiB
    on disk. Each MiB of zeros is compressed after a full flush, so its compressed bytes repeat."""
    block, count = bytes(2**20), size // 2**20
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = compressor.compress(block) + compressor.flush(zlib.Z_FULL_FLUSH)
    repeated = compressor.compress(block) + compressor.flush(zlib.Z_FULL_FLUSH)
    assert compressor.compress(block) + compressor.flush(zlib.Z_FULL_FLUSH) == repeated
    data = first + repeated * (count - 1) + compressor.flush()
    crc = 0
    for _ in range(count):
        crc = zlib.crc32(block, crc)
    name = member.encode()
    local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 8, 0, 0x21, crc, len(data), size, len(name), 0)
    central = struct.pack(
        "<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 8, 0, 0x21, crc, len(data), size, len(name), 0, 0, 0, 0, 0, 0
    )
    offset = len(local) + len(name) + len(data)
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 1, 1, len(central) + len(name), offset, 0)
    path.write_bytes(local + name + data + central + name + end)
    return path


def _huge_parquet(path: Path, rows: int) -> Path:
    """A parquet file of the submission's columns and types declaring ``rows`` rows (constant, empty
    trajectories: a few KiB a million rows)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    chunk = 10**6
    table = pa.table(
        {
            "scenario_id": pa.array(["s0"] * chunk),
            "track_id": pa.array(["1"] * chunk),
            "probability": pa.array(np.zeros(chunk)),
            "predicted_trajectory_x": pa.array([[]] * chunk, type=pa.list_(pa.float64())),
            "predicted_trajectory_y": pa.array([[]] * chunk, type=pa.list_(pa.float64())),
        }
    )
    with pq.ParquetWriter(path, table.schema) as writer:
        for _ in range(rows // chunk):
            writer.write_table(table)
    return path


def _hostile_h5(folder: Path) -> dict[str, tuple[Path, str]]:
    """h5 files that must be refused before reading, and the message of each."""
    import h5py

    secret = folder / "secret.bin"
    secret.write_bytes(np.arange(32, dtype=np.float64).tobytes())
    other = folder / "other.h5"
    with h5py.File(other, "w") as file:
        file.create_dataset("table", data=np.zeros((30, 4)))
    makers = {
        "huge_shape": (
            lambda f: f.create_dataset(DATASET, shape=(2**34, 4), dtype="f8", chunks=(1024, 4)),
            "dataset 'argoverse_forecasting' declares 524,288 MiB of data, more than the limit of 2,048 MiB",
        ),
        "strings": (
            lambda f: f.create_dataset(DATASET, data=np.full((30, 4), b"1.0")),
            "dataset 'argoverse_forecasting' has type |S3, expected plain numbers",
        ),
        "compound": (
            lambda f: f.create_dataset(DATASET, data=np.zeros(30, dtype=[("a", "f8"), ("b", "f8")])),
            "expected plain numbers",
        ),
        "external_storage": (
            lambda f: f.create_dataset(DATASET, shape=(8, 4), dtype="f8", external=[(str(secret), 0, 256)]),
            "takes its data from other files (virtual or external storage)",
        ),
        "external_link": (
            lambda f: f.__setitem__(DATASET, h5py.ExternalLink(str(other), "table")),
            "'argoverse_forecasting' is a ExternalLink, not a dataset stored in this file",
        ),
        "group": (lambda f: f.create_group(DATASET), "is a Group, not a dataset"),
    }
    files = {}
    for name, (make, message) in makers.items():
        path = folder / f"{name}.h5"
        with h5py.File(path, "w") as file:
            make(file)
        files[name] = (path, message)
    return files


DATASET = "argoverse_forecasting"


def test_hostile_zip_names_are_refused(tmp_path: Path, capsys) -> None:
    good = write_interaction_zip(_interaction(), tmp_path / "sub.zip")
    content = zipfile.ZipFile(good).read("DR_X_sub.csv")
    cases = {
        "/tmp/DR_X_sub.csv": "zip member '/tmp/DR_X_sub.csv' is an absolute path",
        "../DR_X_sub.csv": "zip member '../DR_X_sub.csv' climbs out of the archive with '..'",
        "a/../../DR_X_sub.csv": "climbs out of the archive with '..'",
        "C:/DR_X_sub.csv": "is an absolute path",
        "..\\DR_X_sub.csv": "contains a backslash",
    }
    for number, (member, message) in enumerate(cases.items()):
        path = tmp_path / f"hostile{number}.zip"
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr(member, content)
        code, lines = _run(capsys, str(path))
        assert code == 1 and len(lines) == 1 and lines[0].startswith(f"{path}: ") and message in lines[0], lines
    twice = tmp_path / "twice.zip"
    with pytest.warns(UserWarning, match="Duplicate name"), zipfile.ZipFile(twice, "w") as archive:
        archive.writestr("DR_X_sub.csv", content)
        archive.writestr("DR_X_sub.csv", content)
    assert _run(capsys, str(twice))[1] == [f"{twice}: zip member 'DR_X_sub.csv' appears more than once"]


def test_hostile_parquet_types_are_refused(av2_file: Path, tmp_path: Path, capsys) -> None:
    table = pd.read_parquet(av2_file)
    cases = {
        "string_probability": (table.assign(probability=table.probability.astype(str)), "column 'probability' has"),
        "string_points": (
            table.assign(predicted_trajectory_x=[[str(v) for v in row] for row in table.predicted_trajectory_x]),
            "column 'predicted_trajectory_x' has type list<element: string>, expected float list",
        ),
        "extra_column": (table.assign(extra=1), "columns must be"),
    }
    for name, (broken, message) in cases.items():
        path = tmp_path / f"{name}.parquet"
        broken.to_parquet(path)
        code, lines = _run(capsys, str(path))
        assert code == 1 and len(lines) == 1 and message in lines[0], (name, lines)


def test_hostile_h5_files_are_refused(tmp_path: Path, capsys) -> None:
    pytest.importorskip("h5py")
    for name, (path, message) in _hostile_h5(tmp_path).items():
        code, lines = _run(capsys, str(path))
        assert code == 1 and len(lines) == 1 and message in lines[0], (name, lines)
        assert "0.0, 1.0" not in lines[0]  # nothing of the other file is shown


_MEASURE = """
import json, resource, sys, time
resource.setrlimit(resource.RLIMIT_AS, (4 * 2**30, 4 * 2**30))  # without the checks, fail instead of swapping
from gamdtp.submission.validate import main
report = []
for path in sys.argv[1:]:
    start = time.perf_counter()
    code = main([path])
    report.append([path, code, time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss])
print(json.dumps(report))
"""


@pytest.mark.slow
def test_hostile_files_are_refused_quickly_in_bounded_memory(av1_file: Path, av2_file: Path, tmp_path: Path) -> None:
    """One process checks good files of each format (every import done), then a 3 GiB zip bomb, an h5 dataset
    declaring 512 GiB and a parquet file declaring 20 million rows: each is refused in under 2 s, and the
    process's peak resident memory grows by less than 64 MiB over the good files'."""
    good_zip = write_interaction_zip(_interaction(), tmp_path / "sub.zip")
    bomb = _zip_bomb(tmp_path / "bomb.zip", "DR_X_sub.csv", 3 * GIB)
    assert bomb.stat().st_size < 8 * 2**20 and zipfile.ZipFile(bomb).infolist()[0].file_size == 3 * GIB
    huge_h5 = _hostile_h5(tmp_path)["huge_shape"][0]
    huge_parquet = _huge_parquet(tmp_path / "huge.parquet", 20 * 10**6)
    hostile = [bomb, huge_h5, huge_parquet]
    result = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(av1_file), str(av2_file), str(good_zip), *map(str, hostile)],
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    output, report = result.stdout.strip().splitlines()[:-1], json.loads(result.stdout.strip().splitlines()[-1])
    assert [code for _, code, _, _ in report] == [0, 0, 0, 1, 1, 1], output
    for path in hostile:
        refused = [line for line in output if line.startswith(f"{path}: ")]
        assert len(refused) == 1 and "more than the limit of 2,048 MiB" in refused[0], output
    baseline_kib = report[2][3]
    for path, _, seconds, peak_kib in report[3:]:
        growth_mib = (peak_kib - baseline_kib) / 1024
        print(f"{Path(path).name}: refused in {1e3 * seconds:.1f} ms, peak RSS +{growth_mib:.1f} MiB")
        assert seconds < 2.0, (path, seconds)
        assert peak_kib - baseline_kib < 64 * 1024, (path, peak_kib, baseline_kib)
