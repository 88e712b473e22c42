"""Crash, preemption and resume: training runs are SIGKILLed, SIGTERMed or requeued halfway, then resumed.

Training: ``gamdtp fit`` runs in a forked process (:mod:`forked`: a new process without a new interpreter's
start-up) on a few generated Argoverse 2 scenes with a tiny
GAMDTP (fixed seed, CPU). A test-only callback (:class:`resume_helpers.SignalAtStep`) signals the
process at the start of the batch after global step ``KILL_STEP``, in the middle of an epoch, right
after ``ModelCheckpoint(every_n_train_steps)`` wrote that step's checkpoint. ``gamdtp fit --ckpt_path
<checkpoint>`` (or ``last``) then resumes it, and its final weights, optimizer state and logged
validation metric must equal those of an uninterrupted run.

* Plain runs (no dropout, no augmentation, ``shuffle: false``): the mid-epoch position. The training
  loader of :class:`~datamodules.datamodule.GAMDTPDataModule` is a ``ResumableDataLoader``
  (``state_dict`` / ``load_state_dict``: the shuffling generator and the batches delivered), so the
  resumed epoch trains exactly the batches after the checkpoint (recorded scenario ids).
* Augmented runs (dropout, shuffling, flips, agent and lane occlusion): exact resume. The checkpoint
  carries the global random generators (:class:`gamdtp.random_state.RandomStateCheckpoint`) and every
  training sample is augmented under a seed of (seed, epoch, position) (:mod:`datamodules.loader`),
  so a SIGKILLed run resumed with ``num_workers`` 0 or 2 trains the same augmented batches (recorded
  digests) and ends with the uninterrupted run's weights.
* SIGTERM (a scheduler's preemption, sent to the whole process group): ``fit`` finishes the batch,
  writes ``last.ckpt`` and exits with status 143; ``--ckpt_path last`` continues it exactly.
* SLURM requeue (``configs/slurm_requeue.yaml``, Lightning's ``SLURMEnvironment(auto_requeue=True)``):
  SIGUSR1 makes Lightning save ``hpc_ckpt_1.ckpt`` and call ``scontrol requeue <job id>`` (a stand-in
  ``scontrol`` records the call); the SIGTERM that follows stops the job; the requeued command resumes.

Preprocessing: ``gamdtp preprocess`` (in this process, or with two worker processes) is killed
with its whole process group while it writes the cache: no manifest, every visible cache file loads,
and the rerun converts only the missing scenarios (the finished files keep their inode and
modification time) and leaves no temporary file.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import forked
import pytest
import torch
import yaml
from synthetic_av2 import write_av2_scenario

ROOT = Path(__file__).resolve().parents[1]
NUM_TRAIN = 3  # batches per epoch (batch size 1)
MAX_EPOCHS = 2
CHECKPOINT_EVERY = 2
KILL_STEP = 4  # in epoch 1, after its first batch (epoch 0 ends at step 3)
TIMEOUT = 300
# the tests of one shared run stay on one pytest-xdist worker (--dist loadgroup), so each run is made once
PLAIN_RUNS = pytest.mark.xdist_group("resume_plain")
AUGMENTED_RUNS = pytest.mark.xdist_group("resume_augmented")


AUGMENTED = {"shuffle": True, "flip_p": 0.5, "agent_occlusion_ratio": 0.3, "lane_occlusion_ratio": 0.3}
PLAIN = {"shuffle": False, "flip_p": 0.0, "agent_occlusion_ratio": 0.0, "lane_occlusion_ratio": 0.0}
SLURM_JOB_ID = "4242"


def _config(tmp: Path, name: str, callbacks: list[dict], augmented: bool, num_workers: int) -> Path:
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
                *callbacks,
            ],
        },
        "model": {
            "init_args": {
                "num_modes": 2,
                "dropout": 0.2 if augmented else 0.0,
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
            "num_workers": num_workers,
            "preprocess_workers": 0,
            **(AUGMENTED if augmented else PLAIN),
        },
    }
    path = tmp / f"overlay_{name}.yaml"
    path.write_text(yaml.safe_dump(overlay))
    return path


class Runs:
    """The data, the configs and a helper that runs ``gamdtp fit`` (forked where a signal stops it)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.root = tmp / "av2"
        for i in range(NUM_TRAIN):  # copies of one scene (see the module docstring)
            write_av2_scenario(
                self.root / "train", scenario_id=f"scene{i}", seed=3, num_other_agents=2, num_lanes_across=1
            )
        write_av2_scenario(self.root / "val", scenario_id="val0", seed=4, num_other_agents=2, num_lanes_across=1)
        self.batches = tmp / "batches"
        self.batches.mkdir()
        self.bin = tmp / "bin"  # a stand-in `scontrol` that records its arguments
        self.bin.mkdir()
        scontrol = self.bin / "scontrol"
        scontrol.write_text(f'#!/bin/sh\necho "$@" >> {tmp / "scontrol.log"}\n')
        scontrol.chmod(0o755)

    def fit(
        self,
        run_dir: Path,
        *,
        signals: tuple[str, ...] = (),
        process_group: bool = False,
        ckpt_path: str | None = None,
        record: str = "",
        augmented: bool = False,
        num_workers: int = 0,
        slurm: bool = False,
    ) -> subprocess.CompletedProcess[str]:
        callbacks = []
        if record:
            callbacks.append(
                {"class_path": "resume_helpers.RecordBatches", "init_args": {"path": str(self.batches / record)}}
            )
        if signals:
            callbacks.append({
                "class_path": "resume_helpers.SignalAtStep",
                "init_args": {"step": KILL_STEP, "signals": list(signals), "process_group": process_group},
            })  # fmt: skip
        name = record or run_dir.name
        argv = [
            "fit",
            "--config", str(ROOT / "configs" / "av2.yaml"),
            "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
            *(["--config", str(ROOT / "configs" / "slurm_requeue.yaml")] if slurm else []),
            "--config", str(_config(self.tmp, name, callbacks, augmented, num_workers)),
            "--data.root", str(self.root),
            "--data.cache_dir", str(self.tmp / "cache"),
            "--data.test_split", "val",
            "--trainer.default_root_dir", str(run_dir),
        ]  # fmt: skip
        if ckpt_path is not None:
            argv += ["--ckpt_path", ckpt_path]
        if not signals and not slurm:  # nothing to signal: the run is this process's
            return self._fit_here(argv)
        env = {"GAMDTP_DEBUG": "", **(self.slurm_variables() if slurm else {})}
        log = self.tmp / f"{name}.{len(list(self.tmp.glob(f'{name}.*.log')))}.log"
        return forked.run(argv, log, cwd=self.tmp, env=env, timeout=TIMEOUT)

    def _fit_here(self, argv: list[str]) -> subprocess.CompletedProcess[str]:
        """``gamdtp <argv>`` in this process (the runs that no signal stops: uninterrupted runs and resumes), in the
        folder and environment a forked run gets; what Lightning leaves in ``os.environ`` is taken back after."""
        from gamdtp.cli import main

        with pytest.MonkeyPatch.context() as patch:
            patch.chdir(self.tmp)
            patch.setenv("GAMDTP_DEBUG", "")
            for name in ("PL_GLOBAL_SEED", "PL_SEED_WORKERS"):  # set by seed_everything: restored to absent after
                patch.setenv(name, "")
                patch.delenv(name)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(argv)
        return subprocess.CompletedProcess(argv, code, "", err.getvalue())

    def slurm_variables(self) -> dict[str, str]:
        """What ``srun`` sets for a one-task job (Lightning detects SLURM from them), ``scontrol`` on the path."""
        return {
            "SLURM_NTASKS": "1", "SLURM_JOB_NAME": "gamdtp", "SLURM_JOB_ID": SLURM_JOB_ID, "SLURM_PROCID": "0",
            "SLURM_LOCALID": "0", "SLURM_NODEID": "0", "SLURM_NODELIST": "localhost",
            "PATH": f"{self.bin}{os.pathsep}{os.environ['PATH']}",
        }  # fmt: skip

    def recorded(self, name: str) -> list[tuple[int, str, str]]:
        """``(global step, scenario ids, digest)`` of every batch a run trained."""
        lines = (self.batches / name).read_text().split("\n")
        return [(int(step), scene, digest) for step, scene, digest in (line.split() for line in lines if line)]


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
    result = runs.fit(run_dir, signals=("SIGKILL",), record="killed")
    assert result.returncode == -signal.SIGKILL, result.stderr[-4000:]
    return run_dir


@pytest.fixture(scope="module")
def augmented_run(runs: Runs) -> Path:
    """The uninterrupted run with dropout, shuffling, flips and occlusions (``num_workers: 0``)."""
    run_dir = runs.tmp / "augmented"
    _checked(runs.fit(run_dir, record="augmented", augmented=True))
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


def _assert_same_result(resumed: Path, full: Path) -> None:
    """The resumed run's final checkpoint and logged metrics equal the uninterrupted run's (1e-6)."""
    final, expected = _load(resumed / "checkpoints" / "last.ckpt"), _load(full / "checkpoints" / "last.ckpt")
    assert (final["global_step"], final["epoch"]) == (expected["global_step"], expected["epoch"])
    assert _max_difference(final["state_dict"], expected["state_dict"]) <= 1e-6
    assert _max_difference(final["optimizer_states"], expected["optimizer_states"]) <= 1e-6
    assert _max_difference(final["lr_schedulers"], expected["lr_schedulers"]) == 0.0

    full_rows, resumed_rows = _metrics(full), _metrics(resumed)
    step, value = _last_value(full_rows, "val_brier_minFDE")
    assert _last_value(resumed_rows, "val_brier_minFDE") == pytest.approx((step, value), rel=1e-6)
    full_loss = {int(r["step"]): float(r["train_loss"]) for r in full_rows if r.get("train_loss")}
    resumed_loss = {int(r["step"]): float(r["train_loss"]) for r in resumed_rows if r.get("train_loss")}
    assert resumed_loss and resumed_loss == pytest.approx({s: full_loss[s] for s in resumed_loss}, rel=1e-6)


@pytest.mark.slow
@PLAIN_RUNS
def test_killed_mid_epoch_run_resumes_to_the_uninterrupted_result(runs: Runs, full_run: Path, killed_run: Path) -> None:
    checkpoints = _version(killed_run, 0) / "checkpoints"
    killed_checkpoint = _load(checkpoints / "last.ckpt")
    assert killed_checkpoint["global_step"] == KILL_STEP
    assert 0 < KILL_STEP % NUM_TRAIN, "the kill must fall inside an epoch"
    assert not (checkpoints / f"epoch={MAX_EPOCHS - 1}-step={NUM_TRAIN * MAX_EPOCHS}.ckpt").exists()
    assert max(step for step, _, _ in runs.recorded("killed")) == KILL_STEP

    resumed = _copy(killed_run, "resumed")
    result = runs.fit(resumed, ckpt_path=str(_version(resumed, 0) / "checkpoints" / "last.ckpt"), record="resumed")
    _checked(result)
    steps = [step for step, _, _ in runs.recorded("resumed")]
    assert steps == list(range(KILL_STEP + 1, NUM_TRAIN * MAX_EPOCHS + 1)), (
        "the resumed run must continue at the next step"
    )

    _assert_same_result(_version(resumed, 1), _version(full_run, 0))


@pytest.mark.slow
@PLAIN_RUNS
def test_resumed_epoch_trains_the_remaining_batches(runs: Runs, full_run: Path, killed_run: Path) -> None:
    resumed = runs.tmp / "resumed"
    if not (runs.batches / "resumed").exists():
        resumed = _copy(killed_run, "resumed_order")
        _checked(runs.fit(resumed, ckpt_path=str(_version(resumed, 0) / "checkpoints" / "last.ckpt"), record="resumed"))
    expected = [entry for entry in runs.recorded("full") if entry[0] > KILL_STEP]
    assert runs.recorded("resumed") == expected


@pytest.mark.slow
@PLAIN_RUNS
def test_ckpt_path_last_resumes_the_killed_run(runs: Runs, killed_run: Path) -> None:
    resumed = _copy(killed_run, "resumed_last")
    result = runs.fit(resumed, ckpt_path="last", record="resumed_last")
    _checked(result)
    assert runs.recorded("resumed_last")[0][0] == KILL_STEP + 1


def _steps_after_kill(runs: Runs, name: str) -> list[tuple[int, str, str]]:
    return [entry for entry in runs.recorded(name) if entry[0] > KILL_STEP]


@pytest.mark.slow
@AUGMENTED_RUNS
def test_augmented_run_draws_different_augmentations(runs: Runs, augmented_run: Path) -> None:
    """The scenes are copies of one scene: different digests are different flips and occlusions."""
    digests = [digest for _, _, digest in runs.recorded("augmented")]
    assert len(digests) == NUM_TRAIN * MAX_EPOCHS and len(set(digests)) > NUM_TRAIN


@pytest.mark.slow
@AUGMENTED_RUNS
@pytest.mark.parametrize("num_workers", [0, 2])
def test_killed_augmented_run_resumes_to_the_uninterrupted_weights(
    runs: Runs, augmented_run: Path, num_workers: int
) -> None:
    """SIGKILL with dropout, shuffling, flips, agent and lane occlusion on, resumed with ``--ckpt_path last``:
    the same augmented batches and the same final weights as the uninterrupted run (``num_workers: 0``)."""
    name = f"augmented_killed_{num_workers}"
    run_dir = runs.tmp / name
    result = runs.fit(run_dir, signals=("SIGKILL",), record=name, augmented=True, num_workers=num_workers)
    assert result.returncode == -signal.SIGKILL, result.stderr[-4000:]
    # the augmentations do not depend on the number of loader workers
    assert runs.recorded(name) == [entry for entry in runs.recorded("augmented") if entry[0] <= KILL_STEP]

    _checked(runs.fit(run_dir, ckpt_path="last", record=f"{name}_resumed", augmented=True, num_workers=num_workers))
    assert runs.recorded(f"{name}_resumed") == _steps_after_kill(runs, "augmented")
    _assert_same_result(_version(run_dir, 1), _version(augmented_run, 0))


@pytest.mark.slow
@AUGMENTED_RUNS
def test_sigterm_writes_a_checkpoint_exits_143_and_resumes(runs: Runs, augmented_run: Path) -> None:
    """SIGTERM to the whole process group (two loader workers): the running batch finishes, ``last.ckpt``
    holds it, the exit status is 143, and ``--ckpt_path last`` ends with the uninterrupted weights."""
    from gamdtp.preemption import PREEMPTED_STATUS

    run_dir = runs.tmp / "sigterm"
    result = runs.fit(
        run_dir, signals=("SIGTERM",), process_group=True, record="sigterm", augmented=True, num_workers=2
    )
    assert result.returncode == PREEMPTED_STATUS == 143, result.stderr[-4000:]
    assert "gamdtp fit: stopped by SIGTERM; the state is saved, continue with --ckpt_path last" in result.stderr
    assert max(step for step, _, _ in runs.recorded("sigterm")) == KILL_STEP + 1
    assert _load(_version(run_dir, 0) / "checkpoints" / "last.ckpt")["global_step"] == KILL_STEP + 1

    _checked(runs.fit(run_dir, ckpt_path="last", record="sigterm_resumed", augmented=True, num_workers=2))
    assert runs.recorded("sigterm_resumed") == [e for e in runs.recorded("augmented") if e[0] > KILL_STEP + 1]
    _assert_same_result(_version(run_dir, 1), _version(augmented_run, 0))


@pytest.mark.slow
@AUGMENTED_RUNS
def test_slurm_requeue_saves_requeues_and_resumes(runs: Runs, augmented_run: Path) -> None:
    """``configs/slurm_requeue.yaml``: SIGUSR1 then SIGTERM (what SLURM sends with ``--signal=SIGUSR1@90`` and a
    requeue); Lightning saves ``hpc_ckpt_1.ckpt`` and runs ``scontrol requeue <job id>``; the job exits with 143;
    the requeued command (``--ckpt_path last``) resumes the newer ``last.ckpt`` and ends as the uninterrupted run."""
    run_dir = runs.tmp / "slurm"
    result = runs.fit(run_dir, signals=("SIGUSR1", "SIGTERM"), record="slurm", augmented=True, slurm=True)
    assert result.returncode == 143, result.stderr[-4000:]
    assert (runs.tmp / "scontrol.log").read_text().split() == ["requeue", SLURM_JOB_ID]
    assert _load(run_dir / "hpc_ckpt_1.ckpt")["global_step"] == KILL_STEP
    last = _version(run_dir, 0) / "checkpoints" / "last.ckpt"
    assert _load(last)["global_step"] == KILL_STEP + 1

    _checked(runs.fit(run_dir, ckpt_path="last", record="slurm_resumed", augmented=True, slurm=True))
    assert runs.recorded("slurm_resumed")[0][0] == KILL_STEP + 2
    _assert_same_result(_version(run_dir, 1), _version(augmented_run, 0))


def test_random_state_survives_a_weights_only_checkpoint(tmp_path: Path) -> None:
    """The generators' states go through ``torch.save`` / ``torch.load(weights_only=True)`` and are put back at
    the first training batch: the draws after it equal the draws after the save."""
    import random

    import numpy as np

    from gamdtp.random_state import RandomStateCheckpoint

    callback = RandomStateCheckpoint()
    torch.save({"state": callback.state_dict()}, tmp_path / "state.pt")
    expected = (random.random(), float(np.random.rand()), np.random.randn(3).tolist(), torch.rand(4))
    loaded = RandomStateCheckpoint()
    loaded.load_state_dict(torch.load(tmp_path / "state.pt", weights_only=True)["state"])
    random.random(), np.random.rand(), torch.rand(2)  # set-up draws a resumed run makes before its first batch
    loaded.on_train_batch_start(None, None, None, 0)
    again = (random.random(), float(np.random.rand()), np.random.randn(3).tolist(), torch.rand(4))
    assert again[:3] == expected[:3] and torch.equal(again[3], expected[3])


def test_sample_seeds_are_splitmix64() -> None:
    """SplitMix64 against the first outputs of Vigna's reference generator seeded with 1234567; the seeds of
    100 passes x 1000 positions are all different."""
    from datamodules.loader import _splitmix64, sample_seed

    state, outputs = 1234567, []
    for _ in range(3):
        outputs.append(_splitmix64(state))
        state = (state + 0x9E3779B97F4A7C15) % 2**64
    assert outputs == [6457827717110365317, 3203168211198807973, 9817491932198370423]
    assert len({sample_seed(pass_seed, i) for pass_seed in range(100) for i in range(1000)}) == 100_000


class _Draws(torch.utils.data.Dataset):
    """Item ``i`` is ``i`` and one draw of each global generator (as an augmentation makes)."""

    def __len__(self) -> int:
        return 6

    def __getitem__(self, index: int) -> torch.Tensor:
        import random

        import numpy as np

        return torch.tensor(
            [index, float(torch.rand(())), random.random(), float(np.random.rand())], dtype=torch.float64
        )


def test_loader_seeds_each_sample_from_seed_epoch_and_position() -> None:
    """The training loader's samples are drawn under per-sample seeds: the same for 0 and 2 workers, other in the
    next epoch, the same after a mid-epoch resume, and the global generator of the training process is untouched."""
    from datamodules.loader import ResumableDataLoader

    def loader(num_workers: int) -> ResumableDataLoader:
        torch.manual_seed(5)
        return ResumableDataLoader(
            _Draws(), batch_size=2, shuffle=True, num_workers=num_workers, collate_fn=torch.stack
        )

    single = loader(0)
    state = torch.get_rng_state()
    epochs = [torch.cat(list(single)), torch.cat(list(single))]
    assert torch.equal(torch.get_rng_state(), state), "iterating must not draw from the global generator"
    assert not torch.equal(epochs[0][:, 1:], epochs[1][:, 1:]), "each epoch draws new augmentations"
    assert torch.equal(torch.cat(list(loader(2))), epochs[0])

    resumed, interrupted = loader(0), loader(0)
    batches = iter(interrupted)
    next(batches)
    resumed.load_state_dict(interrupted.state_dict())
    assert torch.equal(torch.cat(list(resumed)), epochs[0][2:])


# ------------------------------------------------------------------------------------------
# preprocessing

NUM_SCENES = 24


def _preprocess_command(root: Path, cache: Path, num_workers: int) -> list[str]:
    return [
        "preprocess", "--dataset", "av2", "--root", str(root), "--split", "train",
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


@pytest.mark.slow
@pytest.mark.parametrize("num_workers", [0, 2])
def test_killed_preprocessing_leaves_no_partial_file_and_resumes(num_workers: int, tmp_path: Path) -> None:
    """The whole process group is killed (as a cluster scheduler does), workers included."""
    from datamodules.cache import load_scenario, read_json
    from datamodules.dataset import ScenarioDataset

    root, cache = tmp_path / "av2", tmp_path / "cache"
    for i in range(NUM_SCENES):
        write_av2_scenario(
            root / "train",
            scenario_id=f"s{i:03d}",
            seed=i,
            num_other_agents=1,
            num_lanes_across=1,
            num_segments_along=1,
        )
    folder = cache / "av2_train"
    process = forked.start(_preprocess_command(root, cache, num_workers), tmp_path / "killed.log", cwd=tmp_path)
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline and process.exitcode is None:
        if folder.is_dir() and len(_scenario_files(folder)) >= 3:
            os.killpg(process.pid, signal.SIGKILL)
            break
        time.sleep(0.002)
    code = forked.wait(process, TIMEOUT)
    assert code == -signal.SIGKILL, (
        f"preprocessing finished before it could be killed:\n{(tmp_path / 'killed.log').read_text()}"
    )

    finished = _scenario_files(folder)
    assert 3 <= len(finished) < NUM_SCENES
    assert not (folder / "manifest.json").exists(), "a killed run must not leave a manifest"
    header = read_json(folder / "cache.json")
    assert header is not None
    for name in finished:  # every visible file is complete and of this cache build
        assert load_scenario(folder / name, header["fingerprint"])["scenario_id"] == name[: -len(".pt")]

    time.sleep(0.5)  # nothing of the killed run may still be writing
    assert _scenario_files(folder) == finished
    result = forked.run(_preprocess_command(root, cache, num_workers), tmp_path / "rerun.log", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    counts = re.search(r"(\d+) scenarios, (\d+) written, (\d+) already cached, (\d+) skipped", result.stderr)
    assert counts, result.stderr
    assert [int(value) for value in counts.groups()] == [NUM_SCENES, NUM_SCENES - len(finished), len(finished), 0]
    after = _scenario_files(folder)
    assert len(after) == NUM_SCENES
    assert {name: after[name] for name in finished} == finished, "finished files were converted again"
    assert not [name for name in os.listdir(folder) if name.endswith(".tmp")], "a temporary file was left behind"
    dataset = ScenarioDataset(
        root, "av2", "train", cache_dir=cache, build=False, num_historical_steps=8, num_future_steps=8
    )
    assert sorted(dataset.keys) == sorted(name[: -len(".pt")] for name in after)
    assert all(dataset[i]["agent"].num_nodes > 0 for i in range(len(dataset)))
