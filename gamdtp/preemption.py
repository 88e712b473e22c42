"""Preemption: on SIGTERM ``gamdtp fit`` writes ``last.ckpt`` and exits with :data:`PREEMPTED_STATUS`.

A cluster scheduler sends SIGTERM some time before it kills a job. Lightning's signal connector only
notes it (``trainer.received_sigterm``); the training loop then finishes the running batch and raises
``SIGTERMException`` at the batch boundary, where the state is consistent. :class:`PreemptionCheckpoint`
writes a checkpoint there (as Lightning's ``OnExceptionCheckpoint`` does, but only for SIGTERM, into
the run's checkpoint folder, named ``last.ckpt`` so that ``--ckpt_path last`` finds it), and the CLI
exits with status 143 (128 + SIGTERM, what a shell reports for a job ended by SIGTERM).

Lost processes: a rank of a multi-device job that dies (killed, out of memory, its node lost) makes the
others' next collective fail at once (gloo: "Connection closed by peer"); one that hangs makes them wait
for the process group's timeout, which ``gamdtp fit`` sets to :data:`DDP_TIMEOUT_S` (``--ddp_timeout``)
instead of torch's 30 minutes. A data loader worker that dies makes the loader raise in the training
process. :func:`lost_process_reason` tells these errors from others, so the CLI stops the job with one
line (exit status :data:`LOST_PROCESS_STATUS`) that says what happened and how to continue: the state of
a failed step is not saved, ``--ckpt_path last`` resumes the newest checkpoint.
"""

from __future__ import annotations

import os
import re
import signal

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException

PREEMPTED_STATUS = 128 + signal.SIGTERM
"""The exit status of ``gamdtp fit`` stopped by SIGTERM after writing its checkpoint (143)."""
LOST_PROCESS_STATUS = 1
"""The exit status of a run stopped because another rank or a data loader worker was lost."""
DDP_TIMEOUT_S = 300.0
"""Seconds a rank waits for the others in a collective before the job stops (``--ddp_timeout``; torch's default is
30 minutes). Work that keeps one rank busy alone for longer stops the job too: rank 0 converting the raw data in
``prepare_data`` (build the cache with ``gamdtp preprocess`` before a multi-device run), or a very long validation
or checkpoint write."""
_LOADER_WORKER = re.compile(r"DataLoader worker \(pid\(?s?\)? ?[\d, ]+\)|DataLoader timed out")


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


def _distributed_error(error: BaseException) -> bool:
    """Whether ``error`` is a torch.distributed backend's failure (gloo's are plain ``RuntimeError``s)."""
    import torch.distributed as dist

    if isinstance(error, getattr(dist, "DistError", ())):
        return True
    text = str(error)
    return isinstance(error, RuntimeError) and ("/gloo/" in text or "NCCL" in text)


def _first_sentence(text: str) -> str:
    """A backend's message without its source location (gloo's ``[.../pair.cc:553] ``), up to its first full stop."""
    text = re.sub(r"^\[[^\]]*\.(?:cc|cpp|h)(?::\d+)?\]\s*", "", text)
    return re.split(r"(?<=[^.])\.(?:\s|$)", text, maxsplit=1)[0]


def lost_process_reason(error: BaseException, where: str = "this rank", timeout_s: float | None = None) -> str | None:
    """One line on why a run stopped when ``error`` (or its cause) is the loss of another process of the job: a
    rank that died or hangs (``where``: which rank this is, ``timeout_s``: the process group's timeout), or a
    data loader worker that died; ``None`` for any other error."""
    while error is not None:
        text = " ".join(str(error).split())
        if isinstance(error, RuntimeError) and _LOADER_WORKER.search(text):
            return (
                f"a data loader worker process was lost: {_first_sentence(text)} (killed from outside, often by the "
                "out-of-memory killer: fewer data.num_workers or a smaller batch need less memory)"
            )
        if _distributed_error(error):
            backend = "gloo: " if "/gloo/" in text else ""
            if re.search(r"timed? ?out", text, re.IGNORECASE):
                limit = f" ({timeout_s:g} s, --ddp_timeout)" if timeout_s is not None else ""
                return (
                    f"{where} waited longer than the process group's timeout{limit} for another rank, which hangs or "
                    f"is gone ({backend}{_first_sentence(text)}); if one rank legitimately works alone longer (rank 0 "
                    "building the cache: run gamdtp preprocess first; a long validation or checkpoint), raise "
                    "--ddp_timeout"
                )
            return (
                f"{where} lost another rank of the job, which died: see that rank's own output (killed, out of "
                f"memory, its node lost) ({backend}{_first_sentence(text)})"
            )
        error = error.__cause__
    return None
