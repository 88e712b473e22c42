"""Argoverse 2 leaderboard file: parquet written by av2's ``ChallengeSubmission``.

``ChallengeSubmission.predictions`` maps ``scenario_id -> (probabilities (K,), {track_id: (K, 60, 2)})``
in city coordinates; the K probabilities belong to the scenario (one joint "world" per mode) and must
sum to one (``np.isclose``). Two track selections:

* ``tracks="focal"`` (single-agent challenge): the focal track of each scenario; its probabilities.
* ``tracks="all"`` (multi-world challenge): every predicted agent of the scenario (give the scored
  tracks); the scenario probability of mode k is the mean of the agents' probabilities of mode k.

Probabilities are cast to float64 and renormalised (a float32 softmax may miss ``np.isclose(1, sum)``).
Modes are written in decreasing probability: av2's ``from_parquet`` sorts rows by probability with
an unstable sort, so in a multi-world scenario two modes of *equal* probability may come back
swapped between tracks; give distinct probabilities where that matters.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np

from gamdtp._optional import require
from gamdtp.prediction import Predictions
from gamdtp.submission.parts import focal_rows, scenario_rows

FUTURE_STEPS = 60
Tracks = Literal["focal", "all"]


def _submission_module():
    return require("av2.datasets.motion_forecasting.eval.submission", "the Argoverse 2 submission")


def challenge_predictions(
    predictions: Predictions, tracks: Tracks = "focal"
) -> dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]:
    """The ``ChallengeSubmission.predictions`` mapping of ``predictions``."""
    if tracks not in ("focal", "all"):
        raise ValueError(f"tracks must be 'focal' or 'all', got {tracks!r}")
    f = predictions.trajectories.size(2)
    if f != FUTURE_STEPS:
        raise ValueError(f"Argoverse 2 submissions need {FUTURE_STEPS} future steps, got {f}")
    trajectories = predictions.trajectories.detach().cpu().double().numpy()  # [A, K, F, 2]
    probabilities = predictions.probabilities.detach().cpu().double().numpy()  # [A, K]
    if tracks == "focal":
        groups = [np.array([row]) for row in focal_rows(predictions)]
    else:
        groups = scenario_rows(predictions)
    out: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for scenario_id, rows in zip(predictions.scenario_ids, groups):
        if len(rows) == 0:
            raise ValueError(f"scenario {scenario_id!r} has no predicted agent")
        scenario_prob = probabilities[rows].mean(0)  # [K]
        if not (np.isfinite(scenario_prob).all() and (scenario_prob >= 0).all() and scenario_prob.sum() > 0):
            raise ValueError(f"scenario {scenario_id!r}: probabilities must be finite, >= 0, not all 0")
        order = np.argsort(-scenario_prob, kind="stable")  # [K]
        scenario_prob = scenario_prob[order] / scenario_prob[order].sum()
        out[scenario_id] = (
            scenario_prob,
            {predictions.track_ids[row]: trajectories[row][order] for row in rows},
        )
    return out


def write_argoverse2_parquet(predictions: Predictions, path: str | Path, tracks: Tracks = "focal") -> Path:
    """Write the Argoverse 2 submission to ``path`` (atomically) through ``ChallengeSubmission``."""
    submission = _submission_module().ChallengeSubmission(predictions=challenge_predictions(predictions, tracks))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    submission.to_parquet(temporary)
    os.replace(temporary, path)
    return path


def read_argoverse2_parquet(path: str | Path):
    """Load a submission with the official loader (``ChallengeSubmission.from_parquet``)."""
    return _submission_module().ChallengeSubmission.from_parquet(Path(path))
