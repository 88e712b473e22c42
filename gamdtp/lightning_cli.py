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
  ``CheckpointIO`` plugin), never with weights that are NaN or inf. A training step whose loss or gradients are not
  finite is skipped and named in a ``warning:`` line; ``model.init_args.max_nonfinite_steps`` of them in a row stop
  the run with one ``error:`` line naming the last good checkpoint (exit status 1).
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
* ``--ckpt_path <file>`` (or ``last``) with weights that are NaN or inf is one ``error:`` line naming it.
* ``--ckpt_path <file>``: the model's evaluation options (``eval_agents``, ``keep_proposal_below``,
  ``submission_yaw``, and ``compile_mamba``) are the config's; what shapes the network comes from the
  checkpoint, a differing config value being a ``warning:`` line; a checkpoint of another setup is one
  ``error:`` line before anything runs (see :class:`GAMDTPCLI`).
* Config mistakes are one line naming the key, the value and the accepted names or values (the closest
  suggested); a run that fails before it wrote anything leaves no ``version_N`` folder; Lightning's
  advertisement, its deprecation of a torch API and its "monitored key" warning before the first validation
  are not shown (:data:`QUIET`).
* ``validate`` / ``test`` / ``predict --ensemble '[a.ckpt, b.ckpt]'``: those checkpoints of the config as
  one model, each one's modes pooled and reduced back to ``K`` (:mod:`gamdtp.ensemble`).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import shutil
import signal
import sys
import warnings
from collections.abc import Iterator, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

from jsonargparse import set_parsing_settings
from jsonargparse.typing import PositiveFloat
from lightning.fabric.plugins import CheckpointIO
from lightning.fabric.plugins.collectives.torch_collective import default_pg_timeout
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ProgressBar, RichProgressBar
from lightning.pytorch.cli import ArgsType, LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.utilities import rank_zero_warn
from lightning.pytorch.utilities.exceptions import SIGTERMException

from datamodules.benchmarks import BENCHMARKS as DATASETS
from datamodules.datamodule import GAMDTPDataModule
from gamdtp.benchmarks import benchmark, load
from gamdtp.checkpoint_io import AtomicCheckpointIO, CheckpointContents, check_state_dict, reconcile_model_options
from gamdtp.cli import ParseError, UserError, choice_error, one_line, parse_error_message
from gamdtp.model import ForecastingModule, SettingWarning
from gamdtp.preemption import (
    DDP_TIMEOUT_S,
    LOST_PROCESS_STATUS,
    PREEMPTED_STATUS,
    PreemptionCheckpoint,
    lost_process_reason,
)
from gamdtp.random_state import RandomStateCheckpoint

LINKED = ("dataset", "num_historical_steps", "num_future_steps")
QUIET = (
    r".*isinstance\(treespec, LeafSpec\)` is deprecated",  # Lightning's own use of a torch API, every command
    r".*could not find the monitored key",  # a run that ends before its first validation (Lightning raises after one)
)
"""Warnings of Lightning that ``gamdtp`` commands do not show (regular expressions of their messages)."""
QUIET_OUTSIDE_FIT = (r".*The dirpath has changed from",)
"""Also hidden in validate / test / predict: a checkpoint callback's state that only ``fit`` would use."""
QUIET_INFO = ("litlogger", "to estimate number of stepping batches")
"""Parts of Lightning's info lines that ``gamdtp`` does not show: the advertisement of its cloud logger (every
trainer) and a note on how it counts the steps of a schedule."""
RUN_FILES = frozenset({"config.yaml", "hparams.yaml"})
"""What a run's log folder holds before it has done anything: such a folder is removed when the run fails."""


class _QuietInfo(logging.Filter):
    """Drops Lightning's :data:`QUIET_INFO` lines."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(part in message for part in QUIET_INFO)


class GAMDTPCLI(LightningCLI):
    """LightningCLI with the data -> model links of :data:`LINKED` and a default submission writer.

    With ``--ckpt_path`` (a file), each model option takes the checkpoint's or the config's value by its
    kind (:attr:`gamdtp.model.ForecastingModule.OPTION_KINDS`, :func:`gamdtp.checkpoint_io.reconcile_model_options`):
    evaluation options (``eval_agents``, ``keep_proposal_below``, ``submission_yaw``) and ``compile_mamba``
    are the config's; the network's come from the checkpoint (a differing config value is a
    :class:`~gamdtp.model.SettingWarning`), and a checkpoint of another setup (dataset, steps, sizes) is one
    error line before anything runs. Config mistakes (an unknown or misspelt option, a value that is not
    one of the accepted words, a value a module refuses) are one :class:`~gamdtp.cli.UserError` line naming
    the key, with the closest accepted name or value. A run that fails before writing anything leaves no
    log folder behind.
    """

    checkpoint: CheckpointContents | None = None
    """What ``--ckpt_path`` holds (read before the model is built), ``None`` without one."""

    def parse_arguments(self, parser: LightningArgumentParser, args: ArgsType) -> None:
        """Parse, a parse error being one :class:`~gamdtp.cli.UserError` line (with the closest option name
        where one is misspelt)."""
        try:
            super().parse_arguments(parser, args)
        except ParseError as error:
            parsers = [parser, *getattr(self, "_subcommand_parsers", {}).values()]
            names = sorted({action.dest for p in parsers for action in p._actions if "." in action.dest})
            raise UserError(parse_error_message(str(error), names)) from error

    def _parse_ckpt_path(self) -> None:
        """With a checkpoint file, the model options by kind (in place of Lightning's rule, which replaces
        every configured option by the checkpoint's); differing network / training options are warnings,
        a checkpoint of another setup is a :class:`~gamdtp.checkpoint_io.CheckpointMismatchError`."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        ckpt_path = config.get("ckpt_path")
        if not ckpt_path or not Path(ckpt_path).is_file():
            return
        self.checkpoint = CheckpointContents.read(ckpt_path)
        if not self.checkpoint.hparams:
            return
        model = config["model"]
        module_class = _import(model["class_path"])
        init_args = model["init_args"]
        options = {key: init_args[key] for key in init_args.keys()}
        reconciled = reconcile_model_options(self.checkpoint, module_class, options, subcommand)
        for key, value in reconciled.values.items():
            init_args[key] = value
        for message in reconciled.warnings:
            rank_zero_warn(message, category=SettingWarning)

    def before_instantiate_classes(self) -> None:
        """Refuse a data or model option that is not one of its accepted words (one line naming the key, the
        value, the accepted ones and the closest), before any class is built."""
        config = self.config[self.config.subcommand] if self.config.get("subcommand") else self.config
        fix = "; fix it in the config or on the command line"
        if config["data"]["dataset"] not in DATASETS:
            raise UserError(choice_error("data.dataset", config["data"]["dataset"], sorted(DATASETS)) + fix)
        model = config["model"]
        for key, choices in getattr(_import(model["class_path"]), "OPTION_CHOICES", {}).items():
            if key in model["init_args"] and model["init_args"][key] not in choices:
                raise UserError(choice_error(f"model.init_args.{key}", model["init_args"][key], choices) + fix)

    def instantiate_classes(self) -> None:
        """Build the classes; a ``ValueError`` of one of them (an option value it refuses) is one
        :class:`~gamdtp.cli.UserError` line with its message."""
        try:
            super().instantiate_classes()
        except ValueError as error:
            cause = error
            while cause.__cause__ is not None:
                cause = cause.__cause__
            raise UserError(f"{one_line(cause)}; fix it in the config or on the command line") from error

    def _run_subcommand(self, subcommand: str) -> None:
        """Check that the checkpoint fits the model before anything runs; a failed run leaves no log folder
        that holds nothing but its config (see :data:`RUN_FILES`)."""
        if self.checkpoint is not None:
            check_state_dict(self.checkpoint, self.model)
        try:
            super()._run_subcommand(subcommand)
        except BaseException as error:
            self._remove_empty_log_dir()
            self._stop_if_lost_process(error)
            raise

    def _stop_if_lost_process(self, error: BaseException) -> None:
        """A run stopped by the loss of another rank or of a loader worker (see :mod:`gamdtp.preemption`): the ranks
        Lightning started from this process are killed (a hanging one would outlive the job), then one
        :class:`~gamdtp.cli.UserError` line says what happened and where to continue."""
        trainer = self.trainer
        timeout = getattr(trainer.strategy, "_timeout", None)
        where = f"rank {trainer.global_rank} of {trainer.world_size}"
        reason = lost_process_reason(error, where, timeout.total_seconds() if timeout else None)
        if reason is None:
            return
        launcher = trainer.strategy.launcher
        for process in getattr(launcher, "procs", []):  # Lightning's subprocess launcher: the other local ranks
            if process.poll() is None:
                process.send_signal(signal.SIGKILL)
        found = latest_last_checkpoint(trainer.default_root_dir)
        resume = f"continue from {found} with --ckpt_path last" if found else "no checkpoint was written; run it again"
        raise UserError(f"{reason}; the run stops: {resume}", status=LOST_PROCESS_STATUS) from error

    def _remove_empty_log_dir(self) -> None:
        """Remove the logger's run folder (and its then empty parent, ``lightning_logs``) if it holds no file
        but :data:`RUN_FILES`."""
        trainer = self.trainer
        folder = trainer.logger.log_dir if trainer.logger is not None and trainer.is_global_zero else None
        if folder is None or not Path(folder).is_dir():
            return
        folder = Path(folder)
        if any(path.is_file() and path.name not in RUN_FILES for path in folder.rglob("*")):
            return
        shutil.rmtree(folder)
        parent = folder.parent
        if parent != Path(trainer.default_root_dir) and not any(parent.iterdir()):
            parent.rmdir()

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for name in LINKED:
            parser.link_arguments(f"data.{name}", f"model.init_args.{name}", apply_on="parse")
        parser.add_argument(
            "--ensemble",
            type=list[str] | str | None,
            default=None,
            help="validate / test / predict: checkpoints of this config evaluated as one model, their modes "
            "pooled and reduced (gamdtp.ensemble), '[a.ckpt, b.ckpt]'; replaces --ckpt_path",
        )
        parser.add_argument(
            "--ddp_timeout",
            type=PositiveFloat,
            default=DDP_TIMEOUT_S,
            help="multi-device runs: seconds a rank waits for the others in a collective before the job stops with one "
            "line (torch's default is 1800; a rank that dies stops the others at once); a strategy given with its own "
            "timeout keeps it",
        )

    def _use_ensemble(self) -> None:
        """``--ensemble``: the configured model becomes a :class:`gamdtp.ensemble.Ensemble` of those
        checkpoints (validate, test and predict only; in place of ``--ckpt_path``)."""
        config = self.config_init[self.subcommand]
        if not config.get("ensemble"):
            return
        from gamdtp.ensemble import EnsembleError, load_ensemble

        if self.subcommand == "fit":
            raise EnsembleError("--ensemble is for validate, test and predict; fit trains one model")
        if config.get("ckpt_path") is not None:
            raise EnsembleError("--ensemble replaces --ckpt_path: list every checkpoint in --ensemble")
        self.model = load_ensemble(self.model, config["ensemble"])

    def before_fit(self) -> None:
        self._use_ensemble()

    def before_validate(self) -> None:
        self._use_ensemble()

    def before_test(self) -> None:
        self._use_ensemble()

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
        trainer = super()._instantiate_trainer(config, callbacks)
        if getattr(trainer.strategy, "_timeout", None) == default_pg_timeout:  # DDP, FSDP: not set in the config
            trainer.strategy._timeout = timedelta(seconds=self._get(self.config_init, "ddp_timeout"))
        return trainer

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        """Checkpoints load with ``weights_only=True`` only; ``ckpt_path: last`` finds the newest
        ``last.ckpt`` of every earlier run under ``trainer.default_root_dir`` (each run logs into a new
        ``version_N`` folder, the only one Lightning would search). ``predict`` holds no predictions in memory
        (``return_predictions`` defaults to false: the submission writer streams them to disk, and holding them
        would grow with the split)."""
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if "weights_only" in kwargs:
            kwargs["weights_only"] = True
        if subcommand == "predict" and kwargs.get("return_predictions") is None:
            kwargs["return_predictions"] = False
        if kwargs.get("ckpt_path") == "last":
            found = latest_last_checkpoint(self.trainer.default_root_dir)
            if found is not None:
                CheckpointContents.read(found)  # refuses weights that are NaN or inf, naming the file
                kwargs["ckpt_path"] = str(found)
        return kwargs

    def before_predict(self) -> None:
        from gamdtp.submission import SubmissionWriter

        self._use_ensemble()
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


def _import(class_path: str) -> type:
    module_name, _, name = class_path.rpartition(".")
    return getattr(importlib.import_module(module_name), name)


@contextlib.contextmanager
def _quiet_warnings(prefix: str, command: str | None) -> Iterator[None]:
    """Within: Lightning's :data:`QUIET` warnings hidden (and :data:`QUIET_OUTSIDE_FIT` unless ``command`` is
    ``fit``), its :data:`QUIET_INFO` lines dropped, and each :class:`~gamdtp.model.SettingWarning` one line
    on stderr, ``<prefix>: warning: <message>``."""
    info, quiet_info = logging.getLogger("lightning.pytorch.utilities.rank_zero"), _QuietInfo()
    info.addFilter(quiet_info)
    with warnings.catch_warnings():
        for pattern in QUIET if command in (None, "fit") else (*QUIET, *QUIET_OUTSIDE_FIT):
            warnings.filterwarnings("ignore", message=pattern)
        show = warnings.showwarning

        def show_setting(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
            if issubclass(category, SettingWarning):
                print(f"{prefix}: warning: {one_line(message)}", file=sys.stderr)
            else:
                show(message, category, filename, lineno, file, line)

        warnings.showwarning = show_setting
        try:
            yield
        finally:
            info.removeFilter(quiet_info)


def _cli(args: list[str] | None, command: str | None) -> GAMDTPCLI:
    """The CLI, running ``command`` (``None``: build the objects only)."""
    set_parsing_settings(omegaconf_absolute_to_relative_paths=True)
    with _quiet_warnings("gamdtp" if command is None else f"gamdtp {command}", command):
        return GAMDTPCLI(
            ForecastingModule,
            GAMDTPDataModule,
            subclass_mode_model=True,
            parser_kwargs={"parser_mode": "omegaconf+"},
            save_config_kwargs={"overwrite": True},
            trainer_defaults={"default_root_dir": "runs"},
            args=args,
            run=command is not None,
        )


def run(command: str, argv: Sequence[str]) -> GAMDTPCLI:
    """Run one Lightning sub-command (``fit`` ...) with the remaining command-line arguments."""
    args = [command, *argv]
    from_command_line = sys.argv[1:] == args  # `gamdtp <command> ...`: let the CLI read sys.argv itself
    return _cli(None if from_command_line else args, command)


def build(argv: Sequence[str]) -> GAMDTPCLI:
    """The CLI's ``model``, ``datamodule`` and ``trainer`` from config arguments, without running
    anything (notebooks, scripts): ``build(["--config", "configs/av2.yaml", "--data.root", root])``."""
    return _cli(list(argv), None)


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
