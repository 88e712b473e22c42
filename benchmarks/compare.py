"""Train configurations x seeds under one time budget and tabulate mean +- standard deviation.

Every run is ``gamdtp fit`` in its own process with ``OMP_NUM_THREADS=1``, ``--parallel`` at a time,
the same budget of **CPU time** for all (:class:`gamdtp.budget.CPUTimeBudget` in place of the
recipe's wall-clock ``max_time`` and budget callbacks, written to the run's ``budget.yaml``: one thread's
CPU time is the compute a run received, so runs made while the machine is busy get the same compute as
runs made on a quiet one, they just take longer), and ``model.schedule_interval: time``: each run's
warm-up + cosine schedule is spread over its own budget (the learning rate reaches 0 when the budget
ends, whatever the configuration's step rate), so a faster configuration makes more steps, not steps at
learning rate 0. Each run logs to a CSV file; from it the runner reads, for every validation metric,
the value at the **end** of the run (the last validation, no checkpoint selection) and at the **best**
validation of the monitored metric (the checkpoint ``ModelCheckpoint`` keeps, chosen on those same
validation cases). ``--at-steps N ...`` adds, per variant, the monitored metric at the last validation
at or before each step count ``N`` (read from the CSV logs): the same runs compared at equal numbers of
optimiser steps instead of equal compute, which separates what a step learns from how fast a
configuration makes steps.

Finished runs are kept (``result.json`` per run, with the run's command, the commit it started from
(``git rev-parse HEAD`` and whether tracked files differed from it), its ``hparams.yaml`` as trained and
the resolved ``config.yaml`` the CLI saved), so the command can be re-run to add seeds or variants.
``--table-only`` prints the table of the finished runs and writes nothing; ``--write-table`` also writes
``<out>/table.md`` (a run of the plan always does). Each table row names its variant, the settings the
plan gives it on top of the recipe, and the commits of its runs.

``--derived`` adds, per variant, rows made from its runs' checkpoints after training (computed for the
finished runs unless ``--table-only``; each kept as a ``result.json`` like a run's): ``<variant> ensemble``,
its seeds as one :mod:`gamdtp.ensemble` (``validate --ensemble`` of the seeds' ``last.ckpt``; in brackets
of their best checkpoints), and ``<variant> averaged``, per seed the :mod:`gamdtp.averaging` mean of the
checkpoints of the run's last ``keep_last`` validations (``gamdtp average``; no best-checkpoint value).
Both are validated by ``gamdtp validate`` with the run's saved ``config.yaml``.

Tables in documentation are generated: ``<!-- compare: <plan> --out <folder> [options] -->`` ...
``<!-- /compare -->`` holds what ``--table-only`` prints for those arguments (several ``;``-separated
argument lists give one table, their columns side by side); ``--update-docs FILE ...`` rewrites them from
the kept runs and ``--check-docs FILE ...`` fails on any difference (``tests/test_docs_results.py``).

A plan is a YAML file::

    recipe: configs/interaction_ep0_cpu.yaml
    cpu_time: "00:00:30:00"
    seeds: [0, 1, 2]
    monitor: val_minJointFDE
    keep_last: 0          # > 0: also keep the checkpoints of the last N validations (for averaging)
    variants:
      hpnet: {configs: [configs/ablation/hpnet.yaml]}
      gamdtp: {}
      gamdtp_reverse: {args: [--model.init_args.agent_order, reverse]}

Usage::

    python benchmarks/compare.py plan.yaml --root $D --cache-dir /tmp/cache --out runs/compare/ep0
    python benchmarks/compare.py plan.yaml --out runs/compare/ep0 --table-only
    python benchmarks/compare.py --update-docs docs/results.md README.md
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

DEFAULT_COLUMNS = ("minJointADE", "minJointFDE", "minJointMR", "CCR")
ROOT = Path(__file__).resolve().parents[1]
MARKER = re.compile(r"^<!-- compare: (?P<spec>[^\n]+?) -->\n(?P<body>.*?)^<!-- /compare -->", flags=re.S | re.M)


@dataclass(frozen=True)
class Run:
    variant: str
    seed: int
    command: list[str]
    folder: Path
    settings: str = ""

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
    plan.setdefault("keep_last", 0)
    return plan


def variant_arguments(args: list[Any]) -> list[tuple[str, str | None]]:
    """A plan variant's command-line arguments as ``(option without "--", value)`` pairs; a flag (an option
    followed by another option or by nothing) has the value ``None``."""
    args, pairs = [str(arg) for arg in args], []
    while args:
        key = args.pop(0).removeprefix("--")
        pairs.append((key, args.pop(0) if args and not args[0].startswith("--") else None))
    return pairs


def variant_settings(variant: dict[str, Any] | None) -> str:
    """What a plan variant changes on top of the recipe, as a table label: its config files by name, then
    its arguments (``--model.init_args.agent_order reverse`` reads ``agent_order reverse``)."""
    variant = variant or {}
    parts = [f"`{Path(config).name}`" for config in variant.get("configs", [])]
    for key, value in variant_arguments(variant.get("args", [])):
        name = key.removeprefix("model.init_args.").removeprefix("model.")
        parts.append(name if value is None else f"{name} {value}")
    return ", ".join(parts) or "the recipe"


def budget_overlay(recipe: str, cpu_time: str, folder: Path, keep_last: int = 0) -> dict[str, Any]:
    """The per-run config layered last: the recipe's callbacks with its budget callbacks replaced by one
    :class:`gamdtp.budget.CPUTimeBudget` of ``cpu_time``, no wall-clock ``max_time``, a CSV logger in
    ``folder`` (a list in a later config replaces the earlier list, so the callbacks are written out).
    ``keep_last`` > 0 adds a ``ModelCheckpoint`` that keeps the checkpoints of the last ``keep_last``
    validations (``checkpoints/latest/step=N.ckpt``; ranked by step), the input of checkpoint averaging."""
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
    if keep_last > 0:
        latest = {"monitor": "step", "mode": "max", "save_top_k": keep_last, "filename": "latest/{step}"}
        callbacks.append({"class_path": "lightning.pytorch.callbacks.ModelCheckpoint", "init_args": latest})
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
            runs.append(Run(name, int(seed), command, folder, variant_settings(variant)))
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


def git_commit(repo: Path = ROOT) -> dict[str, Any]:
    """The commit a run starts from: ``{"sha": HEAD, "dirty": tracked files differ from it, "at": "trained"}``
    (``sha`` and ``dirty`` ``None`` with the reason under ``"error"`` where ``repo`` is no git checkout)."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError) as error:
        message = getattr(error, "stderr", None) or str(error)
        return {"sha": None, "dirty": None, "at": "trained", "error": message.strip()}
    return {"sha": sha.stdout.strip(), "dirty": bool(status.stdout.strip()), "at": "trained"}


def _saved_yaml(folder: Path, name: str) -> tuple[dict[str, Any] | None, str]:
    """One YAML file of the run's newest ``csv/version_*`` folder and where it came from (``None`` and
    ``"missing: <path>"`` when the run did not write it)."""
    versions = sorted(folder.glob("csv/version_*"))
    path = (versions[-1] if versions else folder / "csv" / "version_0") / name
    if not path.is_file():
        return None, f"missing: {path} was not written"
    return yaml.safe_load(path.read_text()), f"as trained: {path.relative_to(folder)}"


def run_record(run: Run, monitor: str, commit: dict[str, Any], wall_s: float) -> dict[str, Any]:
    """``result.json`` of a finished run: its metrics (:func:`read_metrics`), command, ``commit``
    (:func:`git_commit` at its start), the ``hparams.yaml`` Lightning wrote and the ``config.yaml`` the CLI
    saved (the resolved config as trained), and ``provenance``, saying where each came from."""
    hparams, hparams_source = _saved_yaml(run.folder, "hparams.yaml")
    config, config_source = _saved_yaml(run.folder, "config.yaml")
    return {
        **read_metrics(run.folder, monitor),
        "command": shlex.join(run.command),
        "wall_s": round(wall_s, 1),
        "commit": commit,
        "hparams": hparams,
        "config": config,
        "provenance": {
            "commit": "trained at: git rev-parse HEAD when the run started; dirty: tracked files differed from it",
            "hparams": hparams_source,
            "config": f"{config_source} (the resolved config the CLI saved)" if config is not None else config_source,
        },
    }


def derived_runs(runs: list[Run]) -> list[Run]:
    """The ``--derived`` rows' runs of ``runs``: per variant ``<variant> ensemble`` (one, in
    ``<variant>/ensemble``) and ``<variant> averaged`` (one per seed, in ``<seed folder>/averaged``)."""
    by_variant: dict[str, list[Run]] = {}
    for run in runs:
        by_variant.setdefault(run.variant, []).append(run)
    derived = []
    for variant, members in by_variant.items():
        settings = members[0].settings
        derived.append(Run(f"{variant} ensemble", -1, [], members[0].folder.parent / "ensemble", settings))
        derived += [Run(f"{variant} averaged", m.seed, [], m.folder / "averaged", settings) for m in members]
    return derived


def _checkpoints(run: Run) -> tuple[Path, Path | None, list[Path]]:
    """A finished run's saved ``config.yaml``, its best-by-monitor checkpoint (``None``: not kept) and the
    checkpoints of its last validations (``keep_last``), oldest first."""
    versions = sorted(run.folder.glob("csv/version_*"))
    if not versions:
        raise FileNotFoundError(f"{run.folder}: no csv/version_* (did the run start?)")
    folder = versions[-1] / "checkpoints"
    best = sorted(folder.glob("epoch=*.ckpt"))
    latest = sorted(folder.glob("latest/step=*.ckpt"), key=lambda path: int(path.stem.partition("=")[2]))
    return versions[-1] / "config.yaml", best[-1] if best else None, latest


def _validate(
    config: Path, checkpoint: list[str], folder: Path, monitor: str, root: str | None, cache_dir: str | None
) -> tuple[dict[str, float], str]:
    """``gamdtp validate`` of ``checkpoint`` (``--ckpt_path X`` or ``--ensemble [...]``) with a run's saved
    ``config``, logging to ``folder``: its validation metrics and the command."""
    command = ["gamdtp", "validate", "--config", str(config), *checkpoint]
    command += ["--trainer.logger.init_args.save_dir", str(folder), "--trainer.enable_progress_bar", "false"]
    command += ["--data.root", root] if root is not None else []
    command += ["--data.cache_dir", cache_dir] if cache_dir is not None else []
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with (folder / "validate.log").open("ab") as log:
        subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env, check=True)
    return read_metrics(folder, monitor)["last"], shlex.join(command)


def derive(runs: list[Run], monitor: str, root: str | None = None, cache_dir: str | None = None) -> None:
    """Compute the missing ``--derived`` results of the finished runs of ``runs`` (:func:`derived_runs`):
    an ensemble once every seed of its variant has finished, an average per run that kept checkpoints."""
    from gamdtp.averaging import average_checkpoints, write_checkpoint

    by_variant: dict[str, list[Run]] = {}
    for run in runs:
        by_variant.setdefault(run.variant, []).append(run)
    evaluated = git_commit()
    for variant, members in by_variant.items():
        if not all(member.result_file.is_file() for member in members):
            continue
        results = [json.loads(member.result_file.read_text()) for member in members]
        found = [_checkpoints(member) for member in members]
        for member, result, (config, _, latest) in zip(members, results, found):
            target = member.folder / "averaged"
            if not latest or (target / "result.json").is_file():
                continue
            averaged = target / "averaged.ckpt"
            write_checkpoint(average_checkpoints(latest), averaged)
            metrics, command = _validate(
                config, ["--ckpt_path", str(averaged)], target / "last", monitor, root, cache_dir
            )
            record = {
                "last": metrics, "best": {}, "steps": result["steps"], "commit": result["commit"],
                "averaged_from": [str(path) for path in latest], "command": command, "evaluated_at": evaluated,
            }  # fmt: skip
            (target / "result.json").write_text(json.dumps(record, indent=1))
            print(f"done {variant} seed {member.seed} averaged over {len(latest)}: {metrics.get(monitor)}", flush=True)
        target = members[0].folder.parent / "ensemble"
        if (target / "result.json").is_file() or any(best is None for _, best, _ in found):
            continue
        record: dict[str, Any] = {"steps": sum(r["steps"] for r in results) / len(results), "command": []}
        for key, files in (
            ("last", [c.parent / "checkpoints" / "last.ckpt" for c, _, _ in found]),
            ("best", [b for _, b, _ in found]),
        ):
            listed = ["--ensemble", "[" + ", ".join(map(str, files)) + "]"]
            record[key], command = _validate(found[0][0], listed, target / key, monitor, root, cache_dir)
            record["command"].append(command)
        record |= {"ensemble_of": [str(m.folder) for m in members], "commits": [r["commit"] for r in results]}
        record |= {"commit": results[0]["commit"], "evaluated_at": evaluated}
        target.mkdir(parents=True, exist_ok=True)
        (target / "result.json").write_text(json.dumps(record, indent=1))
        print(f"done {variant} ensemble of {len(members)}: {record['last'].get(monitor)}", flush=True)


def execute(
    runs: list[Run], parallel: int, monitor: str, recipe: str, cpu_time: str, poll_s: float = 5.0, keep_last: int = 0
) -> None:
    """Run the unfinished runs, ``parallel`` at a time, looking every ``poll_s`` seconds for ended ones; each
    writes ``result.json`` (:func:`run_record`) when it ends."""
    pending = [run for run in runs if not run.result_file.is_file()]
    active: list[tuple[Run, subprocess.Popen[bytes], float, dict[str, Any]]] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    while pending or active:
        while pending and len(active) < parallel:
            run = pending.pop(0)
            run.folder.mkdir(parents=True, exist_ok=True)
            (run.folder / "budget.yaml").write_text(
                yaml.safe_dump(budget_overlay(recipe, cpu_time, run.folder, keep_last))
            )
            log = (run.folder / "fit.log").open("wb")
            print(f"start {run.variant} seed {run.seed}: {shlex.join(run.command)}", flush=True)
            commit = git_commit()
            process = subprocess.Popen(run.command, stdout=log, stderr=subprocess.STDOUT, env=env)
            active.append((run, process, time.time(), commit))
        time.sleep(poll_s)
        for item in list(active):
            run, process, started, commit = item
            if process.poll() is None:
                continue
            active.remove(item)
            if process.returncode != 0:
                print(f"FAILED {run.variant} seed {run.seed} (exit {process.returncode}): see {run.folder / 'fit.log'}")
                continue
            result = run_record(run, monitor, commit, time.time() - started)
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


def commit_cell(results: list[dict[str, Any]]) -> str:
    """The commits of a row's runs, each once in seed order: ``abc1234`` (trained at), ``abc1234+dirty``
    (trained on a working tree that differed from it), ``recorded at abc1234, ...`` (the commits that added
    the runs' files to git, for runs that did not record their own), ``?`` (none recorded)."""
    trained: list[str] = []
    recorded: list[str] = []
    for commit in (c for result in results for c in result.get("commits", [result.get("commit")])):
        commit = commit or {}
        sha = commit.get("sha")
        if sha and commit.get("at") == "recorded":
            labels, label = recorded, sha[:7]
        else:
            labels, label = trained, (sha[:7] + ("+dirty" if commit.get("dirty") else "")) if sha else "?"
        if label not in labels:
            labels.append(label)
    return ", ".join(trained + ([f"recorded at {', '.join(recorded)}"] if recorded else []))


def table_rows(
    runs: list[Run], columns: list[str], prefixes: list[str], monitor: str = "", at_steps: tuple[int, ...] = ()
) -> tuple[list[str], dict[str, tuple[str, list[str]]]]:
    """The header after ``variant | settings`` and, per variant with a finished run, its settings and cells:
    its seeds, ``mean ± std`` of its steps and of each metric over its finished seeds (sample standard
    deviation; the end-of-run value first, the best-checkpoint value in brackets), ``monitor`` at each of
    ``at_steps`` (:func:`metric_at_steps`, over the seeds that had validated by then) and its commits."""
    results: dict[str, list[dict[str, Any]]] = {}
    folders: dict[str, list[Path]] = {}
    settings: dict[str, str] = {}
    for run in runs:
        if run.result_file.is_file():
            results.setdefault(run.variant, []).append(json.loads(run.result_file.read_text()))
            folders.setdefault(run.variant, []).append(run.folder)
            settings[run.variant] = run.settings
    header = ["seeds", "steps"] + [f"{p}{c}" for p in prefixes for c in columns]
    header += [f"{monitor} at step {step}" for step in at_steps] + ["commit"]
    rows: dict[str, tuple[str, list[str]]] = {}
    for variant, items in results.items():
        seeds = f"{len(items[0]['ensemble_of'])} as one" if "ensemble_of" in items[0] else str(len(items))
        cells = [seeds, mean_std([float(r["steps"]) for r in items], digits=0)]
        for prefix in prefixes:
            for column in columns:
                key = f"{prefix}{column}"
                last = mean_std([r["last"][key] for r in items if key in r["last"]])
                best = mean_std([r["best"][key] for r in items if key in r["best"]])
                cells.append(f"{last} ({best})" if best != "-" or last == "-" else last)
        per_run = [metric_at_steps(folder, monitor, at_steps) for folder in folders[variant]] if at_steps else []
        for column in zip(*per_run):  # per_run: [seeds][steps]
            cells.append(mean_std([value for value in column if value is not None]))
        rows[variant] = (settings[variant], cells + [commit_cell(items)])
    return header, rows


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def table(
    runs: list[Run], columns: list[str], prefixes: list[str], monitor: str = "", at_steps: tuple[int, ...] = ()
) -> str:
    """Markdown: one row per variant with a finished run, ``variant | settings | seeds | steps | metrics |
    monitor at each step of at_steps | commit`` (:func:`table_rows`)."""
    header, rows = table_rows(runs, columns, prefixes, monitor, at_steps)
    return _markdown(["variant", "settings", *header], [[name, s, *cells] for name, (s, cells) in rows.items()])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("plan", type=Path, nargs="?", help="the plan (YAML); not with --update-docs / --check-docs")
    parser.add_argument("--out", type=Path, help="folder of the runs and the table")
    parser.add_argument("--root", help="data.root for every run")
    parser.add_argument("--cache-dir", help="data.cache_dir for every run")
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--cpu-time", help="override the plan's budget (screening runs), 'DD:HH:MM:SS'")
    parser.add_argument("--seeds", nargs="*", type=int, help="override the plan's seeds")
    parser.add_argument("--only", nargs="*", help="run / tabulate only these variants")
    parser.add_argument("--derived", action="store_true", help="also the variants' ensemble and averaged rows")
    parser.add_argument("--table-only", action="store_true", help="print the table of the finished runs, run nothing")
    parser.add_argument("--write-table", action="store_true", help="also write <out>/table.md with --table-only")
    parser.add_argument("--columns", nargs="*", default=list(DEFAULT_COLUMNS))
    parser.add_argument("--parts", nargs="*", default=[""], help="metric prefixes after val_, e.g. '' ep0_ gl_")
    parser.add_argument("--at-steps", nargs="*", type=int, default=[], help="also the monitor at these step counts")
    parser.add_argument("--update-docs", nargs="+", type=Path, help="regenerate the compare tables of these files")
    parser.add_argument("--check-docs", nargs="+", type=Path, help="exit 1 if a compare table of these files is stale")
    return parser


def selected_runs(args: argparse.Namespace, base: Path = Path()) -> tuple[dict[str, Any], list[Run]]:
    """The plan of ``args`` (its budget and seeds overridden as asked) and its runs under ``base / args.out``,
    ``--only`` applied."""
    plan = load_plan(base / args.plan)
    plan["cpu_time"] = args.cpu_time or plan["cpu_time"]
    plan["seeds"] = plan["seeds"] if args.seeds is None else args.seeds
    runs = plan_runs(plan, base / args.out, args.root, args.cache_dir)
    if args.only:
        unknown = sorted(set(args.only) - set(plan["variants"]))
        if unknown:
            raise SystemExit(f"{args.plan}: --only names no variant of the plan: {unknown}")
        runs = [run for run in runs if run.variant in args.only]
    return plan, runs


def table_runs(args: argparse.Namespace, runs: list[Run]) -> list[Run]:
    """The runs a table shows: ``runs``, and with ``--derived`` their derived rows after them."""
    return runs + derived_runs(runs) if args.derived else runs


def docs_table(spec: str, base: Path = ROOT) -> str:
    """The table a docs marker ``<!-- compare: <spec> -->`` holds: ``spec`` is this script's arguments
    (paths relative to ``base``) as ``--table-only`` takes them; several ``;``-separated argument lists give
    one table, their columns side by side, each headed by its plan's name, one row per variant."""
    segments = [shlex.split(part) for part in spec.split(";")]
    columns: list[str] = []
    rows: dict[str, tuple[str, list[str]]] = {}
    parser = build_parser()

    def refuse(message: str) -> None:  # argparse's error() would print the usage and exit
        raise ValueError(f"compare marker '{spec}': {message}")

    parser.error = refuse  # type: ignore[method-assign]
    for argv in segments:
        args = parser.parse_args(argv)
        if args.plan is None or args.out is None:
            raise ValueError(f"compare marker '{spec}': each argument list needs a plan and --out")
        plan, runs = selected_runs(args, base)
        header, found = table_rows(
            table_runs(args, runs),
            args.columns,
            [f"val_{p}" for p in args.parts],
            plan["monitor"],
            tuple(args.at_steps),
        )
        if not found:
            raise ValueError(f"compare marker '{spec}': no finished run (result.json) under {args.out}")
        name = args.plan.stem
        columns += [f"{name}: {h}" for h in header] if len(segments) > 1 else header
        for variant in rows.keys() - found.keys():
            rows[variant][1].extend(["-"] * len(header))
        for variant, (settings, cells) in found.items():
            if variant in rows and rows[variant][0] != settings:
                raise ValueError(f"compare marker '{spec}': variant {variant} has other settings in {args.plan}")
            earlier = rows.setdefault(variant, (settings, ["-"] * (len(columns) - len(header))))
            earlier[1].extend(cells)
    return _markdown(["variant", "settings", *columns], [[name, s, *cells] for name, (s, cells) in rows.items()])


def docs_differences(path: Path, base: Path = ROOT) -> tuple[str, list[str]]:
    """``path``'s text with every compare table regenerated from the kept runs, and one line per table that
    differed from it (empty: the file is current)."""
    text = path.read_text()
    problems: list[str] = []

    def regenerate(match: re.Match[str]) -> str:
        spec = match["spec"]
        try:
            fresh = docs_table(spec, base) + "\n"
        except (ValueError, FileNotFoundError, SystemExit) as error:
            raise ValueError(f"{path}: {error}") from error
        if match["body"] != fresh:
            line = text.count("\n", 0, match.start()) + 1
            problems.append(f"{path}:{line}: the table of <!-- compare: {spec} --> differs from the kept runs")
        return f"<!-- compare: {spec} -->\n{fresh}<!-- /compare -->"

    return MARKER.sub(regenerate, text), problems


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.update_docs or args.check_docs:
        stale = []
        for path in args.update_docs or args.check_docs:
            try:
                text, problems = docs_differences(path)
            except ValueError as error:
                raise SystemExit(str(error)) from None
            if args.update_docs and problems:
                path.write_text(text)
                print(f"{path}: regenerated {len(problems)} compare table(s) from the kept runs")
            stale += problems
        if args.update_docs:
            return 0
        print("\n".join(stale) if stale else "every compare table is current")
        if stale:
            print("regenerate them: python benchmarks/compare.py --update-docs " + " ".join(map(str, args.check_docs)))
        return 1 if stale else 0
    if args.plan is None or args.out is None:
        raise SystemExit("compare.py: give a plan and --out (or --update-docs / --check-docs FILE ...)")
    plan, runs = selected_runs(args)
    if not args.table_only:
        execute(runs, args.parallel, plan["monitor"], plan["recipe"], plan["cpu_time"], keep_last=plan["keep_last"])
        if args.derived:
            derive(runs, plan["monitor"], args.root, args.cache_dir)
    text = table(
        table_runs(args, runs),
        args.columns,
        [f"val_{part}" for part in args.parts],
        plan["monitor"],
        tuple(args.at_steps),
    )
    commands = []
    for run in table_runs(args, runs):
        if run.result_file.is_file():
            command = json.loads(run.result_file.read_text())["command"]
            commands += [command] if isinstance(command, str) else command
    report = f"{text}\n\nEnd of run (brackets: best validation checkpoint); budget {plan['cpu_time']} of CPU time per run.\n\n"
    report += "```\n" + "\n".join(f"OMP_NUM_THREADS=1 {c}" for c in commands) + "\n```\n"
    if args.write_table or not args.table_only:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "table.md").write_text(report)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
