"""INTERACTION (INTERPRET multi-agent track) leaderboard file: per-scenario csv files in one zip.

Format (``INTERPRET_challenge_multi-agent`` README and its example ``DR_CHN_Merging_ZS0_sub.csv``):
one file ``<scenario>_sub.csv`` per location ("scenario") X, all packed into one zip, with columns

``case_id, track_id, frame_id, timestamp_ms, agent_type, track_to_predict, interesting_agent,
x1, y1, psi_rad1, ..., x6, y6, psi_rad6``

and one row per agent and future frame 11..40 (``timestamp_ms = 100 * frame_id``). Every
``track_to_predict`` agent, the ego (``interesting_agent = 1``) included, has all 30 frames; up to
6 modes, mode 1 the most confident. There are no probabilities in the file. As in the example,
``case_id``, ``track_to_predict`` and ``interesting_agent`` are written as floats and ``agent_type``
is ``car`` (only cars are targets).

Writers take the predicted agents of a :class:`~gamdtp.prediction.Predictions` as the
``track_to_predict`` agents and its ``ego_mask`` as ``interesting_agent``. Modes are joint: they are
ordered by the scenario's mode confidence, the mean of its agents' probabilities (stable sort),
and the 6 most confident are kept. The location of a scenario is its ``scenario_id`` without a
trailing ``_<case_id>`` (also ``-``, ``/``, ``:``, ``#``), see :func:`interaction_location`.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from datamodules.atomic import atomic_path
from gamdtp.prediction import Predictions
from gamdtp.submission.parts import SUBMISSION, scenario_rows
from gamdtp.yaw import trajectory_yaw

FIRST_FRAME = 11
LAST_FRAME = 40
FUTURE_STEPS = LAST_FRAME - FIRST_FRAME + 1
MAX_MODES = 6
SUFFIX = "_sub.csv"
KEY_COLUMNS = ["case_id", "track_id", "frame_id", "timestamp_ms", "agent_type", "track_to_predict", "interesting_agent"]


def mode_columns(num_modes: int) -> list[str]:
    """``x1, y1, psi_rad1, ..., xK, yK, psi_radK``."""
    return [f"{name}{k}" for k in range(1, num_modes + 1) for name in ("x", "y", "psi_rad")]


def interaction_location(scenario_id: str, case_id: int) -> str:
    """The location name of a scenario: ``scenario_id`` without a trailing ``<sep><case_id>``."""
    for separator in ("_", "-", "/", ":", "#"):
        suffix = f"{separator}{case_id}"
        if case_id >= 0 and scenario_id.endswith(suffix) and len(scenario_id) > len(suffix):
            return scenario_id[: -len(suffix)]
    return scenario_id


def _track_number(track_id: str, scenario_id: str) -> int:
    try:
        return int(float(track_id))
    except ValueError as error:
        raise ValueError(f"scenario {scenario_id!r}: INTERACTION track id {track_id!r} is not a number") from error


def interaction_tables(predictions: Predictions) -> dict[str, pd.DataFrame]:
    """The submission table of every location: ``{location: DataFrame}`` (rows by case, track, frame).

    ``psi_rad`` is :attr:`Predictions.yaw`, computed when the predictions were made with the module's
    ``submission_yaw`` rule (:mod:`gamdtp.yaw`); predictions that carry none (built by hand) get
    :func:`~gamdtp.yaw.trajectory_yaw`'s default rule of their trajectories."""
    a, k, f, _ = predictions.trajectories.shape
    if f != FUTURE_STEPS:
        raise ValueError(f"INTERACTION submissions need {FUTURE_STEPS} future steps (frames 11-40), got {f}")
    yaw = predictions.yaw if predictions.yaw is not None else trajectory_yaw(predictions.trajectories.double())
    yaw = yaw.detach().cpu().double().numpy()  # [A, K, F]
    trajectories = predictions.trajectories.detach().cpu().double().numpy()  # [A, K, F, 2]
    probabilities = predictions.probabilities.detach().cpu().double().numpy()  # [A, K]
    ego = predictions.ego_mask.cpu().numpy()
    kept = min(k, MAX_MODES)
    frames = np.arange(FIRST_FRAME, LAST_FRAME + 1)  # [F]
    pieces: dict[str, list[pd.DataFrame]] = {}
    for scenario_id, case_id, rows in zip(predictions.scenario_ids, predictions.case_ids, scenario_rows(predictions)):
        if len(rows) == 0:
            continue
        if int(ego[rows].sum()) != 1:
            raise ValueError(
                f"scenario {scenario_id!r} case {case_id}: {int(ego[rows].sum())} interesting agents among the "
                "predicted agents; the submission needs every track_to_predict agent, the ego included, once"
            )
        order = np.argsort(-probabilities[rows].mean(0), kind="stable")[:kept]  # [K'] joint mode order
        values = np.concatenate([trajectories[rows][:, order], yaw[rows][:, order, :, None]], axis=-1)  # [n, K', F, 3]
        values = values.transpose(0, 2, 1, 3).reshape(len(rows) * f, kept * 3)  # [n * F, K' * 3]
        table = pd.DataFrame(values, columns=mode_columns(kept))
        table.insert(0, "case_id", float(case_id))
        table.insert(1, "track_id", np.repeat([_track_number(predictions.track_ids[r], scenario_id) for r in rows], f))
        table.insert(2, "frame_id", np.tile(frames, len(rows)))
        table.insert(3, "timestamp_ms", np.tile(frames * 100, len(rows)))
        table.insert(4, "agent_type", "car")
        table.insert(5, "track_to_predict", 1.0)
        table.insert(6, "interesting_agent", np.repeat(ego[rows].astype(np.float64), f))
        pieces.setdefault(interaction_location(scenario_id, case_id), []).append(table)
    tables = {}
    for location, parts in pieces.items():
        table = pd.concat(parts, ignore_index=True).sort_values(["case_id", "track_id", "frame_id"], kind="stable")
        repeated = table.duplicated(["case_id", "track_id", "frame_id"])
        if repeated.any():
            case, track = table.loc[repeated, ["case_id", "track_id"]].iloc[0]
            raise ValueError(f"location {location!r}: case {case:g} track {track} is predicted more than once")
        tables[location] = table.reset_index(drop=True)
    return tables


def write_interaction_zip(predictions: Predictions, path: str | Path) -> Path:
    """Write ``<location>_sub.csv`` for every location into the zip file ``path`` (atomically)."""
    path = Path(path)
    tables = interaction_tables(predictions)
    with (
        atomic_path(path, SUBMISSION) as temporary,
        zipfile.ZipFile(temporary, "w", compression=zipfile.ZIP_DEFLATED) as archive,
    ):
        for location, table in sorted(tables.items()):
            archive.writestr(f"{location}{SUFFIX}", table.to_csv(index=False))
    return path


def read_interaction_submission(path: str | Path) -> dict[str, pd.DataFrame]:
    """``{file name: table}`` of a submission zip, a folder of ``*_sub.csv`` files or one csv file."""
    path = Path(path)
    if path.is_dir():
        return {p.name: pd.read_csv(p) for p in sorted(path.glob(f"*{SUFFIX}"))}
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            return {
                name: pd.read_csv(io.BytesIO(archive.read(name)))
                for name in sorted(archive.namelist())
                if not name.endswith("/")
            }
    return {path.name: pd.read_csv(path)}
