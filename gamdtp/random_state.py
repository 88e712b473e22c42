"""``RandomStateCheckpoint``: the global random generators travel with the checkpoint.

Lightning checkpoints hold no random state, so a resumed run would draw other dropout masks than the
uninterrupted one. This callback stores Python's ``random``, NumPy's and torch's (CPU and every CUDA
device's) generator states in the checkpoint and puts them back **at the first training batch after
the restore**: by then Lightning has rebuilt the loaders and run the resumed run's set-up, which draw
numbers the uninterrupted run drew before the checkpoint was written.

The training loader's order, position and augmentation seeds are restored separately, by the loader's
own state (:mod:`datamodules.loader`). Everything is stored as tensors and plain numbers, so the
checkpoint still loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch
from lightning.pytorch import Callback, LightningModule, Trainer


def collect_random_state() -> dict[str, Any]:
    """The state of the global Python, NumPy and torch (CPU, CUDA) generators, as tensors and numbers."""
    version, words, gauss = random.getstate()
    kind, keys, position, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": {"version": version, "state": torch.tensor(words, dtype=torch.int64), "gauss": gauss},
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "position": int(position),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def apply_random_state(state: dict[str, Any]) -> None:
    """Set the global generators to a state of :func:`collect_random_state`."""
    python = state["python"]
    random.setstate((python["version"], tuple(python["state"].tolist()), python["gauss"]))
    numpy = state["numpy"]
    keys = numpy["keys"].numpy().astype(np.uint32)
    np.random.set_state((numpy["kind"], keys, numpy["position"], numpy["has_gauss"], numpy["cached"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


class RandomStateCheckpoint(Callback):
    """Save the global random generators in every checkpoint; restore them when training resumes."""

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        return collect_random_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending = state_dict

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        if self._pending is not None:
            apply_random_state(self._pending)
            self._pending = None
