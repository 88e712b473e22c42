"""``benchmarks/compare.py``: the commands it plans, what it reads from a run's CSV log, and the
mean ± standard deviation it tabulates (hand-computed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from benchmarks.compare import (
    Run,
    budget_overlay,
    commit_cell,
    execute,
    git_commit,
    load_plan,
    main,
    mean_std,
    metric_at_steps,
    plan_runs,
    read_metrics,
    table,
    variant_settings,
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


def test_budget_overlay_keeps_the_last_validations_checkpoints(tmp_path: Path) -> None:
    """``keep_last: N`` adds one ModelCheckpoint ranked by step (the latest N kept) beside the recipe's."""
    import yaml
    from lightning.pytorch.callbacks import ModelCheckpoint

    from gamdtp.lightning_cli import build

    path = ROOT / "configs" / "interaction_two_sites_cpu.yaml"
    overlay = budget_overlay(str(path), "00:00:05:00", tmp_path, keep_last=3)
    (tmp_path / "budget.yaml").write_text(yaml.safe_dump(overlay))
    cli = build(["--config", str(path), "--config", str(tmp_path / "budget.yaml"), "--data.root", str(tmp_path)])
    checkpoints = [c for c in cli.trainer.callbacks if isinstance(c, ModelCheckpoint)]
    latest = [c for c in checkpoints if c.monitor == "step"]
    assert len(checkpoints) == 3 and len(latest) == 1
    assert (latest[0].save_top_k, latest[0].mode, latest[0].filename) == (3, "max", "latest/{step}")
    assert (
        budget_overlay(str(path), "00:00:05:00", tmp_path)["trainer"]["callbacks"]
        == overlay["trainer"]["callbacks"][:-1]
    )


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
    assert lines[2] == "| gamdtp |  | 2 | 100 ± 1 | 1.300 ± 0.141 (1.200 ± 0.141) | ? |"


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
    assert row == "| gamdtp |  | 2 | 164 ± 22 | 2.000 | 2.000 ± 0.707 | ? |"  # step 50: seed 0 alone; 130: 1.5 and 2.5


PAPER = {"agent_order": "forward", "mode_order": "forward", "loss_agents": "all"}  # GAMDTP as the paper describes it
BEST = {"agent_order": "reverse", "mode_order": "reverse", "loss_agents": "scored"}  # the measured best


# dropout, agent and lane occlusion: the two-site recipe's measured best is none (docs/results.md, "Regularisation
# on the two-site recipe"); the EP0 recipe keeps its own
REGULARISATION = {"interaction_ep0_cpu.yaml": (0.1, 0.1, 0.2), "interaction_two_sites_cpu.yaml": (0.0, 0.0, 0.0)}


@pytest.mark.parametrize("recipe", ["interaction_ep0_cpu.yaml", "interaction_two_sites_cpu.yaml"])
def test_the_cpu_recipes_default_to_the_measured_best(recipe: str, tmp_path: Path) -> None:
    from gamdtp.lightning_cli import build

    cli = build(["--config", str(ROOT / "configs" / recipe), "--data.root", str(tmp_path)])
    assert {name: cli.model.hparams[name] for name in BEST} == BEST
    got = (cli.model.hparams["dropout"], cli.datamodule.agent_occlusion_ratio, cli.datamodule.lane_occlusion_ratio)
    assert got == REGULARISATION[recipe]


@pytest.mark.slow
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


def test_a_row_is_named_by_its_settings_and_the_commits_of_its_runs(tmp_path: Path) -> None:
    assert variant_settings(None) == "the recipe"
    assert variant_settings(
        {"configs": ["configs/ablation/hpnet.yaml"], "args": ["--model.init_args.loss_agents", "all"]}
    ) == ("`hpnet.yaml`, loss_agents all")
    assert (
        variant_settings({"args": ["--data.flip_p", 0, "--trainer.fast_dev_run"]})
        == "data.flip_p 0, trainer.fast_dev_run"
    )
    plan = {
        "recipe": "r.yaml",
        "seeds": [0, 1],
        "variants": {"reverse": {"args": ["--model.init_args.agent_order", "reverse"]}},
    }
    runs = plan_runs(plan, tmp_path, root=None, cache_dir=None)
    commits = [{"sha": "a" * 40, "dirty": False, "at": "trained"}, {"sha": "b" * 40, "dirty": True, "at": "trained"}]
    for run, commit in zip(runs, commits):
        run.folder.mkdir(parents=True)
        run.result_file.write_text(json.dumps({"last": {}, "best": {}, "steps": 10, "commit": commit}))
    assert (
        table(runs, [], ["val_"]).splitlines()[2]
        == "| reverse | agent_order reverse | 2 | 10 ± 0 | aaaaaaa, bbbbbbb+dirty |"
    )
    recorded = {"sha": "c" * 40, "dirty": None, "at": "recorded"}
    assert commit_cell([{"commit": recorded}, {"commit": recorded}, {}]) == "?, recorded at ccccccc"


_FAKE_FIT = """
import sys
from pathlib import Path
folder = Path(sys.argv[1]) / "csv" / "version_0"
folder.mkdir(parents=True)
(folder / "metrics.csv").write_text("epoch,step,val_minJointFDE\\n0,9,2.5\\n1,19,2.0\\n")
(folder / "hparams.yaml").write_text("hidden_dim: 16\\nloss_agents: scored\\n")
if sys.argv[2] == "config":
    (folder / "config.yaml").write_text("seed_everything: 3\\nmodel: {init_args: {hidden_dim: 16}}\\n")
"""


def test_a_finished_run_records_its_commit_hparams_and_config(tmp_path: Path) -> None:
    """result.json says which code and settings produced the row: the commit the run started from, the
    hparams.yaml Lightning wrote and the config.yaml the CLI saved (``None`` and why, when one is missing)."""
    runs = [
        Run("gamdtp", seed, [sys.executable, "-c", _FAKE_FIT, str(tmp_path / f"s{seed}"), saved], tmp_path / f"s{seed}")
        for seed, saved in enumerate(["config", "no config"])
    ]
    execute(runs, 2, "val_minJointFDE", str(ROOT / "configs" / "interaction_ep0_cpu.yaml"), "00:00:01:00", poll_s=0.01)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    first, second = (json.loads(run.result_file.read_text()) for run in runs)
    assert first["last"] == {"val_minJointFDE": 2.0} and first["steps"] == 19
    assert first["commit"]["sha"] == head.strip() and isinstance(first["commit"]["dirty"], bool)
    assert first["commit"]["at"] == "trained"
    assert first["hparams"] == {"hidden_dim": 16, "loss_agents": "scored"}
    assert first["config"] == {"seed_everything": 3, "model": {"init_args": {"hidden_dim": 16}}}
    assert first["provenance"]["hparams"] == "as trained: csv/version_0/hparams.yaml"
    assert second["config"] is None and second["provenance"]["config"].startswith("missing: ")


def test_the_commit_outside_a_git_checkout_is_none_with_the_reason(tmp_path: Path) -> None:
    commit = git_commit(tmp_path)
    assert commit["sha"] is None and commit["dirty"] is None and "git" in commit["error"].lower()


def _kept_plan(tmp_path: Path) -> tuple[Path, Path]:
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"recipe": "r.yaml", "seeds": [0], "variants": {"gamdtp": {}}}))
    folder = tmp_path / "out" / "gamdtp" / "seed0"
    folder.mkdir(parents=True)
    (folder / "result.json").write_text(json.dumps({"last": {}, "best": {}, "steps": 5, "command": "gamdtp fit"}))
    return plan, tmp_path / "out"


def test_table_only_prints_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan, out = _kept_plan(tmp_path)
    assert main([str(plan), "--out", str(out), "--table-only", "--columns"]) == 0
    assert "| gamdtp | the recipe | 1 | 5 | ? |" in capsys.readouterr().out
    assert not (out / "table.md").exists()
    assert main([str(plan), "--out", str(out), "--table-only", "--write-table", "--columns"]) == 0
    assert "| gamdtp | the recipe | 1 | 5 | ? |" in (out / "table.md").read_text()


def test_only_refuses_a_variant_the_plan_does_not_have(tmp_path: Path) -> None:
    plan, out = _kept_plan(tmp_path)
    with pytest.raises(SystemExit, match=r"--only names no variant of the plan: \['gamdpt'\]"):
        main([str(plan), "--out", str(out), "--table-only", "--only", "gamdpt"])


def test_derived_rows_ensemble_the_seeds_and_average_each_runs_last_checkpoints(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """``--derived``: per variant one ensemble of its seeds (their last.ckpt; their best checkpoints in
    brackets) and per seed the mean of its last validations' checkpoints (the average is the one
    ``gamdtp average`` writes); every result is kept once, then tabulated without being recomputed."""
    import torch

    import benchmarks.compare as compare
    from tests.test_ensemble import _checkpoint, _model

    plan = {"recipe": "r.yaml", "seeds": [0, 1], "variants": {"mix": {"args": ["--data.part_weights", "balanced"]}}}
    runs = plan_runs(plan, tmp_path, root=None, cache_dir=None)
    commit = {"sha": "a" * 40, "dirty": False, "at": "trained"}
    models = {seed: _model(seed) for seed in (0, 1, 90, 100)}
    for run in runs:
        folder = run.folder / "csv" / "version_0" / "checkpoints"
        (folder / "latest").mkdir(parents=True)
        (folder.parent / "config.yaml").write_text("seed_everything: 0\n")
        _checkpoint(models[run.seed], folder / "last.ckpt")
        _checkpoint(models[run.seed], folder / "epoch=3-step=40.ckpt")
        for step in (100, 90) if run.seed == 0 else ():  # seed 1 kept none (ran before keep_last)
            _checkpoint(models[step], folder / "latest" / f"step={step}.ckpt")
        run.result_file.write_text(json.dumps({"last": {}, "best": {}, "steps": 100 + run.seed * 20, "commit": commit}))
    calls: list[list[str]] = []

    def fake_validate(config, checkpoint, folder, monitor, root, cache_dir):  # noqa: ANN001, ANN202
        calls.append(checkpoint)
        if checkpoint[0] == "--ckpt_path":  # the averaged file: the mean of steps 90 and 100
            mean = torch.load(checkpoint[1], weights_only=True)["state_dict"]
            name = next(iter(mean))
            torch.testing.assert_close(mean[name], (models[90].state_dict()[name] + models[100].state_dict()[name]) / 2)
            return {"val_minJointFDE": 1.5}, "validate averaged"
        return {"val_minJointFDE": 1.0 if "last.ckpt" in checkpoint[1] else 1.25}, "validate ensemble"

    monkeypatch.setattr(compare, "_validate", fake_validate)
    compare.derive(runs, "val_minJointFDE")
    compare.derive(runs, "val_minJointFDE")  # kept: nothing is recomputed
    assert [c[0] for c in calls] == ["--ckpt_path", "--ensemble", "--ensemble"]
    assert "last.ckpt" in calls[1][1] and "epoch=3-step=40.ckpt" in calls[2][1] and calls[1][1].count(".ckpt") == 2
    ensemble = json.loads((tmp_path / "mix" / "ensemble" / "result.json").read_text())
    assert ensemble["ensemble_of"] == [str(run.folder) for run in runs] and ensemble["steps"] == 110
    averaged = json.loads((runs[0].folder / "averaged" / "result.json").read_text())
    assert averaged["averaged_from"][-1].endswith("step=100.ckpt") and averaged["best"] == {}
    assert not (runs[1].folder / "averaged").exists()
    rows = table(runs + compare.derived_runs(runs), ["minJointFDE"], ["val_"]).splitlines()[2:]
    assert rows[1] == "| mix ensemble | data.part_weights balanced | 2 as one | 110 | 1.000 (1.250) | aaaaaaa |"
    assert rows[2] == "| mix averaged | data.part_weights balanced | 1 | 100 | 1.500 | aaaaaaa |"
