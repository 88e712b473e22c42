"""Train configurations x seeds under one time budget and tabulate mean +- standard deviation.

Every run is ``gamdtp fit`` in its own process with ``OMP_NUM_THREADS=1``, ``--parallel`` at a time,
the same budget of **CPU time** for all (:class:`gamdtp.budget.CPUTimeBudget` in place of the
recipe's wall-clock ``max_time`` and budget callbacks, written to the run's ``budget.yaml``: one thread's CPU time is the compute a run received, so runs made
while the machine is busy get the same compute as runs made on a quiet one, they just take longer),
and ``model.schedule_interval: time``: each run's warm-up + cosine schedule is spread over its own
budget (the learning rate reaches 0 when the budget ends, whatever the configuration's step rate),
so a faster configuration makes more steps, not steps at learning rate 0. Each run logs to a CSV file; from it the runner reads, for every validation metric,
the value at the **end** of the run (the last validation, no checkpoint selection) and at the **best**
validation of the monitored metric (the checkpoint ``ModelCheckpoint`` keeps, chosen on those same
validation cases). ``--at-steps N ...`` adds, per variant, the monitored metric at the last validation
at or before each step count ``N`` (read from the CSV logs): the same runs compared at equal numbers of
optimiser steps instead of equal compute, which separates what a step learns from how fast a
configuration makes steps. Finished runs are kept (``result.json`` per run), so the command can be re-run to
add seeds or variants, and ``--table-only`` re-prints the table.

A plan is a YAML file::

    recipe: configs/interaction_ep0_cpu.yaml
    cpu_time: "00:00:30:00"
    seeds: [0, 1, 2]
    monitor: val_minJointFDE
    variants:
      hpnet: {configs: [configs/ablation/hpnet.yaml]}
      gamdtp: {}
      gamdtp_reverse: {args: [--model.init_args.agent_order, reverse]}

Usage::

    python benchmarks/compare.py plan.yaml --root $D --cache-dir /tmp/cache --out runs/compare/ep0
    python benchmarks/compare.py plan.yaml --out runs/compare/ep0 --table-only
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

DEFAULT_COLUMNS = ("minJointADE", "minJointFDE", "minJointMR", "CCR")


@dataclass(frozen=True)
class Run:
    variant: str
    seed: int
    command: list[str]
    folder: Path

    @property
    def result_file(self) -> Path:
        return self.folder / "result.json"


def load_plan(path: Path) -> dict[str, Any]:
    plan = yaml.safe_load(path.read_text())
    missing = {"recipe", "variants"} - set(plan or {})
    if missing:
        raise SystemExit(f"{path}: the plan needs {sorted(missing)}")
    plan.setdefault("cpu_time", "00:00:30:00")
    plan.setdefault("seeds", [0, 1, 2])
    plan.setdefault("monitor", "val_minJointFDE")
    return plan


def budget_overlay(recipe: str, cpu_time: str, folder: Path) -> dict[str, Any]:
    """The per-run config layered last: the recipe's callbacks with its budget callbacks replaced by one
    :class:`gamdtp.budget.CPUTimeBudget` of ``cpu_time``, no wall-clock ``max_time``, a CSV logger in
    ``folder`` (a list in a later config replaces the earlier list, so the callbacks are written out)."""
    trainer = (yaml.safe_load(Path(recipe).read_text()) or {}).get("trainer", {})
    budget = {"class_path": "gamdtp.budget.CPUTimeBudget", "init_args": {"duration": cpu_time}}
    callbacks: list[dict[str, Any]] = []
    for callback in trainer.get("callbacks") or []:  # the recipe's order kept (jsonargparse merges lists by position)
        if str(callback.get("class_path", "")).rpartition(".")[2] not in ("CPUTimeBudget", "Timer"):
            callbacks.append(callback)
        elif budget not in callbacks:
            callbacks.append(budget)
    if budget not in callbacks:
        callbacks.append(budget)
    return {
        "trainer": {
            "max_time": None,
            "callbacks": callbacks,
            "default_root_dir": str(folder),
            "enable_progress_bar": False,
            "logger": {
                "class_path": "lightning.pytorch.loggers.CSVLogger",
                "init_args": {"save_dir": str(folder), "name": "csv"},
            },
        },
        "model": {"init_args": {"schedule_interval": "time"}},
    }


def plan_runs(plan: dict[str, Any], out: Path, root: str | None, cache_dir: str | None) -> list[Run]:
    """One :class:`Run` per (variant, seed), in seed-major order (every variant's first seed first);
    each run's folder gets its ``budget.yaml`` (:func:`budget_overlay`)."""
    runs = []
    for seed in plan["seeds"]:
        for name, variant in plan["variants"].items():
            variant = variant or {}
            folder = out / name / f"seed{seed}"
            command = ["gamdtp", "fit", "--config", plan["recipe"]]
            for overlay in variant.get("configs", []):
                command += ["--config", overlay]
            command += ["--config", str(folder / "budget.yaml"), "--seed_everything", str(seed)]
            if root is not None:
                command += ["--data.root", root]
            if cache_dir is not None:
                command += ["--data.cache_dir", cache_dir]
            command += [str(arg) for arg in variant.get("args", [])]
            runs.append(Run(name, int(seed), command, folder))
    return runs


def _log_rows(folder: Path) -> tuple[Path, list[dict[str, str]]]:
    """The newest CSV log of one run and its rows."""
    files = sorted(folder.glob("csv/version_*/metrics.csv"))
    if not files:
        raise FileNotFoundError(f"{folder}: no csv/version_*/metrics.csv (did the run start?)")
    with files[-1].open() as handle:
        return files[-1], list(csv.DictReader(handle))


def read_metrics(folder: Path, monitor: str) -> dict[str, Any]:
    """The end-of-run and best-by-``monitor`` validation metrics and the step count of one run's CSV log."""
    path, rows = _log_rows(folder)
    validations = [row for row in rows if row.get(monitor) not in (None, "")]
    if not validations:
        raise ValueError(f"{path}: no validation logged {monitor}")

    def metrics(row: dict[str, str]) -> dict[str, float]:
        return {key: float(value) for key, value in row.items() if key.startswith("val_") and value != ""}

    best = min(validations, key=lambda row: float(row[monitor]))
    steps = max(int(row["step"]) for row in rows if row.get("step"))
    return {"last": metrics(validations[-1]), "best": metrics(best), "best_step": int(best["step"]), "steps": steps}


def metric_at_steps(folder: Path, monitor: str, steps: tuple[int, ...]) -> list[float | None]:
    """``monitor`` at the last validation logged at or before each optimiser step count of ``steps``
    (``None``: none yet), from one read of the run's CSV log."""
    _, rows = _log_rows(folder)
    values = [(int(row["step"]), float(row[monitor])) for row in rows if row.get(monitor) not in (None, "")]
    earlier = [[value for at, value in values if at <= step] for step in steps]
    return [found[-1] if found else None for found in earlier]


def execute(runs: list[Run], parallel: int, monitor: str, recipe: str, cpu_time: str) -> None:
    """Run the unfinished runs, ``parallel`` at a time; each writes ``result.json`` when it ends."""
    pending = [run for run in runs if not run.result_file.is_file()]
    active: list[tuple[Run, subprocess.Popen[bytes], float]] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    while pending or active:
        while pending and len(active) < parallel:
            run = pending.pop(0)
            run.folder.mkdir(parents=True, exist_ok=True)
            (run.folder / "budget.yaml").write_text(yaml.safe_dump(budget_overlay(recipe, cpu_time, run.folder)))
            log = (run.folder / "fit.log").open("wb")
            print(f"start {run.variant} seed {run.seed}: {shlex.join(run.command)}", flush=True)
            active.append(
                (run, subprocess.Popen(run.command, stdout=log, stderr=subprocess.STDOUT, env=env), time.time())
            )
        time.sleep(5)
        for item in list(active):
            run, process, started = item
            if process.poll() is None:
                continue
            active.remove(item)
            if process.returncode != 0:
                print(f"FAILED {run.variant} seed {run.seed} (exit {process.returncode}): see {run.folder / 'fit.log'}")
                continue
            result = {**read_metrics(run.folder, monitor), "command": shlex.join(run.command)}
            result["wall_s"] = round(time.time() - started, 1)
            run.result_file.write_text(json.dumps(result, indent=1))
            print(
                f"done {run.variant} seed {run.seed}: {result['last'].get(monitor)} ({result['steps']} steps)",
                flush=True,
            )


def mean_std(values: list[float], digits: int = 3) -> str:
    """``mean ± sample standard deviation`` (the mean alone for one value, ``-`` for none)."""
    if not values:
        return "-"
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def table(
    runs: list[Run], columns: list[str], prefixes: list[str], monitor: str = "", at_steps: tuple[int, ...] = ()
) -> str:
    """Markdown: one row per variant, ``mean ± std`` over its finished seeds (sample standard deviation),
    the end-of-run value first and the best-checkpoint value in brackets; then ``monitor`` at each of
    ``at_steps`` (:func:`metric_at_steps`, over the seeds that had validated by then)."""
    results: dict[str, list[dict[str, Any]]] = {}
    folders: dict[str, list[Path]] = {}
    for run in runs:
        if run.result_file.is_file():
            results.setdefault(run.variant, []).append(json.loads(run.result_file.read_text()))
            folders.setdefault(run.variant, []).append(run.folder)
    header = ["variant", "seeds", "steps"] + [f"{p}{c}" for p in prefixes for c in columns]
    header += [f"{monitor} at step {step}" for step in at_steps]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for variant, items in results.items():
        cells = [variant, str(len(items)), mean_std([float(r["steps"]) for r in items], digits=0)]
        for prefix in prefixes:
            for column in columns:
                key = f"{prefix}{column}"
                last = mean_std([r["last"][key] for r in items if key in r["last"]])
                best = mean_std([r["best"][key] for r in items if key in r["best"]])
                cells.append(f"{last} ({best})")
        per_run = [metric_at_steps(folder, monitor, at_steps) for folder in folders[variant]] if at_steps else []
        for column in zip(*per_run):  # per_run: [seeds][steps]
            cells.append(mean_std([value for value in column if value is not None]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("plan", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="folder of the runs and the table")
    parser.add_argument("--root", help="data.root for every run")
    parser.add_argument("--cache-dir", help="data.cache_dir for every run")
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--cpu-time", help="override the plan's budget (screening runs), 'DD:HH:MM:SS'")
    parser.add_argument("--seeds", nargs="*", type=int, help="override the plan's seeds")
    parser.add_argument("--only", nargs="*", help="run only these variants")
    parser.add_argument("--table-only", action="store_true", help="print the table of the finished runs")
    parser.add_argument("--columns", nargs="*", default=list(DEFAULT_COLUMNS))
    parser.add_argument("--parts", nargs="*", default=[""], help="metric prefixes after val_, e.g. '' ep0_ gl_")
    parser.add_argument("--at-steps", nargs="*", type=int, default=[], help="also the monitor at these step counts")
    args = parser.parse_args(argv)
    plan = load_plan(args.plan)
    plan["cpu_time"] = args.cpu_time or plan["cpu_time"]
    plan["seeds"] = plan["seeds"] if args.seeds is None else args.seeds
    runs = plan_runs(plan, args.out, args.root, args.cache_dir)
    if args.only:
        runs = [run for run in runs if run.variant in args.only]
    if not args.table_only:
        execute(runs, args.parallel, plan["monitor"], plan["recipe"], plan["cpu_time"])
    text = table(runs, args.columns, [f"val_{part}" for part in args.parts], plan["monitor"], tuple(args.at_steps))
    commands = [json.loads(r.result_file.read_text())["command"] for r in runs if r.result_file.is_file()]
    args.out.mkdir(parents=True, exist_ok=True)
    report = f"{text}\n\nEnd of run (brackets: best validation checkpoint); budget {plan['cpu_time']} of CPU time per run.\n\n"
    report += "```\n" + "\n".join(f"OMP_NUM_THREADS=1 {c}" for c in commands) + "\n```\n"
    (args.out / "table.md").write_text(report)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
