"""``gamdtp fit|validate|test|predict``: the Lightning CLI over GAMDTP's modules and data.

* ``--model`` takes any :class:`gamdtp.model.ForecastingModule` (GAMDTP, or a baseline such as
  ``gamdtp.baselines.ConstantVelocity``); its ``dataset``, ``num_historical_steps`` and
  ``num_future_steps`` are **linked** from the data section, so they are written once.
* Configs are read with OmegaConf interpolation (``${model.init_args.hidden_dim}`` style absolute
  paths work).
* ``fit`` defaults: a CSV logger under ``trainer.default_root_dir`` (``runs/``; set
  ``trainer.logger`` to a TensorBoardLogger to use TensorBoard) and a rich progress bar; the per-dataset configs in ``configs/``
  add checkpointing on the benchmark's ranking metric. Checkpoints are written atomically in their
  own folder (:class:`gamdtp.checkpoint_io.AtomicCheckpointIO`, unless the config gives a
  ``CheckpointIO`` plugin).
* ``predict`` writes the dataset's leaderboard file: unless the config already has a
  :class:`~gamdtp.submission.SubmissionWriter` callback, the dataset's writer is added, writing to
  ``<trainer.default_root_dir>/submission/<file>`` (Argoverse 1 ``.h5``, Argoverse 2 ``.parquet``,
  INTERACTION ``.zip``); the path is printed at the end.
* Every run gets :class:`~gamdtp.random_state.RandomStateCheckpoint` (checkpoints carry the random
  generators, so a resumed run draws what the uninterrupted one drew) and
  :class:`~gamdtp.preemption.PreemptionCheckpoint`: on SIGTERM ``fit`` stops at the next batch boundary,
  writes ``last.ckpt`` and exits with status 143 (:data:`~gamdtp.preemption.PREEMPTED_STATUS`).
  ``--ckpt_path last`` resumes the newest ``last*.ckpt`` or SLURM ``hpc_ckpt_*.ckpt`` of
  ``trainer.default_root_dir``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jsonargparse import set_parsing_settings
from lightning.fabric.plugins import CheckpointIO
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ProgressBar, RichProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

from datamodules.datamodule import GAMDTPDataModule
from gamdtp.benchmarks import benchmark, load
from gamdtp.checkpoint_io import AtomicCheckpointIO
from gamdtp.model import ForecastingModule
from gamdtp.preemption import PREEMPTED_STATUS, PreemptionCheckpoint
from gamdtp.random_state import RandomStateCheckpoint

LINKED = ("dataset", "num_historical_steps", "num_future_steps")


class GAMDTPCLI(LightningCLI):
    """LightningCLI with the data -> model links of :data:`LINKED` and a default submission writer."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for name in LINKED:
            parser.link_arguments(f"data.{name}", f"model.init_args.{name}", apply_on="parse")

    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list[Any]) -> Trainer:
        if config.get("logger") in (None, True):  # default: CSV files under default_root_dir (no extra dependency)
            config["logger"] = CSVLogger(save_dir=config.get("default_root_dir") or "runs")
        given = config.get("callbacks") or []
        given = given if isinstance(given, list) else [given]
        if config.get("enable_progress_bar") is not False and not any(isinstance(c, ProgressBar) for c in given):
            callbacks = [*callbacks, RichProgressBar()]  # a default that `enable_progress_bar: false` turns off
        plugins = config.get("plugins") or []
        plugins = plugins if isinstance(plugins, list) else [plugins]
        if not any(isinstance(plugin, CheckpointIO) for plugin in plugins):  # atomic checkpoints in their folder
            config["plugins"] = [*plugins, AtomicCheckpointIO()]
        if not any(isinstance(c, RandomStateCheckpoint) for c in given):
            callbacks = [*callbacks, RandomStateCheckpoint()]
        checkpointing = config.get("enable_checkpointing") is not False
        if checkpointing and not any(isinstance(c, PreemptionCheckpoint) for c in given):
            callbacks = [*callbacks, PreemptionCheckpoint()]
        return super()._instantiate_trainer(config, callbacks)

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        """Checkpoints load with ``weights_only=True`` only; ``ckpt_path: last`` finds the newest
        ``last.ckpt`` of every earlier run under ``trainer.default_root_dir`` (each run logs into a new
        ``version_N`` folder, the only one Lightning would search)."""
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if "weights_only" in kwargs:
            kwargs["weights_only"] = True
        if kwargs.get("ckpt_path") == "last":
            found = latest_last_checkpoint(self.trainer.default_root_dir)
            if found is not None:
                kwargs["ckpt_path"] = str(found)
        return kwargs

    def before_predict(self) -> None:
        from gamdtp.submission import SubmissionWriter

        if any(isinstance(callback, SubmissionWriter) for callback in self.trainer.callbacks):
            return
        record = benchmark(self.model.dataset)
        path = Path(self.trainer.default_root_dir) / "submission" / record.submission_file
        self.trainer.callbacks.append(load(record.writer)(path))

    def after_predict(self) -> None:
        from gamdtp.submission import SubmissionWriter

        for callback in self.trainer.callbacks:
            if isinstance(callback, SubmissionWriter) and callback.result is not None and self.trainer.is_global_zero:
                result = callback.result
                print(f"wrote {result.path} ({result.num_scenarios} scenarios)")


def latest_last_checkpoint(root: str | Path) -> Path | None:
    """The most recently written ``last*.ckpt`` (or SLURM requeue ``hpc_ckpt_*.ckpt``) anywhere under
    ``root``, or ``None``."""
    found = [path for pattern in ("**/last*.ckpt", "**/hpc_ckpt_*.ckpt") for path in Path(root).glob(pattern)]
    found = [path for path in found if path.is_file()]
    return max(found, key=lambda path: path.stat().st_mtime_ns, default=None)


def _cli(args: list[str] | None, run: bool) -> GAMDTPCLI:
    set_parsing_settings(omegaconf_absolute_to_relative_paths=True)
    return GAMDTPCLI(
        ForecastingModule,
        GAMDTPDataModule,
        subclass_mode_model=True,
        parser_kwargs={"parser_mode": "omegaconf+"},
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"default_root_dir": "runs"},
        args=args,
        run=run,
    )


def run(command: str, argv: Sequence[str]) -> GAMDTPCLI:
    """Run one Lightning sub-command (``fit`` ...) with the remaining command-line arguments."""
    args = [command, *argv]
    from_command_line = sys.argv[1:] == args  # `gamdtp <command> ...`: let the CLI read sys.argv itself
    return _cli(None if from_command_line else args, run=True)


def build(argv: Sequence[str]) -> GAMDTPCLI:
    """The CLI's ``model``, ``datamodule`` and ``trainer`` from config arguments, without running
    anything (notebooks, scripts): ``build(["--config", "configs/av2.yaml", "--data.root", root])``."""
    return _cli(list(argv), run=False)


def _main(command: str, argv: Sequence[str] | None) -> int:
    """Run the command; a run stopped by SIGTERM returns :data:`PREEMPTED_STATUS` (143)."""
    try:
        run(command, list(sys.argv[2:] if argv is None else argv))
    except SIGTERMException:
        print(
            f"gamdtp {command}: stopped by SIGTERM; the state is saved, continue with --ckpt_path last",
            file=sys.stderr,
        )
        return PREEMPTED_STATUS
    return 0


def main_fit(argv: Sequence[str] | None = None) -> int:
    return _main("fit", argv)


def main_validate(argv: Sequence[str] | None = None) -> int:
    return _main("validate", argv)


def main_test(argv: Sequence[str] | None = None) -> int:
    return _main("test", argv)


def main_predict(argv: Sequence[str] | None = None) -> int:
    return _main("predict", argv)
