"""Crash and resume: a training run and a preprocessing run are SIGKILLed halfway, then resumed.

Training: ``gamdtp fit`` runs in a subprocess on a few generated Argoverse 2 scenes with a tiny
GAMDTP (no dropout, no augmentation, ``shuffle: false``, fixed seed, CPU). A test-only callback
(:class:`resume_helpers.KillAtStep`) SIGKILLs the process at the start of the batch after global
step ``KILL_STEP``, in the middle of an epoch, right after ``ModelCheckpoint(every_n_train_steps)``
wrote that step's checkpoint. ``gamdtp fit --ckpt_path <checkpoint>`` then resumes it, and its final
weights, optimizer state and logged validation metric must equal those of an uninterrupted run.

Mid-epoch position: the training loader of :class:`~datamodules.datamodule.GAMDTPDataModule` is a
``ResumableDataLoader`` (``state_dict`` / ``load_state_dict``: the shuffling generator and the
batches delivered), so the resumed epoch trains exactly the batches after the checkpoint
(:func:`test_resumed_epoch_trains_the_remaining_batches`, recorded scenario ids). Lightning
checkpoints hold no RNG state, so with dropout or augmentation a resumed run is a different (equally
valid) random draw, not the same run: these tests train without either.

Preprocessing: ``gamdtp preprocess`` (in this process, or with two worker processes) is killed
with its whole process group while it writes the cache: no manifest, every visible cache file loads,
and the rerun converts only the missing scenarios (the finished files keep their inode and
modification time) and leaves no temporary file.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from synthetic_av2 import write_av2_scenario

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
NUM_TRAIN = 3  # batches per epoch (batch size 1)
MAX_EPOCHS = 2
CHECKPOINT_EVERY = 2
KILL_STEP = 4  # in epoch 1, after its first batch (epoch 0 ends at step 3)
TIMEOUT = 300


def _env() -> dict[str, str]:
    path = os.pathsep.join([str(TESTS), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "GAMDTP_DEBUG": ""}


def _config(tmp: Path, *extra_callbacks: dict) -> Path:
    overlay = {
        "seed_everything": 11,
        "trainer": {
            "max_epochs": MAX_EPOCHS,
            "log_every_n_steps": 1,
            "callbacks": [
                {
                    "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                    "init_args": {"every_n_train_steps": CHECKPOINT_EVERY, "save_last": True, "save_top_k": -1},
                },
                *extra_callbacks,
            ],
        },
        "model": {
            "init_args": {
                "num_modes": 2,
                "dropout": 0.0,
                "history_window": 8,
                "prediction_window": 8,
                "max_epochs": MAX_EPOCHS,
                "warmup_epochs": 1,
            }
        },
        "data": {
            "num_historical_steps": 8,
            "num_future_steps": 8,
            "train_batch_size": 1,
            "val_batch_size": 1,
            "shuffle": False,
            "flip_p": 0.0,
            "agent_occlusion_ratio": 0.0,
            "lane_occlusion_ratio": 0.0,
            "preprocess_workers": 0,
        },
    }
    name = "kill" if extra_callbacks else "plain"
    path = tmp / f"overlay_{name}_{len(extra_callbacks)}.yaml"
    path.write_text(yaml.safe_dump(overlay))
    return path


class Runs:
    """The data, the configs and a helper that runs ``gamdtp fit`` in a subprocess."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.root = tmp / "av2"
        for i in range(NUM_TRAIN):  # copies of one scene (see the module docstring)
            write_av2_scenario(self.root / "train", scenario_id=f"scene{i}", seed=3, num_other_agents=2, num_lanes_across=1)
        write_av2_scenario(self.root / "val", scenario_id="val0", seed=4, num_other_agents=2, num_lanes_across=1)
        self.batches = tmp / "batches"
        self.batches.mkdir()

    def fit(self, run_dir: Path, *, kill: bool = False, ckpt_path: str | None = None, record: str = "") -> subprocess.CompletedProcess[str]:
        callbacks = []
        if record:
            callbacks.append({"class_path": "resume_helpers.RecordBatches", "init_args": {"path": str(self.batches / record)}})
        if kill:
            callbacks.append({"class_path": "resume_helpers.KillAtStep", "init_args": {"step": KILL_STEP}})
        command = [
            sys.executable, "-m", "gamdtp", "fit",
            "--config", str(ROOT / "configs" / "av2.yaml"),
            "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
            "--config", str(_config(self.tmp, *callbacks)),
            "--data.root", str(self.root),
            "--data.cache_dir", str(self.tmp / "cache"),
            "--data.test_split", "val",
            "--trainer.default_root_dir", str(run_dir),
        ]  # fmt: skip
        if ckpt_path is not None:
            command += ["--ckpt_path", ckpt_path]
        return subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=TIMEOUT, cwd=self.tmp)

    def recorded(self, name: str) -> list[tuple[int, str]]:
        lines = (self.batches / name).read_text().split("\n")
        return [(int(step), scene) for step, scene in (line.split() for line in lines if line)]


def _checked(result: subprocess.CompletedProcess[str]) -> None:
    assert result.returncode == 0, result.stderr[-4000:]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Runs:
    return Runs(tmp_path_factory.mktemp("resume"))


@pytest.fixture(scope="module")
def full_run(runs: Runs) -> Path:
    """The uninterrupted run."""
    run_dir = runs.tmp / "full"
    _checked(runs.fit(run_dir, record="full"))
    return run_dir


@pytest.fixture(scope="module")
def killed_run(runs: Runs) -> Path:
    """A run SIGKILLed after ``KILL_STEP`` steps; a pristine copy is kept for every resume test."""
    run_dir = runs.tmp / "killed"
    result = runs.fit(run_dir, kill=True, record="killed")
    assert result.returncode == -signal.SIGKILL, result.stderr[-4000:]
    return run_dir


def _version(run_dir: Path, version: int) -> Path:
    return run_dir / "lightning_logs" / f"version_{version}"


def _copy(run_dir: Path, name: str) -> Path:
    target = run_dir.with_name(name)
    shutil.copytree(run_dir, target)
    return target


def _metrics(version_dir: Path) -> list[dict[str, str]]:
    with (version_dir / "metrics.csv").open() as handle:
        return list(csv.DictReader(handle))


def _last_value(rows: list[dict[str, str]], key: str) -> tuple[int, float]:
    logged = [(int(row["step"]), float(row[key])) for row in rows if row.get(key)]
    assert logged, f"{key} was never logged"
    return logged[-1]


def _load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _max_difference(a: object, b: object) -> float:
    """Largest absolute difference between two nested structures of tensors (inf if they differ in shape)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        return max((_max_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b)
        return max((_max_difference(x, y) for x, y in zip(a, b)), default=0.0)
    assert a == b, (a, b)
    return 0.0


def test_killed_mid_epoch_run_resumes_to_the_uninterrupted_result(runs: Runs, full_run: Path, killed_run: Path) -> None:
    checkpoints = _version(killed_run, 0) / "checkpoints"
    killed_checkpoint = _load(checkpoints / "last.ckpt")
    assert killed_checkpoint["global_step"] == KILL_STEP
    assert 0 < KILL_STEP % NUM_TRAIN, "the kill must fall inside an epoch"
    assert not (checkpoints / f"epoch={MAX_EPOCHS - 1}-step={NUM_TRAIN * MAX_EPOCHS}.ckpt").exists()
    assert max(step for step, _ in runs.recorded("killed")) == KILL_STEP

    resumed = _copy(killed_run, "resumed")
    result = runs.fit(resumed, ckpt_path=str(_version(resumed, 0) / "checkpoints" / "last.ckpt"), record="resumed")
    _checked(result)
    steps = [step for step, _ in runs.recorded("resumed")]
    assert steps == list(range(KILL_STEP + 1, NUM_TRAIN * MAX_EPOCHS + 1)), "the resumed run must continue at the next step"

    final, expected = _load(_version(resumed, 1) / "checkpoints" / "last.ckpt"), _load(_version(full_run, 0) / "checkpoints" / "last.ckpt")
    assert (final["global_step"], final["epoch"]) == (expected["global_step"], expected["epoch"])
    assert _max_difference(final["state_dict"], expected["state_dict"]) <= 1e-6
    assert _max_difference(final["optimizer_states"], expected["optimizer_states"]) <= 1e-6
    assert _max_difference(final["lr_schedulers"], expected["lr_schedulers"]) == 0.0

    full_rows, resumed_rows = _metrics(_version(full_run, 0)), _metrics(_version(resumed, 1))
    step, value = _last_value(full_rows, "val_brier_minFDE")
    assert _last_value(resumed_rows, "val_brier_minFDE") == pytest.approx((step, value), rel=1e-6)
    full_loss = {int(r["step"]): float(r["train_loss"]) for r in full_rows if r.get("train_loss")}
    resumed_loss = {int(r["step"]): float(r["train_loss"]) for r in resumed_rows if r.get("train_loss")}
    assert resumed_loss and resumed_loss == pytest.approx({s: full_loss[s] for s in resumed_loss}, rel=1e-6)


def test_resumed_epoch_trains_the_remaining_batches(runs: Runs, full_run: Path, killed_run: Path) -> None:
    resumed = runs.tmp / "resumed"
    if not (runs.batches / "resumed").exists():
        resumed = _copy(killed_run, "resumed_order")
        _checked(runs.fit(resumed, ckpt_path=str(_version(resumed, 0) / "checkpoints" / "last.ckpt"), record="resumed"))
    expected = [entry for entry in runs.recorded("full") if entry[0] > KILL_STEP]
    assert runs.recorded("resumed") == expected


def test_ckpt_path_last_resumes_the_killed_run(runs: Runs, killed_run: Path) -> None:
    resumed = _copy(killed_run, "resumed_last")
    result = runs.fit(resumed, ckpt_path="last", record="resumed_last")
    _checked(result)
    assert runs.recorded("resumed_last")[0][0] == KILL_STEP + 1


# ------------------------------------------------------------------------------------------
# preprocessing

NUM_SCENES = 24


def _preprocess_command(root: Path, cache: Path, num_workers: int) -> list[str]:
    return [
        sys.executable, "-m", "gamdtp", "preprocess", "--dataset", "av2", "--root", str(root), "--split", "train",
        "--cache-dir", str(cache), "--num-workers", str(num_workers), "--quiet",
        "--num-historical-steps", "8", "--num-future-steps", "8",
    ]  # fmt: skip


def _scenario_files(folder: Path) -> dict[str, tuple[int, int]]:
    """``name -> (inode, mtime_ns)`` of the scenario files a reader sees (no hidden temporary files)."""
    return {
        entry.name: (entry.inode(), entry.stat().st_mtime_ns)
        for entry in os.scandir(folder)
        if entry.name.endswith(".pt") and not entry.name.startswith(".")
    }


@pytest.mark.parametrize("num_workers", [0, 2])
def test_killed_preprocessing_leaves_no_partial_file_and_resumes(num_workers: int, tmp_path: Path) -> None:
    """The whole process group is killed (as a cluster scheduler does), workers included."""
    from datamodules.cache import load_scenario, read_json
    from datamodules.dataset import ScenarioDataset

    root, cache = tmp_path / "av2", tmp_path / "cache"
    for i in range(NUM_SCENES):
        write_av2_scenario(root / "train", scenario_id=f"s{i:03d}", seed=i, num_other_agents=1, num_lanes_across=1, num_segments_along=1)
    folder = cache / "av2_train"
    process = subprocess.Popen(
        _preprocess_command(root, cache, num_workers),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline and process.poll() is None:
        if folder.is_dir() and len(_scenario_files(folder)) >= 3:
            os.killpg(process.pid, signal.SIGKILL)
            break
        time.sleep(0.002)
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    assert process.returncode == -signal.SIGKILL, f"preprocessing finished before it could be killed:\n{stdout.decode()}{stderr.decode()}"

    finished = _scenario_files(folder)
    assert 3 <= len(finished) < NUM_SCENES
    assert not (folder / "manifest.json").exists(), "a killed run must not leave a manifest"
    header = read_json(folder / "cache.json")
    assert header is not None
    for name in finished:  # every visible file is complete and of this cache build
        assert load_scenario(folder / name, header["fingerprint"])["scenario_id"] == name[: -len(".pt")]

    time.sleep(0.5)  # nothing of the killed run may still be writing
    assert _scenario_files(folder) == finished
    result = subprocess.run(
        _preprocess_command(root, cache, num_workers), capture_output=True, text=True, env=_env(), timeout=TIMEOUT
    )
    assert result.returncode == 0, result.stderr
    counts = re.search(r"(\d+) scenarios, (\d+) written, (\d+) already cached, (\d+) skipped", result.stdout)
    assert counts, result.stdout
    assert [int(value) for value in counts.groups()] == [NUM_SCENES, NUM_SCENES - len(finished), len(finished), 0]
    after = _scenario_files(folder)
    assert len(after) == NUM_SCENES
    assert {name: after[name] for name in finished} == finished, "finished files were converted again"
    assert not [name for name in os.listdir(folder) if name.endswith(".tmp")], "a temporary file was left behind"
    dataset = ScenarioDataset(root, "av2", "train", cache_dir=cache, build=False, num_historical_steps=8, num_future_steps=8)
    assert sorted(dataset.keys) == sorted(name[: -len(".pt")] for name in after)
    assert all(dataset[i]["agent"].num_nodes > 0 for i in range(len(dataset)))
