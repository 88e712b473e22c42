"""Leaderboard submission files: writers (Lightning callbacks), readers and ``gamdtp validate-submission``.

* :class:`Argoverse1SubmissionWriter` -> h5 (``argoverse_forecasting`` rows ``seq_id, x, y, probability``);
* :class:`Argoverse2SubmissionWriter` -> parquet through av2's ``ChallengeSubmission``;
* :class:`InteractionSubmissionWriter` -> zip of ``<location>_sub.csv`` (x, y, yaw per mode, frames 11-40).

All consume the :class:`~gamdtp.prediction.Predictions` returned by ``predict_step`` and merge
per-rank parts without duplicates (:func:`merge_parts`).
"""

from gamdtp.submission.argoverse1 import read_argoverse1_h5, write_argoverse1_h5
from gamdtp.submission.argoverse2 import challenge_predictions, read_argoverse2_parquet, write_argoverse2_parquet
from gamdtp.submission.interaction import (
    interaction_location,
    interaction_tables,
    prediction_yaw,
    read_interaction_submission,
    write_interaction_zip,
)
from gamdtp.submission.parts import concatenate, drop_duplicate_scenarios, load_part, save_part
from gamdtp.submission.writer import (
    Argoverse1SubmissionWriter,
    Argoverse2SubmissionWriter,
    InteractionSubmissionWriter,
    MergeResult,
    SubmissionWriter,
    merge_parts,
)

__all__ = [
    "Argoverse1SubmissionWriter",
    "Argoverse2SubmissionWriter",
    "InteractionSubmissionWriter",
    "MergeResult",
    "SubmissionWriter",
    "challenge_predictions",
    "concatenate",
    "drop_duplicate_scenarios",
    "interaction_location",
    "interaction_tables",
    "load_part",
    "merge_parts",
    "prediction_yaw",
    "read_argoverse1_h5",
    "read_argoverse2_parquet",
    "read_interaction_submission",
    "save_part",
    "write_argoverse1_h5",
    "write_argoverse2_parquet",
    "write_interaction_zip",
]
