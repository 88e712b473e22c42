"""LightningModules: the shared forecasting base, and GAMDTP itself.

:class:`ForecastingModule` owns everything a predictor shares with every other one (validation and
test metrics through :class:`gamdtp.evaluation.Evaluator`, ``predict_step`` returning world-frame
:class:`gamdtp.prediction.Predictions` for the submission writers). A predictor only implements
:meth:`ForecastingModule.forecast`: ``K`` trajectories from the current step for every agent.
:class:`GAMDTPModule` adds the network, the loss and the optimiser.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, ClassVar, get_args

import torch
from lightning.pytorch import LightningModule
from lightning.pytorch.callbacks import ModelCheckpoint, Timer
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor, nn
from torch_geometric.data import HeteroData
from typing_extensions import Self

from datamodules.graph import node_scenes
from gamdtp.benchmarks import BENCHMARKS, benchmark
from gamdtp.budget import CPUTimeBudget
from gamdtp.checkpoint_format import current_format_source, migrate_checkpoint, stamp_checkpoint
from gamdtp.cli import UserError
from gamdtp.compile import compile_mamba_layers
from gamdtp.evaluation import EVAL_AGENTS, Evaluator
from gamdtp.layers.gam import FUSIONS, Residual
from gamdtp.losses import GAMDTPLoss
from gamdtp.modules.edges import ORDERS
from gamdtp.network import GAMDTP, GAMDTPConfig
from gamdtp.optim import cosine_decay, parameter_groups, warmup_cosine, warmup_cosine_over_time
from gamdtp.prediction import Predictions, predictions_at_step
from gamdtp.yaw import YAW_RULES

LOSS_AGENTS = ("all", "scored")
SCHEDULE_INTERVALS = ("epoch", "step", "time")

DATA, NETWORK, TRAINING, EVALUATION, RUNTIME = "data", "network", "training", "evaluation", "runtime"
"""The kinds of a module argument (:attr:`ForecastingModule.OPTION_KINDS`), which say whose value a run
with ``--ckpt_path`` uses where the checkpoint's hyper-parameters and the config (or the command line)
differ:

* ``"data"``: linked from the data section (dataset, observed and future steps); the two must agree, a
  checkpoint of another setup is an error;
* ``"network"``: shapes the network or what its weights compute (sizes, radii, windows, Mamba orders):
  the checkpoint's value, a differing config value is a warning;
* ``"training"``: the loss, the optimiser and its schedule, read by ``fit`` only: the checkpoint's value
  (a resumed ``fit`` continues the checkpoint's training; a differing config value is a warning there);
* ``"evaluation"``: how a trained model is evaluated or submitted (the scored agents, the yaw rule, the
  proposal fallback): the config's value, recorded in the run's ``hparams.yaml``;
* ``"runtime"``: how the module runs, never what it computes (``compile_mamba``): the config's value.
"""
FROM_CONFIG = frozenset({EVALUATION, RUNTIME})
"""The kinds whose value comes from the config even with a checkpoint."""


class ModuleConfigError(ValueError):
    """A module option that cannot work with the trainer's settings; the message names both and the fix."""


class SettingWarning(UserWarning):
    """A setting that is not used as given, or that works against another one; the message names the
    keys, their values and the value used (``gamdtp`` prints it as one ``warning:`` line)."""


class NonFiniteStepWarning(SettingWarning):
    """A training step skipped because its loss or a gradient is NaN or inf; the message names the step, what was
    not finite and the scenarios of the batch (a :class:`SettingWarning`, so ``gamdtp`` prints it as one line)."""


class TrainingDivergedError(UserError):
    """``max_nonfinite_steps`` optimiser steps in a row were skipped: the run stops (exit status 1) with one line
    naming the steps and the last checkpoint written before."""

    def __init__(self, message: str) -> None:
        super().__init__(message, status=1)


def num_scenarios(data: HeteroData) -> int:
    return int(getattr(data, "num_graphs", 1) or 1)


def scenario_ids(data: HeteroData) -> list[str]:
    """The ``scenario_id`` of every scene of a batch (``[B]``; empty where the batch has none)."""
    ids = getattr(data, "scenario_id", None)
    if ids is None:
        return []
    return [str(value) for value in (ids if isinstance(ids, (list, tuple)) else [ids])]


class ForecastingModule(LightningModule):
    """Base of every predictor: evaluation, prediction output, logging.

    Args:
        dataset: ``"av2"``, ``"argoverse1"`` or ``"interaction"``: picks the metrics and the agents
            that are scored and submitted.
        num_historical_steps, num_future_steps: ``H`` and ``F`` (linked from the data config).
        submission_yaw: the yaw rule (:data:`gamdtp.yaw.YAW_RULES`, ``"smoothed"`` or ``"diff"``) of the
            predictions (the ``psi_rad`` of INTERACTION files) and of the boxes of the collision metrics.
        eval_agents: which scored agents the metrics read, ``"current"`` (visible at the current step)
            or ``"fully_visible"`` (HPNet's INTERACTION validation rule); see
            :data:`gamdtp.evaluation.EVAL_AGENTS`.

    When the data module gives validation or test several named parts (``data.parts``), every part
    is also evaluated on its own: ``val_<part>_<metric>`` next to ``val_<metric>`` over all parts.

    :attr:`OPTION_KINDS` classifies every argument (see :data:`DATA` ...: whose value a run from a
    checkpoint uses); a subclass adds its own (an argument left out counts as ``"network"``).
    :attr:`OPTION_CHOICES` lists the accepted values of the arguments that take one of a few words.
    """

    OPTION_KINDS: ClassVar[dict[str, str]] = {
        "dataset": DATA,
        "num_historical_steps": DATA,
        "num_future_steps": DATA,
        "submission_yaw": EVALUATION,
        "eval_agents": EVALUATION,
    }
    OPTION_CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "dataset": tuple(BENCHMARKS),
        "submission_yaw": YAW_RULES,
        "eval_agents": EVAL_AGENTS,
    }

    @classmethod
    def option_kind(cls, name: str) -> str:
        """The kind of argument ``name`` (:data:`DATA` ...); ``"network"`` for one the class does not list."""
        return cls.OPTION_KINDS.get(name, NETWORK)

    # --- checkpoints (their format: gamdtp.checkpoint_format) ----------------------------------
    @classmethod
    def load_from_checkpoint(  # type: ignore[override]
        cls,
        checkpoint_path: str | os.PathLike[str] | IO[bytes],
        map_location: Any = None,
        hparams_file: str | os.PathLike[str] | None = None,
        strict: bool | None = None,
        weights_only: bool | None = None,
        **kwargs: Any,
    ) -> Self:
        """Lightning's ``load_from_checkpoint``, the checkpoint migrated to the current format first
        (:mod:`gamdtp.checkpoint_format`; its options before the module is built from them). A checkpoint of a
        newer or unknown format is one :class:`~gamdtp.checkpoint_format.CheckpointFormatError` line."""
        source = current_format_source(checkpoint_path, weights_only is not False)
        return super().load_from_checkpoint(
            source,
            map_location=map_location,
            hparams_file=hparams_file,
            strict=strict,
            weights_only=weights_only,
            **kwargs,
        )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the checkpoint's format (``gamdtp_format``) and the gamdtp version that writes it; a subclass
        that overrides this calls it."""
        stamp_checkpoint(checkpoint)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Migrate ``checkpoint`` to the current format before its weights are loaded (the trainer's restore,
        ``load_from_checkpoint``), or refuse one of a newer or unknown format; a subclass that overrides this
        calls it."""
        migrate_checkpoint(checkpoint, getattr(self._trainer, "ckpt_path", None) or "being loaded")

    def __init__(
        self,
        dataset: str = "av2",
        num_historical_steps: int = 50,
        num_future_steps: int = 60,
        submission_yaw: str = "smoothed",
        eval_agents: str = "current",
    ) -> None:
        super().__init__()
        if dataset not in BENCHMARKS:
            raise ValueError(f"dataset must be one of {tuple(BENCHMARKS)}, got {dataset!r}")
        self.dataset = dataset
        self.num_historical_steps = num_historical_steps
        self.num_future_steps = num_future_steps
        self.submission_yaw = submission_yaw
        self.eval_agents = eval_agents
        self.val_metrics = Evaluator(dataset, "val", eval_agents, submission_yaw)
        self.test_metrics = Evaluator(dataset, "test", eval_agents, submission_yaw)
        self.part_metrics = nn.ModuleDict()  # "<stage>_<part>" -> Evaluator, built in setup()
        self._parts: dict[str, list[str]] = {}

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        """``(trajectories [N, K, F, 2], probabilities [N, K])`` from the current step, origin frame."""
        raise NotImplementedError

    # --- evaluation ---------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """One :class:`Evaluator` per named validation / test part of the data module."""
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None or not hasattr(datamodule, "part_names"):
            return
        for role in ("val", "test"):
            names = datamodule.part_names(role)
            if not names or names == [None]:
                continue
            self._parts[role] = names
            for name in names:
                key = f"{role}_{name}"
                if key not in self.part_metrics:
                    evaluator = Evaluator(self.dataset, key, self.eval_agents, self.submission_yaw)
                    self.part_metrics[key] = evaluator.to(self.device)

    def _evaluate(self, data: HeteroData, role: str, dataloader_idx: int) -> None:
        evaluator = self.val_metrics if role == "val" else self.test_metrics
        trajectories, probabilities = self.forecast(data)
        if role not in self._parts:
            count = evaluator.update(data, trajectories, probabilities)
            if count:
                self.log_dict(evaluator.metrics, on_step=False, on_epoch=True, batch_size=count)
            return
        evaluator.update(data, trajectories, probabilities)  # all parts together, logged at the epoch end
        self.part_metrics[f"{role}_{self._parts[role][dataloader_idx]}"].update(data, trajectories, probabilities)

    def _log_parts(self, role: str) -> None:
        """Log and reset the all-parts and per-part metrics of a multi-part stage (epoch end)."""
        if role not in self._parts:
            return
        evaluators = [self.val_metrics if role == "val" else self.test_metrics]
        evaluators += [self.part_metrics[f"{role}_{name}"] for name in self._parts[role]]
        for evaluator in evaluators:
            if evaluator.num_updates or self.trainer.world_size > 1:  # (every rank joins the sync)
                self.log_dict(evaluator.compute(), add_dataloader_idx=False)
            evaluator.reset()

    def validation_step(self, data: HeteroData, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._evaluate(data, "val", dataloader_idx)

    def test_step(self, data: HeteroData, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._evaluate(data, "test", dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self._log_parts("val")

    def on_test_epoch_end(self) -> None:
        self._log_parts("test")

    # --- prediction ---------------------------------------------------------------------------
    def submitted_agents(self, data: HeteroData) -> Tensor:
        """``[N]`` bool: agents written to the leaderboard file (visible at the current step):
        AV1 the focal agent; AV2 the scored and focal agents; INTERACTION every ``track_to_predict``
        agent, the ego included."""
        agent = data["agent"]
        current = agent.visible_mask[:, self.num_historical_steps - 1]  # [N]
        submitted = torch.zeros_like(current)
        for mask in benchmark(self.dataset).submitted_agents:
            submitted = submitted | agent[mask]
        return submitted & current

    def predict_step(self, data: HeteroData, batch_idx: int = 0, dataloader_idx: int = 0) -> Predictions:
        trajectories, probabilities = self.forecast(data)
        return self.to_predictions(data, trajectories, probabilities, self.submitted_agents(data))

    def to_predictions(
        self, data: HeteroData, trajectories: Tensor, probabilities: Tensor, agent_mask: Tensor
    ) -> Predictions:
        """World-frame :class:`Predictions` of the agents in ``agent_mask [N]`` (see
        :func:`gamdtp.prediction.predictions_at_step`), with this module's submission yaw."""
        return predictions_at_step(
            data,
            trajectories,
            probabilities,
            agent_mask,
            self.num_historical_steps - 1,
            self.submission_yaw,
            self.dataset,
        )


class GAMDTPModule(ForecastingModule):
    """GAMDTP trained with eq. 10-15 (see :mod:`gamdtp.losses`), AdamW and warm-up + cosine.

    ``**network``: the fields of :class:`gamdtp.network.GAMDTPConfig` (``hidden_dim``, ``num_rep``,
    ``fusion``, ``agent_order``, ...), given flat like the module's own arguments (in a config file
    ``model.init_args.hidden_dim``; the CLI reads their names, types and defaults from the dataclass, so
    a new network hyper-parameter is one new field there). ``joint`` defaults to
    ``True`` for INTERACTION (one winner-takes-all mode per scene). ``keep_proposal_below``: at
    inference, keep the proposal of a mode whose predicted quality score is below this value
    (``None``: always the refinement). ``warmup_epochs`` / ``max_epochs`` shape the warm-up +
    cosine schedule; ``max_epochs=None`` (the default) takes the trainer's length (``trainer.max_epochs``,
    or ``max_steps``), so the learning rate reaches 0 when training ends; a ``max_epochs`` that differs
    from the trainer's is a :class:`SettingWarning` at the start of ``fit`` (unless a time limit ends the
    run: then the trainer's epochs are only a cap). ``schedule_interval="epoch"`` steps it once per epoch
    (HPNet), ``"step"`` once per optimiser step, with the two lengths converted to steps (fractions of
    an epoch allowed), which suits short runs of a few long epochs. ``"time"`` spreads the schedule over
    the training budget, a :class:`gamdtp.budget.CPUTimeBudget` callback or else the trainer's
    ``max_time`` (the factor is read at the elapsed share of the budget at every step, the warm-up is the
    first ``warmup_epochs / max_epochs`` of it, so ``"time"`` needs ``max_epochs``), so that
    configurations of different speeds compared under one budget each end their schedule exactly when
    their budget ends.

    ``loss_agents``: the agents the losses supervise, ``"all"`` (every agent with a future, pedestrians
    and cyclists included) or ``"scored"`` (HPNet: only the agents the benchmark scores, on
    INTERACTION the cars, whose joint winner-takes-all mode is then chosen over the cars alone).

    ``compile_mamba``: ``torch.compile`` the network's Mamba2 layers (inductor, dynamic shapes; see
    :mod:`gamdtp.compile`) when the trainer sets the model up: faster steps after minutes of warm-up,
    so for long trainings; off by default (the 30-minute CPU recipes would spend their budget compiling).

    ``score_target_max`` clips the quality-score target of eq. 9. Read literally (Algorithm 1), the
    target is ``|d_p - d_r| / epsilon`` for every agent whose refinement error is the running
    maximum (always the first agent of a step), i.e. up to ``1e6`` times the error change: such
    entries then dominate the score loss and its logged value. The default clip at 1 keeps the
    paper's ratio where it is a ratio and bounds the rest; ``None`` restores the literal target.

    ``max_nonfinite_steps``: an optimiser step whose loss or gradients are NaN or inf (too large a learning rate,
    a scene that produces inf) is skipped, the weights unchanged, with one :class:`NonFiniteStepWarning` line naming
    the step and the batch's scenarios (``train_skipped_steps`` counts them); after this many in a row the run
    stops with :class:`TrainingDivergedError`, naming the last checkpoint written (``None``: never stop).

    Every argument, the network's included, is classified in :attr:`OPTION_KINDS`
    (``tests/test_user_settings.py`` checks that none is missing).
    """

    OPTION_KINDS: ClassVar[dict[str, str]] = {
        **ForecastingModule.OPTION_KINDS,
        "joint": TRAINING,
        "score_weight": TRAINING,
        "score_target_max": TRAINING,
        "huber_beta": TRAINING,
        "keep_proposal_below": EVALUATION,
        "loss_agents": TRAINING,
        "lr": TRAINING,
        "weight_decay": TRAINING,
        "warmup_epochs": TRAINING,
        "max_epochs": TRAINING,
        "schedule_interval": TRAINING,
        "max_nonfinite_steps": TRAINING,
        "compile_mamba": RUNTIME,
        # GAMDTPConfig's fields
        "hidden_dim": NETWORK,
        "num_heads": NETWORK,
        "num_modes": NETWORK,
        "num_rep": NETWORK,
        "fusion": NETWORK,
        "use_score": NETWORK,
        "num_mamba_layers": NETWORK,
        "dropout": TRAINING,
        "lane_radius": NETWORK,
        "agent_radius": NETWORK,
        "history_window": NETWORK,
        "prediction_window": NETWORK,
        "lane_hops": NETWORK,
        "max_num_neighbors": NETWORK,
        "mamba_kwargs": NETWORK,
        "gam_residual": NETWORK,
        "mode_anchor_std": NETWORK,
        "agent_order": NETWORK,
        "mode_order": NETWORK,
    }
    OPTION_CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        **ForecastingModule.OPTION_CHOICES,
        "loss_agents": LOSS_AGENTS,
        "schedule_interval": SCHEDULE_INTERVALS,
        "fusion": FUSIONS,
        "gam_residual": get_args(Residual),
        "agent_order": ORDERS,
        "mode_order": ORDERS,
    }

    def __init__(
        self,
        dataset: str = "av2",
        num_historical_steps: int = 50,
        num_future_steps: int = 60,
        joint: bool | None = None,
        score_weight: float = 0.01,
        score_target_max: float | None = 1.0,
        huber_beta: float = 1.0,
        keep_proposal_below: float | None = None,
        loss_agents: str = "all",
        eval_agents: str = "current",
        lr: float = 3e-4,
        weight_decay: float = 1e-4,
        warmup_epochs: float = 4,
        max_epochs: float | None = None,
        schedule_interval: str = "epoch",
        submission_yaw: str = "smoothed",
        compile_mamba: bool = False,
        max_nonfinite_steps: int | None = 5,
        **network: Any,
    ) -> None:
        super().__init__(dataset, num_historical_steps, num_future_steps, submission_yaw, eval_agents)
        if loss_agents not in LOSS_AGENTS:
            raise ValueError(f"loss_agents must be one of {LOSS_AGENTS}, not {loss_agents!r}")
        if schedule_interval not in SCHEDULE_INTERVALS:
            raise ValueError(f"schedule_interval must be one of {SCHEDULE_INTERVALS}, not {schedule_interval!r}")
        if max_epochs is not None and not max_epochs > 0:
            raise ValueError(f"max_epochs must be None (the trainer's) or > 0, got {max_epochs}")
        if max_nonfinite_steps is not None and not (isinstance(max_nonfinite_steps, int) and max_nonfinite_steps >= 1):
            raise ValueError(f"max_nonfinite_steps must be None (never stop) or >= 1, got {max_nonfinite_steps!r}")
        self.save_hyperparameters()
        self.net = GAMDTP(
            GAMDTPConfig(num_historical_steps=num_historical_steps, num_future_steps=num_future_steps, **network)
        )
        self.loss = GAMDTPLoss(
            joint=benchmark(dataset).joint if joint is None else joint,
            score_weight=score_weight,
            beta=huber_beta,
            score_target_max=score_target_max,
        )
        self._window_losses: list[float] = []  # the non-finite losses since the last optimiser step
        self._window_scenarios: list[str] = []  # the scenarios of the batches since the last optimiser step
        self._skipped_in_a_row: list[int] = []  # the steps of the current run of skipped steps
        self._skipped_steps = 0  # skipped optimiser steps of this process

    def configure_model(self) -> None:
        """With ``compile_mamba``, ``torch.compile`` every Mamba2 layer once (:mod:`gamdtp.compile`)."""
        if self.hparams.compile_mamba and not getattr(self, "_mamba_compiled", False):
            compile_mamba_layers(self.net)
            self._mamba_compiled = True

    def forward(self, data: HeteroData):  # noqa: ANN201 - GAMDTPOutput
        return self.net(data)

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        output = self.net(data)
        current = self.num_historical_steps - 1
        trajectories = output.trajectories(self.hparams.keep_proposal_below)[:, current]  # [N, K, F, 2]
        return trajectories, torch.softmax(output.logits[:, current], dim=-1)

    def training_step(self, data: HeteroData, batch_idx: int) -> Tensor:
        output = self.net(data)
        agent = data["agent"]
        supervised = agent.predict_mask  # [N, H]
        if self.hparams.loss_agents == "scored":
            supervised = supervised & agent.scored_mask.unsqueeze(-1)
        terms = self.loss(output, agent.target, agent.target_mask, supervised, node_scenes(agent))
        self._window_scenarios += scenario_ids(data)
        if not torch.isfinite(terms.total):  # skipped in on_before_optimizer_step; kept out of the epoch means
            self._window_losses.append(float(terms.total.detach()))
        else:
            self.log_dict(
                {f"train_{name}": value for name, value in terms.as_dict().items() if name != "loss"},
                on_step=True,
                on_epoch=True,
                prog_bar=False,
                batch_size=num_scenarios(data),
            )
        self.log("train_loss", terms.total, prog_bar=True, on_step=True, on_epoch=False, batch_size=num_scenarios(data))
        return terms.total

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """Skip an optimiser step whose loss (of any batch it accumulates) or gradients are not finite.

        Every parameter's ``.grad`` is set to ``None``, so AdamW leaves the weights, their moments and the weight
        decay untouched (the step still counts towards ``max_steps`` and the schedule). The step is logged (a
        :class:`NonFiniteStepWarning` naming it and the batch's scenarios; ``train_skipped_steps`` counts them), and
        after ``max_nonfinite_steps`` skipped steps in a row :class:`TrainingDivergedError` stops the run. Under a
        fp16 ``GradScaler`` only the loss is checked: the scaler skips steps with non-finite gradients itself.
        """
        losses, scenarios = self._window_losses, self._window_scenarios
        self._window_losses, self._window_scenarios = [], []
        parameters = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        check_gradients = bool(parameters) and getattr(self.trainer.precision_plugin, "scaler", None) is None
        gradients_finite = not check_gradients or bool(
            torch.isfinite(torch.nn.utils.get_total_norm([p.grad for p in parameters], norm_type=math.inf))
        )
        finite = gradients_finite and not losses
        if self.trainer.world_size > 1:  # the loss may differ between ranks: skip on every rank or on none
            finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        if finite:
            self._skipped_in_a_row = []
        else:
            self._skip(parameters, losses, scenarios)
        self.log("train_skipped_steps", float(self._skipped_steps), on_step=True, on_epoch=False, batch_size=1)

    def _skip(self, parameters: list[nn.Parameter], losses: list[float], scenarios: list[str]) -> None:
        """Drop the gradients of a non-finite step, warn, and stop after ``max_nonfinite_steps`` in a row."""
        step = self.trainer.global_step
        bad = sum(int(p.grad.numel() - torch.isfinite(p.grad).sum()) for p in parameters)
        for parameter in parameters:
            parameter.grad = None
        self._skipped_steps += 1
        self._skipped_in_a_row.append(step)
        found = [f"the loss is {', '.join(f'{value:g}' for value in losses)}"] if losses else []
        if bad:
            found.append(f"{bad} of the gradients' {sum(p.numel() for p in parameters)} values are NaN or inf")
        if not found:
            found.append("the loss or the gradients are not finite on another process")
        rank_zero_warn(
            f"training step {step} skipped, the weights are unchanged: {' and '.join(found)} (scenarios "
            f"{', '.join(scenarios) or 'unnamed'}; {len(self._skipped_in_a_row)} skipped in a row, "
            f"{self._skipped_steps} in this run)",
            category=NonFiniteStepWarning,
        )
        limit = self.hparams.max_nonfinite_steps
        if limit is not None and len(self._skipped_in_a_row) >= limit:
            first, last = self._skipped_in_a_row[0], self._skipped_in_a_row[-1]
            steps = f"step {first}" if first == last else f"{limit} steps in a row ({first}-{last})"
            raise TrainingDivergedError(
                f"training diverged: the loss or the gradients were not finite at {steps}, "
                f"model.init_args.max_nonfinite_steps={limit}; the skipped steps left the weights unchanged; "
                f"{self._last_checkpoint()}; lower model.init_args.lr (now {self.hparams.lr:g}), or look at the "
                "scenarios the warnings name"
            )

    def _last_checkpoint(self) -> str:
        """Which checkpoint to continue from: the newest file the run's ``ModelCheckpoint`` callbacks wrote (their
        writes of weights that are not finite are refused, see :class:`gamdtp.checkpoint_io.AtomicCheckpointIO`)."""
        callbacks = [c for c in self.trainer.checkpoint_callbacks if isinstance(c, ModelCheckpoint)]
        names = {name for c in callbacks for name in (c.last_model_path, c.best_model_path, *c.best_k_models) if name}
        files = [Path(name) for name in names if Path(name).is_file()]
        newest = max(files, key=lambda path: path.stat().st_mtime_ns, default=None)
        return f"the last good checkpoint is {newest}" if newest is not None else "no checkpoint was written yet"

    def configure_optimizers(self) -> dict[str, Any]:
        groups = parameter_groups(self, self.hparams.weight_decay)
        optimizer = torch.optim.AdamW(groups, lr=self.hparams.lr)
        interval = self.hparams.schedule_interval
        if interval == "time":
            if self.hparams.max_epochs is None:
                raise ModuleConfigError(
                    "model.schedule_interval='time' takes its warm-up as warmup_epochs / max_epochs of the budget: set "
                    "model.max_epochs (the epochs the budget holds)"
                )
            warmup_fraction = self.hparams.warmup_epochs / self.hparams.max_epochs
            scheduler = warmup_cosine_over_time(optimizer, self._budget_fraction(), warmup_fraction)
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
        per_epoch = self._steps_per_epoch() if interval == "step" else 1
        warmup = round(self.hparams.warmup_epochs * per_epoch)
        scheduler = warmup_cosine(optimizer, warmup, self._schedule_steps(interval, per_epoch))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": interval}}

    def _schedule_steps(self, interval: str, per_epoch: int) -> int:
        """The schedule's length in scheduler steps (epochs, or optimiser steps): ``max_epochs`` epochs, by
        default the trainer's length."""
        if self.hparams.max_epochs is not None:
            return max(1, round(self.hparams.max_epochs * per_epoch))
        length = self._trainer_steps(interval, per_epoch)
        if math.isinf(length):
            raise ModuleConfigError(
                "the learning-rate schedule follows the trainer's length, and the trainer sets none: set "
                "trainer.max_epochs (or trainer.max_steps, or model.max_epochs)"
            )
        return max(1, int(length))

    def _trainer_steps(self, interval: str, per_epoch: int) -> float:
        """The trainer's training length in scheduler steps (``inf`` when it sets none)."""
        trainer = self.trainer
        if interval == "epoch" and trainer.max_steps == -1:
            return math.inf if trainer.max_epochs in (None, -1) else float(trainer.max_epochs)
        steps = float(trainer.estimated_stepping_batches)  # max_steps, or max_epochs times the epoch's steps
        if interval == "step":
            return steps
        return math.ceil(steps / self._steps_per_epoch())

    def on_fit_start(self) -> None:
        """Warn (:class:`SettingWarning`) where the schedule's length and the trainer's disagree."""
        interval = self.hparams.schedule_interval
        if interval == "time":
            return
        if self._time_limited():
            if self.hparams.max_epochs is None:
                rank_zero_warn(
                    f"model.max_epochs is unset, so the learning-rate schedule follows the trainer's length "
                    f"(trainer.max_epochs={self.trainer.max_epochs}, max_steps={self.trainer.max_steps}), but a time "
                    "limit (trainer.max_time or a CPUTimeBudget) can end the run first, before the rate decays; set "
                    "model.max_epochs to the epochs the time holds, or model.schedule_interval: time",
                    category=SettingWarning,
                )
            return
        per_epoch = self._steps_per_epoch() if interval == "step" else 1
        trainer = self._trainer_steps(interval, per_epoch)
        schedule = self._schedule_steps(interval, per_epoch)
        if math.isinf(trainer) or schedule == trainer:
            return
        epochs, trainer_epochs = schedule / per_epoch, trainer / per_epoch
        if schedule < trainer:
            effect = f"the learning rate is 0 after epoch {epochs:g} of {trainer_epochs:g}"
        else:
            warmup = round(self.hparams.warmup_epochs * per_epoch)
            factor = cosine_decay((trainer - warmup) / max(1, schedule - warmup))
            effect = f"the learning rate ends at {factor:.2g} of lr instead of decaying to 0"
        rank_zero_warn(
            f"model.max_epochs={self.hparams.max_epochs:g} sets a learning-rate schedule of {epochs:g} epochs, but the "
            f"trainer trains {trainer_epochs:g} (trainer.max_epochs / max_steps): {effect}; leave model.max_epochs "
            "unset (null) to follow the trainer",
            category=SettingWarning,
        )

    def _time_limited(self) -> bool:
        """Whether a time limit (``trainer.max_time``, a :class:`gamdtp.budget.CPUTimeBudget`) can end the run."""
        callbacks = self.trainer.callbacks
        return any(isinstance(c, CPUTimeBudget) for c in callbacks) or any(
            isinstance(c, Timer) and c.time_remaining() is not None for c in callbacks
        )

    def _budget_fraction(self) -> Callable[[], float]:
        """The elapsed share of the training budget: the shortest :class:`gamdtp.budget.CPUTimeBudget`
        callback's CPU time, else the trainer's ``max_time`` (Lightning's :class:`Timer`). Both store their state in
        checkpoints, so a resumed run continues the schedule where it stopped."""
        budgets = [c for c in self.trainer.callbacks if isinstance(c, CPUTimeBudget)]
        if budgets:
            return min(budgets, key=lambda budget: budget.duration).fraction  # the one that ends the run
        timers = [c for c in self.trainer.callbacks if isinstance(c, Timer) and c.time_remaining() is not None]
        if not timers:
            raise ModuleConfigError(
                "model.schedule_interval='time' needs a budget: set trainer.max_time or add a "
                "gamdtp.budget.CPUTimeBudget callback"
            )
        timer = timers[0]
        duration = timer.time_elapsed() + timer.time_remaining()  # the budget, in seconds
        return lambda: timer.time_elapsed() / duration

    def _steps_per_epoch(self) -> int:
        """Optimiser steps per training epoch (reading it sets up the training loader)."""
        trainer = self.trainer
        _ = trainer.estimated_stepping_batches  # sets up the training data, unless max_steps alone is the length
        if math.isinf(trainer.num_training_batches):
            trainer.fit_loop.setup_data()  # what estimated_stepping_batches does otherwise
        if math.isinf(trainer.num_training_batches):
            raise ModuleConfigError(
                "the learning-rate schedule counts epochs, and the training data has no length: set "
                "model.schedule_interval: time (with a budget), or a training split of known size"
            )
        return max(1, math.ceil(trainer.num_training_batches / trainer.accumulate_grad_batches))
