"""``benchmarks/compare.py``: the commands it plans, what it reads from a run's CSV log, and the
mean ± standard deviation it tabulates (hand-computed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.compare import (
    Run,
    budget_overlay,
    load_plan,
    mean_std,
    metric_at_steps,
    plan_runs,
    read_metrics,
    table,
)

ROOT = Path(__file__).resolve().parents[1]


def _write_log(folder: Path, rows: list[dict[str, object]]) -> None:
    path = folder / "csv" / "version_0" / "metrics.csv"
    path.parent.mkdir(parents=True)
    keys = sorted({key for row in rows for key in row})
    lines = [",".join(keys)] + [",".join(str(row.get(key, "")) for key in keys) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def test_plan_gives_every_variant_and_seed_one_budgeted_command(tmp_path: Path) -> None:
    plan = {
        "recipe": "configs/interaction_ep0_cpu.yaml", "cpu_time": "00:00:10:00", "seeds": [0, 1],
        "variants": {"hpnet": {"configs": ["configs/ablation/hpnet.yaml"]}, "gamdtp": {"args": ["--x", 1]}},
    }  # fmt: skip
    runs = plan_runs(plan, tmp_path, root="/data", cache_dir=None)
    assert [(r.variant, r.seed) for r in runs] == [("hpnet", 0), ("gamdtp", 0), ("hpnet", 1), ("gamdtp", 1)]
    command = runs[0].command
    assert command[command.index("--seed_everything") + 1] == "0"
    assert command[command.index("configs/ablation/hpnet.yaml") + 2] == str(runs[0].folder / "budget.yaml")
    assert "--data.cache_dir" not in command
    assert runs[1].command[-2:] == ["--x", "1"] and runs[3].folder == tmp_path / "gamdtp" / "seed1"


@pytest.mark.parametrize("recipe", ["interaction_ep0_cpu.yaml", "interaction_two_sites_cpu.yaml"])
def test_budget_overlay_replaces_the_recipes_budget_and_builds(recipe: str, tmp_path: Path) -> None:
    """The recipe's callbacks are kept but for its budget (one CPU-time budget of the plan's length
    replaces it and max_time), and the overlaid config builds through the CLI."""
    import yaml

    from gamdtp.budget import CPUTimeBudget
    from gamdtp.lightning_cli import build

    path = ROOT / "configs" / recipe
    overlay = budget_overlay(str(path), "00:00:05:00", tmp_path)
    (tmp_path / "budget.yaml").write_text(yaml.safe_dump(overlay))
    cli = build(["--config", str(path), "--config", str(tmp_path / "budget.yaml"), "--data.root", str(tmp_path)])
    budgets = [c for c in cli.trainer.callbacks if isinstance(c, CPUTimeBudget)]
    assert [b.duration for b in budgets] == [300.0]
    assert cli.model.hparams.schedule_interval == "time"
    kept = [
        c for c in yaml.safe_load(path.read_text())["trainer"]["callbacks"] if "CPUTimeBudget" not in c["class_path"]
    ]
    assert [c for c in overlay["trainer"]["callbacks"] if "CPUTimeBudget" not in c["class_path"]] == kept
    assert overlay["trainer"]["max_time"] is None


def test_read_metrics_takes_the_last_and_the_best_validation(tmp_path: Path) -> None:
    _write_log(tmp_path, [
        {"epoch": 0, "step": 9, "train_loss": 3.0},
        {"epoch": 0, "step": 49, "val_minJointFDE": 2.0, "val_minJointADE": 0.9},
        {"epoch": 1, "step": 99, "val_minJointFDE": 1.5, "val_minJointADE": 0.7},
        {"epoch": 1, "step": 149, "val_minJointFDE": 1.7, "val_minJointADE": 0.6},
        {"epoch": 2, "step": 160, "train_loss": 1.0},
    ])  # fmt: skip
    result = read_metrics(tmp_path, "val_minJointFDE")
    assert result["last"] == {"val_minJointFDE": 1.7, "val_minJointADE": 0.6}
    assert result["best"] == {"val_minJointFDE": 1.5, "val_minJointADE": 0.7}
    assert result["best_step"] == 99 and result["steps"] == 160
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        read_metrics(tmp_path / "missing", "val_minJointFDE")


def test_table_mean_and_sample_standard_deviation(tmp_path: Path) -> None:
    assert mean_std([1.0, 2.0, 3.0]) == "2.000 ± 1.000" and mean_std([1.25]) == "1.250" and mean_std([]) == "-"
    runs = []
    for seed, (last, best) in enumerate([(1.2, 1.1), (1.4, 1.3)]):
        run = Run("gamdtp", seed, ["gamdtp", "fit"], tmp_path / f"s{seed}")
        run.folder.mkdir()
        result = {"last": {"val_minJointFDE": last}, "best": {"val_minJointFDE": best}, "steps": 100 + seed}
        run.result_file.write_text(json.dumps(result))
        runs.append(run)
    runs.append(Run("unfinished", 0, [], tmp_path / "none"))
    lines = table(runs, ["minJointFDE"], ["val_"]).splitlines()
    assert len(lines) == 3
    assert lines[2] == "| gamdtp | 2 | 100 ± 1 | 1.300 ± 0.141 (1.200 ± 0.141) |"


def test_metric_at_step_reads_the_last_validation_at_or_before_it(tmp_path: Path) -> None:
    runs = []
    for seed, fdes in enumerate([(2.0, 1.5, 1.7), (3.0, 2.5, 2.1)]):
        run = Run("gamdtp", seed, ["gamdtp", "fit"], tmp_path / f"s{seed}")
        steps = (49, 99, 149) if seed == 0 else (60, 120, 180)
        _write_log(run.folder, [{"epoch": 0, "step": s, "val_minJointFDE": f} for s, f in zip(steps, fdes)])
        run.result_file.write_text(json.dumps({"last": {}, "best": {}, "steps": steps[-1]}))
        runs.append(run)
    assert metric_at_steps(runs[0].folder, "val_minJointFDE", (100, 149)) == [1.5, 1.7]
    assert metric_at_steps(runs[1].folder, "val_minJointFDE", (59,)) == [None]
    row = table(runs, [], ["val_"], "val_minJointFDE", (50, 130)).splitlines()[2]
    assert row == "| gamdtp | 2 | 164 ± 22 | 2.000 | 2.000 ± 0.707 |"  # step 50: seed 0 alone; 130: 1.5 and 2.5


PAPER = {"agent_order": "forward", "mode_order": "forward", "loss_agents": "all"}  # GAMDTP as the paper describes it
BEST = {"agent_order": "reverse", "mode_order": "reverse", "loss_agents": "scored"}  # the measured best


@pytest.mark.parametrize("recipe", ["interaction_ep0_cpu.yaml", "interaction_two_sites_cpu.yaml"])
def test_the_cpu_recipes_default_to_the_measured_best(recipe: str, tmp_path: Path) -> None:
    from gamdtp.lightning_cli import build

    cli = build(["--config", str(ROOT / "configs" / recipe), "--data.root", str(tmp_path)])
    assert {name: cli.model.hparams[name] for name in BEST} == BEST


@pytest.mark.parametrize("plan_name", ["ep0", "two_sites", "ep0_screen"])
def test_every_plan_variant_pins_what_its_kept_runs_were_trained_with(plan_name: str, tmp_path: Path) -> None:
    """The recipes' defaults changed after the runs: each variant states its orders and supervised agents."""
    from gamdtp.lightning_cli import build

    expected = {
        "hpnet": {"loss_agents": "all"},
        "hpnet_scored": {"loss_agents": "scored"},
        "gamdtp": PAPER,
        "gamdtp_best": BEST,
        "gamdtp_agent_reverse": {**PAPER, "agent_order": "reverse"},
        "gamdtp_agent_bidirectional": {**PAPER, "agent_order": "bidirectional", "mode_order": "bidirectional"},
        "gamdtp_neighbourhood": {**PAPER, "agent_order": "neighbourhood", "mode_order": "neighbourhood"},
        "reverse": {**PAPER, "agent_order": "reverse", "mode_order": "reverse"},
        "bidirectional": {**PAPER, "agent_order": "bidirectional", "mode_order": "bidirectional"},
        "neighbourhood": {**PAPER, "agent_order": "neighbourhood", "mode_order": "neighbourhood"},
        "scored": {**PAPER, "loss_agents": "scored"},
        "expand1": PAPER,
    }
    plan = load_plan(ROOT / "benchmarks" / "plans" / f"{plan_name}.yaml")
    for run in plan_runs(plan, tmp_path, root=str(tmp_path), cache_dir=None)[: len(plan["variants"])]:
        args = run.command[2:]  # after "gamdtp fit"
        budget = args.index(str(run.folder / "budget.yaml"))
        del args[budget - 1 : budget + 1]  # the budget overlay (written when the run starts)
        cli = build([str(ROOT / arg) if arg.startswith("configs/") else arg for arg in args])
        got = {name: cli.model.hparams[name] for name in expected[run.variant]}
        assert got == expected[run.variant], (plan_name, run.variant)
