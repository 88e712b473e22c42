"""Test-only Lightning callbacks for the crash-and-resume tests (imported by ``gamdtp fit`` subprocesses)."""

from __future__ import annotations

import os
import signal
from typing import Any

from lightning.pytorch import Callback, LightningModule, Trainer


class KillAtStep(Callback):
    """SIGKILL this process when training is about to run the batch after ``step`` optimizer steps.

    Lightning runs checkpoint callbacks after every other callback, so the checkpoint written at the
    end of step ``step`` is complete on disk when this fires at the start of the next batch.
    """

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class RecordBatches(Callback):
    """Append ``<global step> <scenario ids>`` of every trained batch to the text file ``path``."""

    def __init__(self, path: str) -> None:
        self.path = path

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        with open(self.path, "a") as handle:
            handle.write(f"{trainer.global_step} {' '.join(map(str, batch.scenario_id))}\n")
