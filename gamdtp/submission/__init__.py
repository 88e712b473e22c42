"""Leaderboard submission files: writers (Lightning callbacks), readers and ``gamdtp validate-submission``.

* :class:`Argoverse1SubmissionWriter` -> h5 (``argoverse_forecasting`` rows ``seq_id, x, y, probability``);
* :class:`Argoverse2SubmissionWriter` -> parquet through av2's ``ChallengeSubmission``;
* :class:`InteractionSubmissionWriter` -> zip of ``<location>_sub.csv`` (x, y, yaw per mode, frames 11-40).

All consume the :class:`~gamdtp.prediction.Predictions` returned by ``predict_step`` and merge
per-rank parts without duplicates (:func:`merge_parts`).
"""

from __future__ import annotations

from gamdtp._lazy import lazy_exports

# public name -> module; imported on first use, so that e.g. `gamdtp validate-submission` does not
# pay for Lightning and torchmetrics
_EXPORTS: dict[str, str] = {
    "Argoverse1SubmissionWriter": "gamdtp.submission.writer",
    "Argoverse2SubmissionWriter": "gamdtp.submission.writer",
    "InteractionSubmissionWriter": "gamdtp.submission.writer",
    "MergeResult": "gamdtp.submission.writer",
    "SubmissionWriter": "gamdtp.submission.writer",
    "challenge_predictions": "gamdtp.submission.argoverse2",
    "concatenate": "gamdtp.submission.parts",
    "drop_duplicate_scenarios": "gamdtp.submission.parts",
    "interaction_location": "gamdtp.submission.interaction",
    "interaction_tables": "gamdtp.submission.interaction",
    "load_part": "gamdtp.submission.parts",
    "merge_parts": "gamdtp.submission.writer",
    "read_argoverse1_h5": "gamdtp.submission.argoverse1",
    "read_argoverse2_parquet": "gamdtp.submission.argoverse2",
    "read_interaction_submission": "gamdtp.submission.interaction",
    "save_part": "gamdtp.submission.parts",
    "write_argoverse1_h5": "gamdtp.submission.argoverse1",
    "write_argoverse2_parquet": "gamdtp.submission.argoverse2",
    "write_interaction_zip": "gamdtp.submission.interaction",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
