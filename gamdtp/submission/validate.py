"""``gamdtp validate-submission FILE``: check a leaderboard file before uploading it.

Prints one line per problem (``FILE: problem``) and exits 1, or prints one ``OK`` line and exits 0.

* Argoverse 1 (``.h5``): the ``argoverse_forecasting`` dataset, 4 columns, finite values, integer
  sequence ids, each sequence in one block of ``modes x 30`` rows, one probability per trajectory,
  probabilities in [0, 1] summing to 1.
* Argoverse 2 (``.parquet``): the official columns, ``modes`` rows per (scenario, track), no
  repeated rows, 60 finite points per trajectory, the same probabilities for every track of a
  scenario, summing to 1; then the official loader ``ChallengeSubmission.from_parquet``.
* INTERACTION (``.zip`` of ``<location>_sub.csv``, a folder of them, or one csv): the columns,
  complete ``x_i, y_i, psi_rad_i`` triples for modes 1..K (K <= 6), finite values, frames 11-40 once
  each per agent, ``timestamp_ms = 100 * frame_id``, one ``interesting_agent`` per case.

Files from others are checked before their data is read (:mod:`gamdtp.submission.untrusted`): a zip
with unsafe, repeated or encrypted members, an h5 dataset that is not a plain numeric table stored in
the file, a parquet file with other column types, or any file declaring more than ``--max-mib`` of
data (a zip bomb, a huge declared shape) is refused with one line, without reading it.

``--expected`` compares the ids with the test inputs: an Argoverse 1 folder of ``<seq_id>.csv``,
an Argoverse 2 folder of ``<scenario_id>/`` folders, or an INTERACTION folder of
``<location>_obs.csv`` files (every ``track_to_predict`` agent of every case, and the ego).
"""

from __future__ import annotations

import argparse
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from datamodules._optional import MissingExtraError, require
from gamdtp.benchmarks import BENCHMARKS, load
from gamdtp.submission.argoverse1 import DATASET_NAME
from gamdtp.submission.argoverse1 import FUTURE_STEPS as AV1_STEPS
from gamdtp.submission.argoverse2 import FUTURE_STEPS as AV2_STEPS
from gamdtp.submission.interaction import (
    FIRST_FRAME,
    LAST_FRAME,
    MAX_MODES,
    SUFFIX,
    mode_columns,
    read_interaction_submission,
)
from gamdtp.submission.untrusted import (
    DEFAULT_MAX_MIB,
    RefusedFile,
    check_file_sizes,
    check_h5_table,
    check_parquet,
    check_zip,
)


def _few(values: Iterable[object], limit: int = 5) -> str:
    values = list(values)
    shown = ", ".join(str(v) for v in values[:limit])
    return shown + (f", ... ({len(values)} in all)" if len(values) > limit else "")


def _id_problems(found: set, expected: set, what: str) -> list[str]:
    problems = []
    if expected - found:
        problems.append(f"{len(expected - found)} expected {what} missing: {_few(sorted(expected - found))}")
    if found - expected:
        problems.append(f"{len(found - expected)} {what} not in the expected inputs: {_few(sorted(found - expected))}")
    return problems


# ----------------------------------------------------------------------------- Argoverse 1
def check_argoverse1(
    path: Path, num_modes: int, expected: Path | None, max_bytes: int = DEFAULT_MAX_MIB * 2**20
) -> tuple[list[str], str]:
    """Problems of an Argoverse 1 h5 submission, and a summary."""
    h5py = require("h5py", "checking an Argoverse 1 submission")
    try:
        with h5py.File(path, "r") as file:
            if DATASET_NAME not in file:
                return [f"no dataset {DATASET_NAME!r} in the file (found {_few(sorted(file))})"], ""
            table = np.asarray(
                check_h5_table(file, DATASET_NAME, 4, "seq_id, x, y, probability", max_bytes)[()], dtype=np.float64
            )
    except OSError as error:
        return [f"not a readable h5 file ({error})"], ""
    problems = []
    if not np.isfinite(table).all():
        problems.append(f"{int((~np.isfinite(table)).any(1).sum())} rows have non-finite values")
    ids = table[:, 0]
    if (ids != np.round(ids)).any():
        problems.append(f"sequence ids must be integers, found {_few(np.unique(ids[ids != np.round(ids)]))}")
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(table)]
    block_ids = ids[starts].astype(np.int64)
    unique, counts = np.unique(block_ids, return_counts=True)
    if (counts > 1).any():
        problems.append(
            f"{int((counts > 1).sum())} sequences appear in several blocks (duplicate ids): {_few(unique[counts > 1])}"
        )
    for seq, start, end in zip(block_ids, starts, ends):
        rows = end - start
        if rows % AV1_STEPS:
            problems.append(f"sequence {seq}: {rows} rows, not a multiple of {AV1_STEPS} (missing or extra steps)")
            continue
        modes = rows // AV1_STEPS
        if counts[np.searchsorted(unique, seq)] == 1 and modes != num_modes:
            problems.append(f"sequence {seq}: {modes} trajectories, expected {num_modes} modes")
        prob = table[start:end, 3].reshape(modes, AV1_STEPS)
        if (prob != prob[:, :1]).any():
            problems.append(f"sequence {seq}: the probability changes within a trajectory")
        elif ((prob[:, 0] < 0) | (prob[:, 0] > 1)).any():
            problems.append(f"sequence {seq}: probabilities outside [0, 1]: {_few(prob[:, 0])}")
        elif not np.isclose(prob[:, 0].sum(), 1.0):
            problems.append(f"sequence {seq}: probabilities sum to {prob[:, 0].sum():.6g}, not 1")
    if expected is not None:
        inputs = {int(p.stem) for p in expected.glob("*.csv") if p.stem.isdigit()}
        problems += _id_problems(set(unique.tolist()), inputs, "sequences")
    return problems, f"{len(unique)} sequences"


# ----------------------------------------------------------------------------- Argoverse 2
def _av2_probability_problems(table: pd.DataFrame, num_modes: int) -> list[str]:
    """Modes per (scenario, track); the same probabilities for all tracks of a scenario, summing to 1."""
    keys = ["scenario_id", "track_id"]
    sizes = table.groupby(keys, sort=True).size()
    problems = [
        f"scenario {s} track {t}: {n} modes, expected {num_modes}" for (s, t), n in sizes[sizes != num_modes].items()
    ]
    complete = table.set_index(keys).index.isin(sizes.index[sizes == num_modes])
    rows = table.loc[complete, [*keys, "probability"]].sort_values(
        [*keys, "probability"], ascending=[True, True, False]
    )
    rows["mode"] = rows.groupby(keys).cumcount()
    per_track = rows.set_index([*keys, "mode"])["probability"].unstack("mode").astype(np.float64)  # [tracks, K]
    first = per_track.groupby(level="scenario_id").transform("first")
    differs = (~np.isclose(per_track.to_numpy(), first.to_numpy())).any(axis=1)
    mixed = sorted(set(per_track.index[differs].get_level_values("scenario_id")))
    problems += [f"scenario {s}: tracks carry different probabilities (they must share the scenario's)" for s in mixed]
    tracks = per_track.groupby(level="scenario_id").size()
    tied = pd.Series((np.diff(per_track.to_numpy(), axis=1) == 0).any(axis=1), index=per_track.index)
    tied = tied.groupby(level="scenario_id").any() & (tracks > 1)
    problems += [
        f"scenario {s}: several tracks and modes of equal probability: the worlds are ambiguous "
        "(av2's loader pairs them up by sorting on probability)"
        for s in tied.index[tied]
    ]
    sums = first.groupby(level="scenario_id").first().sum(axis=1)
    for scenario, total in sums[~np.isclose(sums.to_numpy(), 1.0)].items():
        if scenario not in mixed:
            problems.append(f"scenario {scenario}: probabilities sum to {total:.6g}, not 1")
    return problems


_AV2_TYPES = {
    "scenario_id": "string",
    "track_id": "string",
    "probability": "float",
    "predicted_trajectory_x": "float list",
    "predicted_trajectory_y": "float list",
}


def check_av2(
    path: Path, num_modes: int, expected: Path | None, max_bytes: int = DEFAULT_MAX_MIB * 2**20
) -> tuple[list[str], str]:
    """Problems of an Argoverse 2 parquet submission (ours, then the official loader's), and a summary."""
    submission = require("av2.datasets.motion_forecasting.eval.submission", "checking an Argoverse 2 submission")
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        check_parquet(path, _AV2_TYPES, max_bytes)
        table = pq.read_table(path).to_pandas(ignore_metadata=True)  # no pandas types named by the file
    except (OSError, pa.ArrowException) as error:  # pyarrow raises several types for a bad file
        return [f"not a readable parquet file ({error})"], ""
    columns = list(submission.SUBMISSION_COL_NAMES)
    if sorted(table.columns) != sorted(columns):
        return [f"columns must be {columns}, got {list(table.columns)}"], ""
    problems = []
    lengths = table["predicted_trajectory_x"].map(len), table["predicted_trajectory_y"].map(len)
    bad_length = (lengths[0] != AV2_STEPS) | (lengths[1] != AV2_STEPS)
    if bad_length.any():
        problems.append(f"{int(bad_length.sum())} trajectories do not have {AV2_STEPS} points (missing steps)")
    good = table[~bad_length]
    points = (
        np.stack(
            [np.stack(good["predicted_trajectory_x"].to_numpy()), np.stack(good["predicted_trajectory_y"].to_numpy())]
        )
        if len(good)
        else np.zeros(0)
    )
    if not np.isfinite(points).all():
        problems.append("some trajectory points are not finite")
    repeated = table.duplicated(["scenario_id", "track_id", "probability"])
    if repeated.any():
        first = table.loc[repeated].iloc[0]
        problems.append(
            f"{int(repeated.sum())} repeated rows (duplicate ids), "
            f"e.g. scenario {first.scenario_id} track {first.track_id}"
        )
    probability = table["probability"].to_numpy(dtype=np.float64)
    if ((probability < 0) | (probability > 1)).any() or not np.isfinite(probability).all():
        problems.append("probabilities outside [0, 1]")
    problems += _av2_probability_problems(table, num_modes)
    try:
        submission.ChallengeSubmission.from_parquet(path)
    except Exception as error:  # the official loader asserts / raises ValueError
        problems.append(f"the official av2 loader rejects the file: {type(error).__name__}: {error}")
    scenarios = set(table["scenario_id"].astype(str))
    if expected is not None:
        problems += _id_problems(scenarios, {p.name for p in expected.iterdir() if p.is_dir()}, "scenarios")
    return problems, f"{len(scenarios)} scenarios, {table.groupby(['scenario_id', 'track_id']).ngroups} tracks"


# ----------------------------------------------------------------------------- INTERACTION
def _count_modes(columns: pd.Index) -> int:
    """The highest ``k`` such that one of ``x1..xk, y1..yk, psi_rad1..psi_radk`` is present."""
    modes = 0
    while any(f"{name}{modes + 1}" in columns for name in ("x", "y", "psi_rad")):
        modes += 1
    return modes


def _frame_problem(present: set[int]) -> str:
    """What is wrong with one agent's frames, or ``""``."""
    frames = set(range(FIRST_FRAME, LAST_FRAME + 1))
    parts = []
    if frames - present:
        parts.append(f"missing frames {_few(sorted(frames - present))}")
    if present - frames:
        parts.append(f"frames outside {FIRST_FRAME}-{LAST_FRAME}: {_few(sorted(present - frames))}")
    return "; ".join(parts)


def _interaction_table_problems(name: str, table: pd.DataFrame, num_modes: int | None) -> list[str]:
    required = ["case_id", "track_id", "frame_id", "timestamp_ms", "track_to_predict", "interesting_agent"]
    missing = [c for c in required if c not in table.columns]
    if missing:
        return [f"{name}: missing columns {missing}"]
    modes = _count_modes(table.columns)
    if modes == 0:
        return [f"{name}: no mode columns x1, y1, psi_rad1"]
    problems = []
    incomplete = [c for c in mode_columns(modes) if c not in table.columns]
    if incomplete:
        problems.append(f"{name}: incomplete modes, missing columns {incomplete}")
    if modes > MAX_MODES:
        problems.append(f"{name}: {modes} modes, at most {MAX_MODES} are allowed")
    if num_modes is not None and modes != num_modes:
        problems.append(f"{name}: {modes} modes, expected {num_modes}")
    values = table[[c for c in mode_columns(modes) if c in table.columns]].to_numpy(dtype=np.float64)
    bad_rows = int((~np.isfinite(values)).any(axis=1).sum())
    if bad_rows:
        problems.append(f"{name}: {bad_rows} rows with non-finite x, y or yaw")
    repeated = table.duplicated(["case_id", "track_id", "frame_id"])
    if repeated.any():
        first = table.loc[repeated].iloc[0]
        problems.append(
            f"{name}: {int(repeated.sum())} repeated rows (duplicate ids), "
            f"e.g. case {first.case_id:g} track {first.track_id} frame {first.frame_id}"
        )
    for (case, track), rows in table.groupby(["case_id", "track_id"], sort=True):
        detail = _frame_problem(set(rows["frame_id"].astype(int)))
        if detail:
            problems.append(f"{name}: case {case:g} track {track}: {detail}")
    wrong_time = table["timestamp_ms"].to_numpy() != 100 * table["frame_id"].to_numpy()
    if wrong_time.any():
        problems.append(f"{name}: {int(wrong_time.sum())} rows with timestamp_ms != 100 * frame_id")
    agents = table.drop_duplicates(["case_id", "track_id"])
    egos = (agents["interesting_agent"] == 1).groupby(agents["case_id"]).sum()
    for case, count in egos[egos != 1].items():
        problems.append(f"{name}: case {case:g} has {count} interesting_agent tracks, expected exactly 1")
    return problems


def _agent_keys(table: pd.DataFrame, ego_only: bool = False) -> set[tuple[float, int]]:
    """``{(case_id, track_id)}`` of a table's agents (only the ``interesting_agent`` ones if ``ego_only``)."""
    if ego_only:
        table = table[table["interesting_agent"] == 1]
    return {(float(c), int(t)) for c, t in zip(table["case_id"], table["track_id"])}


def _expected_interaction(name: str, table: pd.DataFrame, inputs: Path) -> list[str]:
    location = name[: -len(SUFFIX)]
    observed = inputs / f"{location}_obs.csv"
    if not observed.exists():
        return [f"{name}: no input file {observed}"]
    raw = pd.read_csv(observed)
    targets = raw[raw["track_to_predict"] == 1]
    problems = [f"{name}: {p}" for p in _id_problems(_agent_keys(table), _agent_keys(targets), "(case, track) agents")]
    egos_in, egos_out = _agent_keys(targets, ego_only=True), _agent_keys(table, ego_only=True)
    if egos_in != egos_out:
        problems.append(f"{name}: interesting_agent differs from the inputs for {_few(sorted(egos_in ^ egos_out))}")
    return problems


def check_interaction(
    path: Path, num_modes: int | None, expected: Path | None, max_bytes: int = DEFAULT_MAX_MIB * 2**20
) -> tuple[list[str], str]:
    """Problems of an INTERACTION submission (zip, folder or csv), and a summary."""
    problems = []
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            names = [info.filename for info in check_zip(archive, max_bytes)]
        nested = [n for n in names if "/" in n]
        if nested:
            problems.append(f"files inside folders of the zip (they must be at its top level): {_few(nested)}")
    else:
        check_file_sizes(sorted(path.glob(f"*{SUFFIX}")) if path.is_dir() else [path], max_bytes)
    try:
        tables = read_interaction_submission(path)
    except (OSError, ValueError, pd.errors.ParserError) as error:
        return [f"cannot read the csv files ({error})"], ""
    if not tables:
        return ["no <scenario>_sub.csv file found"], ""
    for name, table in tables.items():
        if not Path(name).name.endswith(SUFFIX):
            problems.append(f"{name}: file names must be <scenario>{SUFFIX}")
            continue
        table_problems = _interaction_table_problems(name, table, num_modes)
        problems += table_problems
        if expected is not None and not any("missing columns" in p for p in table_problems):
            problems += _expected_interaction(Path(name).name, table, expected)
    if expected is not None:
        submitted = {Path(name).name[: -len(SUFFIX)] for name in tables}
        absent = sorted(p.name[: -len("_obs.csv")] for p in expected.glob("*_obs.csv"))
        absent = [location for location in absent if location not in submitted]
        if absent:
            problems.append(f"no {SUFFIX} file for the inputs of {_few(absent)}")
    cases = sum(t["case_id"].nunique() for t in tables.values() if "case_id" in t)
    return problems, f"{len(tables)} scenario files, {cases} cases"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp validate-submission",
        description="Check a leaderboard file before uploading it: one line per problem, exit code 1 if any.",
        epilog=__doc__.split("\n", 3)[3],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("file", type=Path, help="the submission file (.h5, .parquet, .zip or .csv)")
    parser.add_argument("--dataset", choices=sorted(BENCHMARKS), help="the format (default: from the file extension)")
    parser.add_argument(
        "--num-modes",
        type=int,
        help="modes every prediction must have (default: 6 for Argoverse; INTERACTION: any 1-6)",
    )
    parser.add_argument("--expected", type=Path, help="folder of the test inputs to compare the ids with (see below)")
    parser.add_argument("--max-problems", type=int, default=50, help="print at most this many problem lines")
    parser.add_argument(
        "--max-mib",
        type=int,
        default=DEFAULT_MAX_MIB,
        help="refuse, before reading, a file declaring more data than this (MiB, decoded; default %(default)s)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the check; exit code 0 when the file is valid, 1 otherwise (2 for a usage error)."""
    args = _parser().parse_args(argv)
    path: Path = args.file
    extensions = {suffix: b.name for b in BENCHMARKS.values() for suffix in b.submission_suffixes}
    dataset = args.dataset or extensions.get(path.suffix.lower())
    if not path.exists():
        print(f"{path}: no such file")
        return 1
    if dataset is None:
        print(f"{path}: cannot tell the format from the extension {path.suffix!r}; pass --dataset")
        return 2
    if args.expected is not None and not args.expected.is_dir():
        print(f"{args.expected}: --expected must be a folder")
        return 2
    num_modes = args.num_modes if args.num_modes is not None else BENCHMARKS[dataset].num_modes
    try:
        problems, summary = load(BENCHMARKS[dataset].check)(path, num_modes, args.expected, args.max_mib * 2**20)
    except (MissingExtraError, RefusedFile) as error:
        print(f"{path}: {error}")
        return 1
    for line in problems[: args.max_problems]:
        print(f"{path}: {line}")
    if len(problems) > args.max_problems:
        print(f"{path}: ... and {len(problems) - args.max_problems} more problems")
    if problems:
        return 1
    print(f"{path}: OK ({dataset}, {summary})")
    return 0
