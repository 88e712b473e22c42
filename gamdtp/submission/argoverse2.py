"""Argoverse 2 leaderboard file: parquet written by av2's ``ChallengeSubmission``.

``ChallengeSubmission.predictions`` maps ``scenario_id -> (probabilities (K,), {track_id: (K, 60, 2)})``
in city coordinates; the K probabilities belong to the scenario (one joint "world" per mode) and must
sum to one (``np.isclose``). Two track selections:

* ``tracks="focal"`` (single-agent challenge): the focal track of each scenario; its probabilities.
* ``tracks="all"`` (multi-world challenge): every predicted agent of the scenario (give the scored
  tracks); the scenario probability of mode k is the mean of the agents' probabilities of mode k.

Probabilities are cast to float64 and renormalised (a float32 softmax may miss ``np.isclose(1, sum)``),
modes are written in decreasing probability, and ties are broken (:data:`TIE_BREAK`): av2's
``from_parquet`` sorts rows by probability with an unstable sort, so modes of *equal* probability
would come back with their worlds swapped between the tracks of a scenario. The writer reads the
file back with the official loader and checks it (``verify``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from datamodules._optional import require
from datamodules.atomic import atomic_path
from gamdtp.prediction import Predictions
from gamdtp.submission.parts import SUBMISSION, focal_rows, scenario_rows

FUTURE_STEPS = 60
TIE_BREAK = 1e-9
"""Added ``(K - 1 - k) * TIE_BREAK`` to the k-th most probable mode (then renormalised), so that no
two modes have equal probability: av2's ``from_parquet`` sorts with an unstable sort and mixes the
worlds of tied modes up between tracks (measured: 3000 multi-world scenarios with tied probabilities
failed the round trip). Changes brier scores by < 1e-8."""
Tracks = Literal["focal", "all"]
ScenarioMap = dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]  # ChallengeSubmission.predictions


def _submission_module():
    return require("av2.datasets.motion_forecasting.eval.submission", "the Argoverse 2 submission")


def challenge_predictions(predictions: Predictions, tracks: Tracks = "focal") -> ScenarioMap:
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
    out: ScenarioMap = {}
    for scenario_id, rows in zip(predictions.scenario_ids, groups):
        if len(rows) == 0:
            raise ValueError(f"scenario {scenario_id!r} has no predicted agent")
        scenario_prob = probabilities[rows].mean(0)  # [K]
        if not (np.isfinite(scenario_prob).all() and (scenario_prob >= 0).all() and scenario_prob.sum() > 0):
            raise ValueError(f"scenario {scenario_id!r}: probabilities must be finite, >= 0, not all 0")
        order = np.argsort(-scenario_prob, kind="stable")  # [K]
        scenario_prob = scenario_prob[order] / scenario_prob[order].sum()
        scenario_prob = scenario_prob + TIE_BREAK * np.arange(len(order) - 1, -1, -1)  # strictly decreasing
        scenario_prob = scenario_prob / scenario_prob.sum()
        out[scenario_id] = (
            scenario_prob,
            {predictions.track_ids[row]: trajectories[row][order] for row in rows},
        )
    return out


def _mode_permutation(loaded: np.ndarray, written: np.ndarray) -> np.ndarray | None:
    """For each loaded mode, the written mode with the identical trajectory; ``None`` if one has none."""
    same = (loaded[:, None] == written[None]).all(axis=(-1, -2))  # [K, K]
    return same.argmax(1) if same.any(1).all() else None


def _check_round_trip(expected: ScenarioMap, loaded: ScenarioMap, path: Path) -> None:
    """Raise ``ValueError`` unless ``loaded`` (read by av2) holds the ``expected`` worlds.

    av2 may reorder modes of equal probability; that is harmless as long as every track keeps the same
    world order (one permutation per scenario) and the probabilities follow it.
    """
    if sorted(loaded) != sorted(expected):
        raise ValueError(f"{path}: the official loader read {len(loaded)} scenarios, {len(expected)} were written")
    for scenario_id, (probabilities, tracks) in expected.items():
        back_probabilities, back_tracks = loaded[scenario_id]
        if sorted(back_tracks) != sorted(tracks):
            raise ValueError(f"{path}: scenario {scenario_id!r} reads back with other tracks")
        permutations = [_mode_permutation(back_tracks[t], trajectories) for t, trajectories in tracks.items()]
        first = permutations[0]
        if first is None or any(p is None or not np.array_equal(p, first) for p in permutations):
            raise ValueError(f"{path}: scenario {scenario_id!r} reads back with its worlds mixed up between tracks")
        if not np.allclose(back_probabilities, probabilities[first], rtol=0, atol=1e-12):
            raise ValueError(f"{path}: scenario {scenario_id!r} reads back with other probabilities")


def write_argoverse2_parquet(
    predictions: Predictions, path: str | Path, tracks: Tracks = "focal", verify: bool = True
) -> Path:
    """Write the Argoverse 2 submission to ``path`` (atomically) through ``ChallengeSubmission``.

    With ``verify`` the file is read back with the official ``ChallengeSubmission.from_parquet``
    before it is moved into place, and must hold the same numbers (about 2 s per 1000 scenarios).
    """
    module = _submission_module()
    expected = challenge_predictions(predictions, tracks)
    submission = module.ChallengeSubmission(predictions=expected)
    path = Path(path)
    with atomic_path(path, SUBMISSION) as temporary:  # a failed check, too, leaves no file behind
        submission.to_parquet(temporary)
        if verify:
            _check_round_trip(expected, module.ChallengeSubmission.from_parquet(temporary).predictions, path)
    return path


def read_argoverse2_parquet(path: str | Path):
    """Load a submission with the official loader (``ChallengeSubmission.from_parquet``)."""
    return _submission_module().ChallengeSubmission.from_parquet(Path(path))
