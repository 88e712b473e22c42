"""``gamdtp demo``: generate (or take) Argoverse 2 scenes, train a small GAMDTP on CPU, compare it.

With no ``--data.root`` the demo needs no dataset: it writes ``--num-train`` + ``--num-val``
realistic synthetic scenes in the Argoverse 2 raw format (:mod:`datamodules.synthetic`) to
``<output>/data``. With ``--data.root`` it takes the first ``--num-train`` / ``--num-val``
scenarios of the ``train`` / ``val`` folders of a real Argoverse 2 root (``sample`` means
``$GAMDTP_SAMPLE_DATA/av2``), linked into ``<output>/data``. Then, each phase printed with the
elapsed seconds:

1. preprocess both splits through the package's cache (:class:`datamodules.datamodule.GAMDTPDataModule`);
2. train a small :class:`gamdtp.model.GAMDTPModule` on the CPU for ``--time-budget`` seconds
   (Lightning ``max_time``), printing the elapsed time against the budget, the step and the mean
   training loss about every tenth of the budget (:class:`BudgetProgress`);
3. evaluate it and the constant-velocity baseline (:class:`gamdtp.baselines.ConstantVelocity`)
   with the same Lightning ``validate`` loop and :class:`gamdtp.evaluation.Evaluator` (the
   official Argoverse 2 focal-agent metrics, K = 6);
4. print the table (minADE, minFDE, MR, brier-minFDE) and write it to ``<output>/results.json``;
5. with matplotlib installed, draw a few validation scenes with the predicted modes into
   ``<output>/predictions.png``.

The Argoverse 2 reader needs the ``av2`` extra and the plot matplotlib: ``pip install -e '.[av2,viz]'``.
Training uses one CPU thread by default (``--threads``): this small model gains little from more,
and on a machine that is busy with other work extra threads make each step many times slower.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from datamodules._optional import MissingExtraError, require

METRICS: tuple[tuple[str, str], ...] = (
    ("minADE", "minADE"),
    ("minFDE", "minFDE"),
    ("MR", "MR"),
    ("brier_minFDE", "brier-minFDE"),
)
"""(logged name without the ``val_`` prefix, column title) of the table, all at K = 6."""

SAMPLE_DATA_VARIABLE = "GAMDTP_SAMPLE_DATA"
NUM_HISTORICAL_STEPS = 50
NUM_FUTURE_STEPS = 60
NUM_PLOTTED_SCENES = 3


class _Clock:
    """Progress lines with the seconds since the demo started."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def say(self, message: str) -> None:
        print(f"[demo {self.elapsed:7.1f} s] {message}", flush=True)


class BudgetProgress:
    """The training's progress against its time budget, as demo lines (:meth:`as_callback`: for Lightning).

    A line ``training  12.0 / 120 s, 85 steps (epoch 2), loss 3.214`` every ``min(budget / 10, 30 s)``
    (the loss is the mean training loss of the steps since the previous line), and a last one when
    training ends. It replaces Lightning's progress bar, whose epoch count (``Epoch 2/9999``) and
    ``v_num`` say nothing about a run that a time budget stops."""

    def __init__(self, budget_seconds: float, say: Callable[[str], None], max_interval: float = 30.0) -> None:
        self.budget = max(1.0, float(budget_seconds))
        self.interval = min(self.budget / 10, max_interval)
        self.say = say
        self.start = time.perf_counter()
        self.next_line = self.interval
        self.losses: list[float] = []

    def as_callback(self) -> Any:
        """This progress as a ``lightning.pytorch.callbacks.Callback`` instance."""
        from lightning.pytorch.callbacks import Callback

        progress = self

        class _Callback(Callback):
            def on_train_start(self, trainer: Any, pl_module: Any) -> None:
                progress.started()

            def on_train_batch_end(
                self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
            ) -> None:
                progress.step(trainer.global_step, trainer.current_epoch, outputs)

            def on_train_end(self, trainer: Any, pl_module: Any) -> None:
                progress.finished(trainer.global_step, trainer.current_epoch)

        return _Callback()

    def started(self) -> None:
        self.start, self.next_line, self.losses = time.perf_counter(), self.interval, []

    def step(self, global_step: int, epoch: int, outputs: Any) -> None:
        """After a training step: keep its loss, and print a line when the next interval is reached."""
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if isinstance(loss, torch.Tensor) and loss.numel() == 1:
            self.losses.append(float(loss.detach()))
        elapsed = time.perf_counter() - self.start
        if elapsed >= self.next_line:
            self._line(elapsed, global_step, epoch)
            while self.next_line <= elapsed:
                self.next_line += self.interval

    def finished(self, global_step: int, epoch: int) -> None:
        if self.losses:
            self._line(time.perf_counter() - self.start, global_step, epoch)

    def _line(self, elapsed: float, global_step: int, epoch: int) -> None:
        loss = f"loss {sum(self.losses) / len(self.losses):.3f}" if self.losses else "no loss yet"
        self.say(
            f"training {elapsed:5.1f} / {self.budget:g} s, {_plural(global_step, 'step')} (epoch {epoch + 1}), {loss}"
        )
        self.losses = []


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp demo",
        description=(
            "Train a small GAMDTP on CPU for a bounded time and compare it with a constant-velocity "
            "baseline on held-out Argoverse 2 scenes (generated ones by default, no dataset needed)."
        ),
    )
    parser.add_argument(
        "--data.root",
        dest="data_root",
        default=None,
        help="an Argoverse 2 root with train/ and val/ folders (or a folder holding av2/), or 'sample' "
        f"for ${SAMPLE_DATA_VARIABLE}/av2; default: generate synthetic scenes",
    )
    parser.add_argument("--time-budget", type=float, default=120.0, help="training time in seconds (default 120)")
    parser.add_argument("--num-train", type=int, default=64, help="training scenes (default 64)")
    parser.add_argument("--num-val", type=int, default=16, help="held-out evaluation scenes (default 16)")
    parser.add_argument("--output", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated scenes and of training")
    parser.add_argument(
        "--traffic",
        type=float,
        default=0.5,
        help="agents per generated scene, relative to the generator's default (default 0.5)",
    )
    parser.add_argument("--hidden-dim", type=int, default=32, help="GAMDTP hidden size (default 32)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="CPU threads for torch (default 1: the small model gains little from more, and on a busy machine "
        "extra threads make it many times slower; 0 keeps torch's default)",
    )
    return parser


# ------------------------------------------------------------------------------------------
# data


def _real_root(value: str) -> Path:
    """The Argoverse 2 root meant by ``--data.root`` (``sample``, a root, or a folder holding ``av2/``)."""
    if value == "sample":
        base = os.environ.get(SAMPLE_DATA_VARIABLE)
        if not base:
            raise SystemExit(f"gamdtp demo: --data.root sample needs ${SAMPLE_DATA_VARIABLE} (the samples' folder)")
        value = str(Path(base) / "av2")
    root = Path(value).expanduser()
    if not (root / "train").is_dir() and (root / "av2" / "train").is_dir():
        root = root / "av2"
    for split in ("train", "val"):
        if not (root / split).is_dir():
            raise SystemExit(
                f"gamdtp demo: {root / split} does not exist (expected an Argoverse 2 root with train/ and val/)"
            )
    return root


def _link_subset(source: Path, target: Path, count: int) -> int:
    """Link (or copy) the first ``count`` scenario folders of ``source`` into ``target``; returns how many."""
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    scenarios = sorted(p for p in source.iterdir() if p.is_dir() and not p.name.startswith("."))[:count]
    for folder in scenarios:
        try:
            (target / folder.name).symlink_to(folder.resolve(), target_is_directory=True)
        except OSError:  # no symlinks (some Windows setups): copy the two files
            shutil.copytree(folder, target / folder.name)
    return len(scenarios)


def prepare_scenes(args: argparse.Namespace, clock: _Clock) -> tuple[Path, str, dict[str, int]]:
    """Write or link the train / val scenes under ``<output>/data``; returns (root, name, counts)."""
    data_root = args.output / "data"
    counts: dict[str, int] = {}
    if args.data_root is None:
        from datamodules.synthetic import write_synthetic_av2_split

        for stale in (data_root, args.output / "cache"):  # scenes of an earlier run (maybe another version)
            if stale.exists():
                shutil.rmtree(stale)
        for split, count in (("train", args.num_train), ("val", args.num_val)):
            clock.say(f"generating {count} synthetic Argoverse 2 {split} scenes -> {data_root / split}")
            counts[split] = len(
                write_synthetic_av2_split(data_root, split, count, seed=args.seed, traffic=args.traffic)
            )
        return data_root, "synthetic, Argoverse 2 format", counts
    real = _real_root(args.data_root)
    for split, count in (("train", args.num_train), ("val", args.num_val)):
        counts[split] = _link_subset(real / split, data_root / split, count)
        clock.say(f"using {counts[split]} real Argoverse 2 {split} scenes of {real / split}")
        if counts[split] == 0:
            raise SystemExit(f"gamdtp demo: {real / split} holds no scenario folder")
    return data_root, f"Argoverse 2, {real}", counts


# ------------------------------------------------------------------------------------------
# training and evaluation


def _trainer(**options: Any) -> Any:
    from lightning.pytorch import Trainer

    return Trainer(
        accelerator="cpu",
        devices=1,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        **options,
    )


def _metrics(results: list[dict[str, float]]) -> dict[str, float | None]:
    """The table's metrics from Lightning's ``validate`` result (``None``: nothing was evaluated)."""
    values = results[0] if results else {}
    metrics = {name: float(values.get(f"val_{name}", math.nan)) for name, _ in METRICS}
    return {name: value if math.isfinite(value) else None for name, value in metrics.items()}


def _progress_bar() -> list[Any]:
    from lightning.pytorch.callbacks import RichProgressBar

    return [RichProgressBar(leave=True)] if importlib.util.find_spec("rich") else []


def train_and_evaluate(args: argparse.Namespace, data_root: Path, clock: _Clock) -> dict[str, Any]:
    """Preprocess, train GAMDTP for the budget, validate it and the baseline; returns the report."""
    from lightning.pytorch import seed_everything
    from lightning.pytorch.loggers import CSVLogger

    from datamodules.datamodule import GAMDTPDataModule
    from gamdtp.baselines import ConstantVelocity
    from gamdtp.model import GAMDTPModule

    datamodule = GAMDTPDataModule(
        str(data_root),
        "av2",
        train_split="train",
        val_split="val",
        test_split=None,
        cache_dir=str(args.output / "cache"),
        num_historical_steps=NUM_HISTORICAL_STEPS,
        num_future_steps=NUM_FUTURE_STEPS,
        train_batch_size=1,
        val_batch_size=2,
        preprocess_workers=0,
    )
    clock.say(f"preprocessing into the graph cache {args.output / 'cache'}")
    datamodule.prepare_data()
    datamodule.setup("fit")
    sizes = {role: len(datamodule.datasets[role]) for role in ("train", "val")}
    clock.say(f"cached {sizes['train']} train and {sizes['val']} val scenes")

    seed_everything(args.seed, verbose=False)
    model = GAMDTPModule(
        dataset="av2",
        num_historical_steps=NUM_HISTORICAL_STEPS,
        num_future_steps=NUM_FUTURE_STEPS,
        hidden_dim=args.hidden_dim,
        num_heads=2,
        num_rep=1,
        history_window=10,
        prediction_window=10,
        lane_radius=30.0,
        agent_radius=30.0,
        max_num_neighbors=8,
        mamba_kwargs={"d_state": 8, "head_dim": 8, "expand": 2},
        lr=5e-3,
        warmup_epochs=0,
        max_epochs=1000,  # the budget ends training long before: the rate stays near lr
    )
    parameters = sum(p.numel() for p in model.parameters())
    clock.say(
        f"training GAMDTP ({parameters:,} parameters, hidden_dim {args.hidden_dim}) on the CPU for {args.time_budget:g} s"
    )
    trainer = _trainer(
        max_time={"seconds": max(1.0, args.time_budget)},
        max_epochs=10_000,  # the time budget stops training
        limit_val_batches=0,
        logger=CSVLogger(str(args.output), name="logs"),
        log_every_n_steps=1,
        enable_checkpointing=False,
        enable_progress_bar=False,  # BudgetProgress says how far the budget is
        callbacks=[BudgetProgress(args.time_budget, clock.say).as_callback()],
    )
    train_start = time.perf_counter()
    trainer.fit(model, datamodule=datamodule)
    train_seconds = time.perf_counter() - train_start
    checkpoint = args.output / "gamdtp_demo.ckpt"
    trainer.save_checkpoint(checkpoint, weights_only=True)
    clock.say(
        f"trained {_plural(trainer.global_step, 'step')} ({trainer.global_step / max(sizes['train'], 1):.1f} epochs) "
        f"in {train_seconds:.1f} s -> {checkpoint}"
    )

    evaluator = _trainer(logger=False, enable_checkpointing=False, callbacks=_progress_bar())
    rows: dict[str, dict[str, float]] = {}
    for name, module in (("GAMDTP", model), ("ConstantVelocity", ConstantVelocity(dataset="av2"))):
        clock.say(f"evaluating {name} on {_plural(sizes['val'], 'held-out scene')}")
        rows[name] = _metrics(evaluator.validate(module, datamodule=datamodule, verbose=False))
    return {
        "train_scenes": sizes["train"],
        "val_scenes": sizes["val"],
        "train_steps": int(trainer.global_step),
        "train_seconds": round(train_seconds, 1),
        "parameters": parameters,
        "results": rows,
        "model": model,
        "datamodule": datamodule,
    }


# ------------------------------------------------------------------------------------------
# report


def format_table(rows: dict[str, dict[str, float | None]]) -> str:
    """The results as an aligned text table (K = 6, focal agents; ``-`` where nothing was evaluated)."""
    width = max(len(name) for name in rows) + 2
    header = "model".ljust(width) + "".join(f"{title:>14}" for _, title in METRICS)
    lines = [header, "-" * len(header)]
    for name, values in rows.items():
        cells = ("-" if values[key] is None else f"{values[key]:.3f}" for key, _ in METRICS)
        lines.append(name.ljust(width) + "".join(f"{cell:>14}" for cell in cells))
    return "\n".join(lines)


def _plot(model: Any, datamodule: Any, path: Path, clock: _Clock) -> Path | None:
    """Draw a few validation scenes with the model's modes; ``None`` without matplotlib."""
    if importlib.util.find_spec("matplotlib") is None:
        clock.say("matplotlib is not installed: no plot (pip install 'gamdtp[viz]')")
        return None
    import matplotlib

    matplotlib.use("Agg")
    dataset = datamodule.datasets["val"]
    scenes = [dataset[i] for i in range(min(NUM_PLOTTED_SCENES, len(dataset)))]
    model.eval()
    with torch.no_grad():
        predictions = [model.forecast(scene) for scene in scenes]
    if importlib.util.find_spec("gamdtp.viz") is not None:
        from gamdtp.viz import plot_scenarios

        figure = plot_scenarios(scenes, predictions, ncols=len(scenes))
    else:
        figure = _plot_scenes(scenes, predictions)
    figure.savefig(path, dpi=110)
    clock.say(f"plot of {len(scenes)} validation scenes -> {path}")
    return path


def _plot_scenes(scenes: Sequence[Any], predictions: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> Any:
    """A minimal fallback plot (lanes, histories, focal ground truth and modes) when gamdtp.viz is absent."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(scenes), figsize=(5 * len(scenes), 5), squeeze=False)
    for ax, scene, (trajectories, probabilities) in zip(axes[0], scenes, predictions):
        pieces = scene["lane_piece"]
        direction = torch.stack([pieces.heading.cos(), pieces.heading.sin()], dim=-1) * pieces.length[:, None] / 2
        for start, end in zip((pieces.position - direction).tolist(), (pieces.position + direction).tolist()):
            ax.plot([start[0], end[0]], [start[1], end[1]], color="0.75", lw=0.5)
        agent, current = scene["agent"], NUM_HISTORICAL_STEPS - 1
        for n in range(agent.num_nodes):
            seen = agent.visible_mask[n, :NUM_HISTORICAL_STEPS]
            ax.plot(*agent.position[n, :NUM_HISTORICAL_STEPS][seen].T.tolist(), color="tab:blue", lw=0.8)
        focal = int(agent.focal_mask.nonzero()[0])
        future = agent.visible_mask[focal, NUM_HISTORICAL_STEPS:]
        ax.plot(*agent.position[focal, NUM_HISTORICAL_STEPS:][future].T.tolist(), "k--", lw=1.2, label="ground truth")
        top = float(probabilities[focal].max())
        for k in range(trajectories.size(1)):
            alpha = 0.2 + 0.8 * float(probabilities[focal, k]) / top
            ax.plot(*trajectories[focal, k].T.tolist(), color="tab:red", alpha=alpha, lw=1.2)
        centre = agent.position[focal, current].tolist()
        ax.set_xlim(centre[0] - 50, centre[0] + 50)
        ax.set_ylim(centre[1] - 50, centre[1] + 50)
        ax.set_aspect("equal")
        ax.set_title(str(scene.scenario_id)[:8], fontsize=9)
    figure.tight_layout()
    return figure


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The whole demo; returns the report written to ``results.json``."""
    clock = _Clock()
    require("av2.map.map_api", "The demo (it reads its scenes with the Argoverse 2 reader)")
    _quiet_lightning()
    args.output.mkdir(parents=True, exist_ok=True)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    data_root, source, counts = prepare_scenes(args, clock)
    report = train_and_evaluate(args, data_root, clock)
    model, datamodule = report.pop("model"), report.pop("datamodule")
    table = format_table(report["results"])
    print(
        f"\nfocal-agent metrics (K = 6) on {_plural(report['val_scenes'], 'held-out scene')} ({source}), after "
        f"{report['train_seconds']} s ({_plural(report['train_steps'], 'step')}) of CPU training on "
        f"{_plural(report['train_scenes'], 'scene')}:\n\n{table}\n",
        flush=True,
    )
    plot = _plot(model, datamodule, args.output / "predictions.png", clock)
    report.update(
        data=source,
        threads=torch.get_num_threads(),
        scenes=counts,
        seed=args.seed,
        time_budget_seconds=args.time_budget,
        hidden_dim=args.hidden_dim,
        plot=None if plot is None else str(plot),
        total_seconds=round(clock.elapsed, 1),
    )
    results = args.output / "results.json"
    results.write_text(json.dumps(report, indent=2))
    clock.say(f"results -> {results}")
    return report


def _quiet_lightning() -> None:
    """Keep Lightning's hardware / tip lines and two known-harmless warnings out of the demo's output."""
    import lightning.pytorch  # noqa: F401 - it sets its loggers' levels on import; lower them afterwards

    for name in ("lightning.pytorch", "lightning.fabric", "lightning.pytorch.utilities.rank_zero"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*LeafSpec.*")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[2:] if argv is None else argv))
    for name in ("num_train", "num_val"):
        if getattr(args, name) < 1:
            print(f"gamdtp demo: --{name.replace('_', '-')} must be at least 1", file=sys.stderr)
            return 2
    try:
        run(args)
    except MissingExtraError as error:
        print(f"gamdtp demo: {error}", file=sys.stderr)
        return 2
    return 0
