"""Test-only Lightning callbacks for the crash-and-resume tests (imported by ``gamdtp fit`` subprocesses)."""

from __future__ import annotations

import os
import signal
from typing import Any

from lightning.pytorch import Callback, LightningModule, Trainer


class SignalAtStep(Callback):
    """Send ``signals`` (names, in order) when training is about to run the batch after ``step`` optimizer steps.

    Lightning runs checkpoint callbacks after every other callback, so the checkpoint written at the
    end of step ``step`` is complete on disk when this fires at the start of the next batch. With
    ``process_group`` the signals go to the whole process group (loader workers included), as a
    cluster scheduler sends them; otherwise to this process only.
    """

    def __init__(self, step: int, signals: list[str], process_group: bool = False) -> None:
        self.step, self.signals, self.process_group = step, signals, process_group
        self.sent = False

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        if trainer.global_step == self.step and not self.sent:
            self.sent = True
            for name in self.signals:
                if self.process_group:
                    os.killpg(os.getpgid(0), getattr(signal, name))
                else:
                    os.kill(os.getpid(), getattr(signal, name))


class RecordBatches(Callback):
    """Append ``<global step> <scenario ids> <digest>`` of every trained batch to the text file ``path``.

    The digest (sum of the agent positions, visible agent steps, visible lanes) differs between two
    augmentations of a scene.
    """

    def __init__(self, path: str) -> None:
        self.path = path

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        agent, lane = batch["agent"], batch["lane"]
        lanes = int(lane.visible_mask.sum()) if "visible_mask" in lane else lane.num_nodes
        digest = f"{float(agent.position.double().sum()):.6f}/{int(agent.visible_mask.sum())}/{lanes}"
        with open(self.path, "a") as handle:
            handle.write(f"{trainer.global_step} {','.join(map(str, batch.scenario_id))} {digest}\n")
