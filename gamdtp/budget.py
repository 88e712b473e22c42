"""``CPUTimeBudget``: stop training after a budget of the process's CPU time, not of wall-clock time.

Lightning's ``max_time`` counts wall-clock seconds, so a run that shares the machine with other work
makes fewer steps than the same run alone, and two configurations trained at different moments are
not compared on equal terms. With one thread (``OMP_NUM_THREADS=1``, ``num_workers: 0``) the
process's CPU time is the compute the run received: a budget of CPU seconds gives every run the
same compute whatever the load, and the run's wall time stretches instead. The budget's elapsed share
also drives ``GAMDTPModule(schedule_interval="time")``, so each run's learning-rate schedule ends
when its budget ends.

With data-loader workers (``num_workers > 0``) their CPU time is not counted (it is not this
process's); the budget then covers the training process alone.

Example (``trainer.callbacks`` of a config)::

    - class_path: gamdtp.budget.CPUTimeBudget
      init_args: {duration: "00:00:30:00"}
"""

from __future__ import annotations

import time
from datetime import timedelta
from typing import Any

from lightning.pytorch import Callback, LightningModule, Trainer


def parse_duration(duration: str | float | dict[str, float] | timedelta) -> float:
    """Seconds of ``"DD:HH:MM:SS"`` (Lightning's ``max_time`` format), a number of seconds, a
    ``timedelta`` or its keyword dict (``{"minutes": 30}``)."""
    if isinstance(duration, timedelta):
        seconds = duration.total_seconds()
    elif isinstance(duration, dict):
        seconds = timedelta(**duration).total_seconds()
    elif isinstance(duration, str):
        parts = duration.split(":")
        if len(parts) != 4 or not all(part.strip().isdigit() for part in parts):
            raise ValueError(f"duration {duration!r}: expected 'DD:HH:MM:SS'")
        days, hours, minutes, secs = (int(part) for part in parts)
        seconds = timedelta(days=days, hours=hours, minutes=minutes, seconds=secs).total_seconds()
    else:
        seconds = float(duration)
    if not seconds > 0:
        raise ValueError(f"the budget must be positive, got {duration!r}")
    return seconds


class CPUTimeBudget(Callback):
    """Stop ``fit`` once the training process has used ``duration`` of CPU time (see the module docstring).

    The CPU time spent before a checkpoint is stored in it, so a resumed run continues its budget.

    Args:
        duration: ``"DD:HH:MM:SS"``, seconds, a ``timedelta`` or its keyword dict.
    """

    def __init__(self, duration: str | float | dict[str, float] | timedelta) -> None:
        super().__init__()
        self.duration = parse_duration(duration)
        self._offset = 0.0  # CPU seconds of earlier runs of this training (from a checkpoint)
        self._start: float | None = None

    def elapsed(self) -> float:
        """CPU seconds this training has used (0 before it starts)."""
        if self._start is None:
            return self._offset
        return self._offset + time.process_time() - self._start

    def fraction(self) -> float:
        """The elapsed share of the budget (may pass 1 by the last step)."""
        return self.elapsed() / self.duration

    @property
    def state_key(self) -> str:
        return self._generate_state_key(duration=self.duration)

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._start = time.process_time()

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, *args: Any) -> None:
        self._check(trainer)

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._check(trainer)

    def _check(self, trainer: Trainer) -> None:
        spent = self.elapsed() >= self.duration
        if trainer.strategy.reduce_boolean_decision(spent, all=False):
            trainer.should_stop = True

    def state_dict(self) -> dict[str, Any]:
        return {"elapsed": self.elapsed()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._offset = float(state_dict["elapsed"])
