"""Per-rank part files: :class:`~gamdtp.prediction.Predictions` saved as plain ``.npz`` arrays.

Under DDP every rank writes its own parts (the rank is in the file name); rank 0 then reads all
parts, drops repeated scenarios (a padding ``DistributedSampler`` repeats samples so every rank gets
the same count) and writes the leaderboard file. Parts hold numbers and strings only and are read
with ``allow_pickle=False``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from datamodules.atomic import atomic_path
from gamdtp.prediction import Predictions

SUBMISSION = "the submission file"
"""What the format writers write, in :class:`~datamodules.atomic.UnwritableFolderError` messages."""

_FIELDS = ("batch", "trajectories", "probabilities", "focal_mask", "ego_mask")


def save_part(path: str | Path, predictions: Predictions) -> None:
    """Write ``predictions`` to ``path`` (``.npz``), atomically (a temporary file, then a rename)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {name: getattr(predictions, name).detach().cpu().numpy() for name in _FIELDS}
    arrays["dataset"] = np.array(predictions.dataset)
    arrays["scenario_ids"] = np.array(predictions.scenario_ids, dtype=str).reshape(-1)
    arrays["case_ids"] = np.array(predictions.case_ids, dtype=np.int64).reshape(-1)
    arrays["track_ids"] = np.array(predictions.track_ids, dtype=str).reshape(-1)
    if predictions.yaw is not None:
        arrays["yaw"] = predictions.yaw.detach().cpu().numpy()
    with atomic_path(path, "prediction parts", suffix=".npz") as temporary:
        np.savez(temporary, **arrays)


def load_part(path: str | Path) -> Predictions:
    """Read a part written by :func:`save_part`; ``ValueError`` naming the file when it is not one."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a prediction part file ({error})") from error
    missing = {"dataset", "scenario_ids", "case_ids", "track_ids", *_FIELDS} - set(arrays)
    if missing:
        raise ValueError(f"{path}: prediction part file lacks {sorted(missing)}")
    return Predictions(
        dataset=str(arrays["dataset"]),
        scenario_ids=[str(s) for s in arrays["scenario_ids"]],
        case_ids=[int(c) for c in arrays["case_ids"]],
        track_ids=[str(t) for t in arrays["track_ids"]],
        yaw=torch.from_numpy(arrays["yaw"]) if "yaw" in arrays else None,
        **{name: torch.from_numpy(arrays[name]) for name in _FIELDS},
    )


def concatenate(parts: Sequence[Predictions]) -> Predictions:
    """One :class:`Predictions` holding all scenarios of ``parts`` in order."""
    if not parts:
        raise ValueError("no predictions to concatenate")
    datasets = {p.dataset for p in parts}
    if len(datasets) != 1:
        raise ValueError(f"predictions of different datasets cannot be merged: {sorted(datasets)}")
    with_yaw = {p.yaw is not None for p in parts}
    if len(with_yaw) != 1:
        raise ValueError("some predictions carry yaw and others do not")
    offsets = np.cumsum([0] + [len(p.scenario_ids) for p in parts[:-1]])
    return Predictions(
        dataset=parts[0].dataset,
        scenario_ids=[s for p in parts for s in p.scenario_ids],
        case_ids=[c for p in parts for c in p.case_ids],
        track_ids=[t for p in parts for t in p.track_ids],
        batch=torch.cat([p.batch.cpu() + int(offset) for p, offset in zip(parts, offsets)]),
        trajectories=torch.cat([p.trajectories.detach().cpu().double() for p in parts]),
        probabilities=torch.cat([p.probabilities.detach().cpu().double() for p in parts]),
        focal_mask=torch.cat([p.focal_mask.cpu() for p in parts]),
        ego_mask=torch.cat([p.ego_mask.cpu() for p in parts]),
        yaw=torch.cat([p.yaw.detach().cpu().double() for p in parts]) if parts[0].yaw is not None else None,
    )


def scenario_keys(predictions: Predictions) -> list[tuple[str, int]]:
    """The key of every scenario: ``(scenario_id, case_id)``."""
    return list(zip(predictions.scenario_ids, predictions.case_ids))


def drop_duplicate_scenarios(predictions: Predictions) -> tuple[Predictions, int]:
    """Keep the first occurrence of every scenario key; return the result and how many were dropped."""
    seen: set[tuple[str, int]] = set()
    first = []
    for key in scenario_keys(predictions):
        first.append(key not in seen)
        seen.add(key)
    kept = torch.tensor(first, dtype=torch.bool)  # [B]
    dropped = int((~kept).sum())
    if dropped == 0:
        return predictions, 0
    new_index = torch.cumsum(kept.long(), 0) - 1  # [B]
    rows = kept[predictions.batch]  # [A]
    return (
        Predictions(
            dataset=predictions.dataset,
            scenario_ids=[s for s, k in zip(predictions.scenario_ids, first) if k],
            case_ids=[c for c, k in zip(predictions.case_ids, first) if k],
            track_ids=[t for t, r in zip(predictions.track_ids, rows.tolist()) if r],
            batch=new_index[predictions.batch[rows]],
            trajectories=predictions.trajectories[rows],
            probabilities=predictions.probabilities[rows],
            focal_mask=predictions.focal_mask[rows],
            ego_mask=predictions.ego_mask[rows],
            yaw=None if predictions.yaw is None else predictions.yaw[rows],
        ),
        dropped,
    )


def scenario_rows(predictions: Predictions) -> list[np.ndarray]:
    """For every scenario, the agent rows that belong to it (in their input order)."""
    batch = predictions.batch.cpu().numpy()
    order = np.argsort(batch, kind="stable")
    bounds = np.searchsorted(batch[order], np.arange(len(predictions.scenario_ids) + 1))
    return [order[bounds[i] : bounds[i + 1]] for i in range(len(predictions.scenario_ids))]


def focal_rows(predictions: Predictions) -> np.ndarray:
    """The row of the one focal agent of every scenario, [B]; ``ValueError`` when one has none or several."""
    focal = predictions.focal_mask.cpu().numpy()
    rows = []
    for scenario_id, agent_rows in zip(predictions.scenario_ids, scenario_rows(predictions)):
        chosen = agent_rows[focal[agent_rows]]
        if len(chosen) != 1:
            raise ValueError(f"scenario {scenario_id!r} has {len(chosen)} focal agents, expected exactly one")
        rows.append(chosen[0])
    return np.asarray(rows, dtype=np.int64)
