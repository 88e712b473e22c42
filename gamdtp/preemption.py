"""Preemption: on SIGTERM ``gamdtp fit`` writes ``last.ckpt`` and exits with :data:`PREEMPTED_STATUS`.

A cluster scheduler sends SIGTERM some time before it kills a job. Lightning's signal connector only
notes it (``trainer.received_sigterm``); the training loop then finishes the running batch and raises
``SIGTERMException`` at the batch boundary, where the state is consistent. :class:`PreemptionCheckpoint`
writes a checkpoint there (as Lightning's ``OnExceptionCheckpoint`` does, but only for SIGTERM, into
the run's checkpoint folder, named ``last.ckpt`` so that ``--ckpt_path last`` finds it), and the CLI
exits with status 143 (128 + SIGTERM, what a shell reports for a job ended by SIGTERM).
"""

from __future__ import annotations

import os
import signal

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException

PREEMPTED_STATUS = 128 + signal.SIGTERM
"""The exit status of ``gamdtp fit`` stopped by SIGTERM after writing its checkpoint (143)."""


class PreemptionCheckpoint(Callback):
    """On SIGTERM, save ``<checkpoint folder>/last.ckpt`` before the run stops.

    The folder is the first ``ModelCheckpoint``'s ``dirpath`` (``<log dir>/checkpoints`` when the run
    has none); ``dirpath`` sets it explicitly. Other exceptions write nothing: their state may be
    broken (a NaN loss, an out-of-memory in the middle of a step).
    """

    FILE_NAME = "last.ckpt"

    def __init__(self, dirpath: str | None = None) -> None:
        self.dirpath = dirpath
        self.saved_path: str | None = None

    def _folder(self, trainer: Trainer) -> str:
        if self.dirpath is not None:
            return self.dirpath
        folders = [c.dirpath for c in trainer.callbacks if isinstance(c, ModelCheckpoint) and c.dirpath]
        if folders:
            return str(folders[0])
        return os.path.join(trainer.log_dir or trainer.default_root_dir, "checkpoints")

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException) or trainer.state.fn != "fit":
            return
        path = os.path.join(self._folder(trainer), self.FILE_NAME)
        trainer.save_checkpoint(path)
        self.saved_path = path
