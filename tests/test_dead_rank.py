"""A lost process does not hang the job: a rank of a two-process (gloo) run, or a loader worker, dies or hangs.

Each rank is a forked copy of this process that runs ``gamdtp fit`` (:func:`gamdtp.cli.main`) as a launcher
such as ``torchrun`` or ``srun`` would start it (``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_PORT`` set; a free
port), on a few generated Argoverse 2 scenes with a tiny GAMDTP. A test-only callback
(:class:`StopRankAtStep`) makes one rank send itself SIGKILL (it dies) or SIGSTOP (it hangs) at the start of
the batch after global step ``KILL_STEP``, in the middle of an epoch and right after the checkpoint of that
step was written.

* SIGKILL: the other rank stops at its next collective, at once, with one ``gamdtp fit: error:`` line and
  exit status 1; ``--ckpt_path last`` on both ranks then ends with the weights, optimizer state and logged
  metrics of the uninterrupted two-process run (to 1e-6), training the same batches on each rank: the
  training loader is resumable mid-epoch under DDP too (:class:`datamodules.loader.ResumableDataLoader`
  with ``num_replicas``), with shuffling, flips and occlusions on (dropout 0: the checkpoint carries rank 0's
  generators only, see the README).
* SIGSTOP: the other rank waits ``--ddp_timeout`` seconds (not torch's 30 minutes), then the same line.
* A loader worker SIGKILLed mid-epoch (one process, two workers): one line, exit status 1.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import re
import signal
import socket
import time
from pathlib import Path
from typing import Any

import forked
import pytest
import torch
import yaml
from lightning.pytorch import Callback, LightningModule, Trainer
from resume_helpers import RecordBatches
from synthetic_av2 import write_av2_scenario
from test_resume import _assert_same_result, _load, _version

ROOT = Path(__file__).resolve().parents[1]
NUM_TRAIN = 6  # 3 batches per rank in the one epoch (batch size 1, two ranks)
KILL_STEP = 2  # mid-epoch; the checkpoint of step 2 is on disk
DEAD_RANK_EXIT_S = 30.0  # measured: the survivor stops 0.3 s after the kill; the bound leaves room for a busy machine
HANG_TIMEOUT_S = 3.0
JOIN_S = 60.0  # a rank still running after this hangs: the test fails instead of waiting for torch's 30 minutes
DEAD_RANKS = pytest.mark.xdist_group("dead_rank")  # one pytest-xdist worker builds the cache and the reference run
AUGMENTED = {"shuffle": True, "flip_p": 0.5, "agent_occlusion_ratio": 0.3, "lane_occlusion_ratio": 0.3}


class StopRankAtStep(Callback):
    """At the start of the batch after ``step`` optimizer steps, rank ``rank`` writes the time to ``path`` and
    sends itself ``signal_name`` (``"SIGKILL"``: it dies, ``"SIGSTOP"``: it hangs); with ``workers``, it kills its
    loader worker processes instead."""

    def __init__(
        self, step: int, path: str, rank: int = 0, signal_name: str = "SIGKILL", workers: bool = False
    ) -> None:
        self.step, self.path, self.rank, self.signal_name, self.workers = step, path, rank, signal_name, workers

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        if trainer.global_step != self.step or trainer.global_rank != self.rank:
            return
        targets = [child.pid for child in multiprocessing.active_children()] if self.workers else [os.getpid()]
        Path(self.path).write_text(f"{time.time()} {targets}")
        for pid in targets:
            os.kill(pid, getattr(signal, self.signal_name))


class RecordRankBatches(RecordBatches):
    """:class:`resume_helpers.RecordBatches` into ``<path>.rank<global rank>``."""

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        self.path = f"{self.path}.rank{trainer.global_rank}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Job:
    """Generated scenes (cache built once), and ``gamdtp fit`` on ``world_size`` forked ranks."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.root = tmp / "av2"
        for i in range(NUM_TRAIN):  # copies of one scene: their augmentations differ (flip, occlusion digests)
            write_av2_scenario(
                self.root / "train", scenario_id=f"scene{i}", seed=3, num_other_agents=2, num_lanes_across=1
            )
        for i in range(2):  # one validation scene per rank
            write_av2_scenario(
                self.root / "val", scenario_id=f"val{i}", seed=4 + i, num_other_agents=2, num_lanes_across=1
            )
        self.batches = tmp / "batches"
        self.batches.mkdir()
        for split in ("train", "val"):  # built here: rank 0 building it would keep rank 1 waiting at a barrier
            self.command(["preprocess", "--dataset", "av2", "--root", str(self.root), "--split", split, "--quiet"])
        forked.preload()  # imported once here, not in every forked rank

    def command(self, argv: list[str]) -> None:
        from gamdtp.cli import main

        flags = ["--cache-dir", str(self.tmp / "cache"), "--num-historical-steps", "8", "--num-future-steps", "8"]
        assert main([*argv, *flags, "--num-workers", "0"]) == 0

    def _overlay(self, name: str, callbacks: list[dict], num_workers: int) -> Path:
        overlay = {
            "seed_everything": 11,
            "trainer": {
                "max_epochs": 1,
                "log_every_n_steps": 1,
                "num_sanity_val_steps": 0,
                "enable_progress_bar": False,
                "enable_model_summary": False,
                "callbacks": [
                    {
                        "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                        "init_args": {"every_n_train_steps": 1, "save_last": True},
                    },
                    *callbacks,
                ],
            },
            "model": {
                "init_args": {
                    "num_modes": 2,
                    "dropout": 0.0,
                    "history_window": 8,
                    "prediction_window": 8,
                    "max_epochs": 1,
                    "warmup_epochs": 0.5,
                }
            },
            "data": {
                "num_historical_steps": 8,
                "num_future_steps": 8,
                "train_batch_size": 1,
                "val_batch_size": 1,
                "num_workers": num_workers,
                "preprocess_workers": 0,
                "preprocess": False,
                **AUGMENTED,
            },
        }
        path = self.tmp / f"overlay_{name}.yaml"
        path.write_text(yaml.safe_dump(overlay))
        return path

    def fit(
        self,
        run_dir: Path,
        *,
        world_size: int = 2,
        stop: dict | None = None,
        ckpt_path: str | None = None,
        num_workers: int = 0,
        extra: tuple[str, ...] = (),
        grace_s: float = DEAD_RANK_EXIT_S,
    ) -> list[tuple[int | None, str, float]]:
        """Run the job; ``(exit status or None if it still ran, output, time.time() at its end)`` of each rank (once
        a rank failed, the others are given ``grace_s`` seconds to stop)."""
        name = run_dir.name if ckpt_path is None else f"{run_dir.name}_resumed"
        callbacks = [
            {"class_path": "test_dead_rank.RecordRankBatches", "init_args": {"path": str(self.batches / name)}}
        ]
        if stop is not None:
            callbacks.append({"class_path": "test_dead_rank.StopRankAtStep", "init_args": stop})
        argv = [
            "fit",
            "--config", str(ROOT / "configs" / "av2.yaml"),
            "--config", str(ROOT / "configs" / "cpu_tiny.yaml"),
            "--config", str(self._overlay(name, callbacks, num_workers)),
            "--data.root", str(self.root),
            "--data.cache_dir", str(self.tmp / "cache"),
            "--trainer.default_root_dir", str(run_dir),
            "--trainer.devices", str(world_size),
            *(["--trainer.strategy", "ddp"] if world_size > 1 else []),
            *(["--ckpt_path", ckpt_path] if ckpt_path else []),
            *extra,
        ]  # fmt: skip
        port = str(_free_port())
        processes, logs = [], []
        start = time.monotonic()
        for rank in range(world_size):
            env = {"GAMDTP_DEBUG": ""}
            if world_size > 1:
                env |= {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port, "WORLD_SIZE": str(world_size)}
                env |= {"NODE_RANK": "0", "LOCAL_RANK": str(rank)}
            logs.append(self.tmp / f"{name}.rank{rank}.log")
            processes.append(forked.start(argv, logs[-1], self.tmp, env))
        ended = self._wait(processes, start + JOIN_S, grace_s)
        for process in processes:  # a rank that still runs (hangs, or was stopped) goes now
            if process.exitcode is None:
                os.kill(process.pid, signal.SIGKILL)
                process.join()
        return [
            (ended.get(i, (None, 0.0))[0], log.read_text(), ended.get(i, (None, 0.0))[1]) for i, log in enumerate(logs)
        ]

    @staticmethod
    def _wait(processes: list[Any], deadline: float, grace_s: float) -> dict[int, tuple[int, float]]:
        """``{rank: (exit status, time.time() at its end)}`` of the ranks that end before ``deadline``
        (``time.monotonic()``) or, once one failed, within ``grace_s`` after it."""
        ended: dict[int, tuple[int, float]] = {}
        while len(ended) < len(processes) and time.monotonic() < deadline:
            pending = {process.sentinel: rank for rank, process in enumerate(processes) if rank not in ended}
            ready = multiprocessing.connection.wait(list(pending), timeout=deadline - time.monotonic())
            for sentinel in ready:
                processes[pending[sentinel]].join()
                ended[pending[sentinel]] = (processes[pending[sentinel]].exitcode, time.time())
            if any(code != 0 for code, _ in ended.values()):
                deadline = min(deadline, time.monotonic() + grace_s)
        return ended

    def recorded(self, name: str, rank: int) -> list[tuple[int, str, str]]:
        """``(global step, scenario ids, digest)`` of every batch rank ``rank`` of run ``name`` trained."""
        lines = (self.batches / f"{name}.rank{rank}").read_text().split("\n")
        return [(int(step), scene, digest) for step, scene, digest in (line.split() for line in lines if line)]


def _error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("gamdtp fit: error:")]


def _checked(results: list[tuple[int | None, str, float]]) -> None:
    for code, output, _ in results:
        assert code == 0, output[-4000:]


@pytest.fixture(scope="module")
def job(tmp_path_factory: pytest.TempPathFactory) -> Job:
    return Job(tmp_path_factory.mktemp("dead_rank"))


@pytest.fixture(scope="module")
def full_run(job: Job) -> Path:
    """The uninterrupted two-process run."""
    run_dir = job.tmp / "full"
    _checked(job.fit(run_dir))
    return run_dir


@pytest.mark.slow
@DEAD_RANKS
def test_killed_rank_stops_the_job_with_one_line_and_resumes(job: Job, full_run: Path) -> None:
    """Rank 1 SIGKILLed mid-epoch: rank 0 stops at once with one line naming the checkpoint to continue from, and
    ``--ckpt_path last`` on both ranks ends as the uninterrupted run, each rank training the batches it would have."""
    run_dir, stamp = job.tmp / "killed", job.tmp / "killed.stamp"
    (rank0, output, ended), (rank1, _, _) = job.fit(run_dir, stop={"step": KILL_STEP, "path": str(stamp), "rank": 1})
    assert rank1 == -signal.SIGKILL
    assert rank0 == 1, output[-4000:]
    assert ended - float(stamp.read_text().split()[0]) < DEAD_RANK_EXIT_S
    assert "Traceback" not in output, output[-4000:]
    (line,) = _error_lines(output)
    # then the backend's message: gloo's "Connection closed by peer [127.0.0.1]:<port>" (or, by timing, another)
    assert re.search(r"^gamdtp fit: error: rank 0 of 2 lost another rank of the job, which died: .+\) \(.+\); ", line)
    checkpoint = _version(run_dir, 0) / "checkpoints" / "last.ckpt"
    assert f"continue from {checkpoint} with --ckpt_path last" in line
    assert _load(checkpoint)["global_step"] == KILL_STEP
    assert max(step for step, _, _ in job.recorded("killed", 0)) == KILL_STEP

    _checked(job.fit(run_dir, ckpt_path="last"))
    for rank in range(2):
        expected = [entry for entry in job.recorded("full", rank) if entry[0] > KILL_STEP]
        assert job.recorded("killed_resumed", rank) == expected, f"rank {rank} trained other batches"
    _assert_same_result(_version(run_dir, 1), _version(full_run, 0))


@pytest.mark.slow
@DEAD_RANKS
def test_hanging_rank_stops_the_job_after_ddp_timeout(job: Job) -> None:
    """Rank 1 SIGSTOPped: rank 0 waits ``--ddp_timeout`` (3 s here), not torch's 30 minutes, then one line."""
    stamp = job.tmp / "hang.stamp"
    stop = {"step": 1, "path": str(stamp), "rank": 1, "signal_name": "SIGSTOP"}
    extra = ("--ddp_timeout", f"{HANG_TIMEOUT_S:g}")
    (rank0, output, ended), (rank1, _, _) = job.fit(job.tmp / "hang", stop=stop, extra=extra, grace_s=1.0)
    assert rank0 == 1, output[-4000:]
    assert rank1 is None, "the stopped rank cannot exit"
    (line,) = _error_lines(output)
    assert f"rank 0 of 2 waited longer than the process group's timeout ({HANG_TIMEOUT_S:g} s, --ddp_timeout)" in line
    waited = ended - float(stamp.read_text().split()[0])
    assert HANG_TIMEOUT_S - 0.5 < waited < HANG_TIMEOUT_S + DEAD_RANK_EXIT_S, waited


@pytest.mark.slow
@DEAD_RANKS
def test_killed_loader_worker_is_one_line(job: Job) -> None:
    """One process, two loader workers SIGKILLed mid-epoch (as the out-of-memory killer does): one line, status 1."""
    stamp = job.tmp / "workers.stamp"
    stop = {"step": 2, "path": str(stamp), "workers": True}
    ((code, output, _),) = job.fit(
        job.tmp / "workers", world_size=1, stop=stop, num_workers=2, extra=("--trainer.limit_val_batches", "0")
    )
    assert code == 1, output[-4000:]
    assert "Traceback" not in output, output[-4000:]
    (line,) = _error_lines(output)
    assert "a data loader worker process was lost: DataLoader worker (pid" in line, line
    assert "continue from" in line and "--ckpt_path last" in line


def test_ddp_loader_splits_each_pass_and_resumes_each_share() -> None:
    """Two ranks of the training loader share a pass without overlap (padded by wrapping to equal batch counts),
    with the samples and seeds of the one-device pass; Lightning keeps their ``DistributedSampler``; a rank's
    share resumes mid-pass from the state rank 0 saved."""
    from torch.utils.data import DistributedSampler

    from datamodules.loader import ResumableDataLoader, SeededSamples

    class Draws(torch.utils.data.Dataset):
        """Item ``i``: ``i`` and a draw of the global generator (under the sample's seed)."""

        def __len__(self) -> int:
            return 7

        def __getitem__(self, index: int) -> torch.Tensor:
            return torch.tensor([float(index), float(torch.rand(()))], dtype=torch.float64)

    def loader(**kwargs: Any) -> ResumableDataLoader:
        torch.manual_seed(5)
        return ResumableDataLoader(Draws(), batch_size=2, shuffle=True, **kwargs)

    def keys(batches: Any) -> list[tuple[float, float]]:
        """``(index, draw)`` of every sample."""
        return [tuple(row.tolist()) for batch in batches for row in batch.view(-1, 2)]

    one = keys(loader())
    ranks = [loader(num_replicas=2, rank=rank) for rank in range(2)]
    shares = [keys(rank) for rank in ranks]
    assert all(isinstance(rank.sampler, DistributedSampler) for rank in ranks)
    assert [len(rank) for rank in ranks] == [2, 2] and [len(share) for share in shares] == [4, 4]
    assert sorted(shares[0] + shares[1][:-1]) == sorted(one)  # the wrapped sample comes last, on rank 1
    assert shares[1][-1][0] == one[0][0] and shares[0][0] == one[0]
    assert isinstance(ranks[0].dataset, SeededSamples)

    interrupted, resumed = loader(num_replicas=2, rank=0), loader(num_replicas=2, rank=1)
    batches = iter(interrupted)
    next(batches)
    resumed.load_state_dict(interrupted.state_dict())
    assert keys(resumed) == shares[1][2:]
    with pytest.raises(ValueError, match="rank 2 is not one of the 2 ranks"):
        loader(num_replicas=2, rank=2)


def test_ddp_timeout_sets_the_strategy_timeout() -> None:
    """``--ddp_timeout`` (default :data:`gamdtp.preemption.DDP_TIMEOUT_S`, not torch's 30 minutes) is the DDP
    process group's timeout; a strategy given with its own timeout keeps it."""
    from datetime import timedelta

    from gamdtp.lightning_cli import build
    from gamdtp.preemption import DDP_TIMEOUT_S

    base = ["--config", str(ROOT / "configs" / "av2.yaml"), "--config", str(ROOT / "configs" / "cpu_tiny.yaml")]
    base += ["--trainer.devices", "2", "--trainer.logger", "false", "--trainer.enable_progress_bar", "false"]
    assert build(base).trainer.strategy._timeout == timedelta(seconds=DDP_TIMEOUT_S) <= timedelta(minutes=10)
    own = [
        "--trainer.strategy", "lightning.pytorch.strategies.DDPStrategy",
        "--trainer.strategy.timeout", "0:00:42",
        "--ddp_timeout", "7.5",
    ]  # fmt: skip
    assert build([*base, *own]).trainer.strategy._timeout == timedelta(seconds=42)


def test_lost_process_reasons_are_one_line() -> None:
    """The messages gloo and the loader raise when a rank or a worker is lost, and nothing else."""
    from gamdtp.preemption import lost_process_reason

    closed = RuntimeError(
        "[/pytorch/third_party/gloo/gloo/transport/tcp/pair.cc:553] Connection closed by peer [127.0.0.1]:36749. "
        "This is typically caused by a remote worker crashing. Check the logs of the remote worker."
    )
    assert lost_process_reason(closed, "rank 1 of 2") == (
        "rank 1 of 2 lost another rank of the job, which died: see that rank's own output (killed, out of memory, "
        "its node lost) (gloo: Connection closed by peer [127.0.0.1]:36749)"
    )
    timed_out = RuntimeError(
        "[/pytorch/third_party/gloo/gloo/transport/tcp/unbound_buffer.cc:78] Timed out waiting 3000ms for recv"
    )
    assert "waited longer than the process group's timeout (3 s, --ddp_timeout)" in lost_process_reason(
        timed_out, "rank 0 of 2", 3.0
    )
    worker = RuntimeError("DataLoader worker (pid 8717) is killed by signal: Killed. ")
    wrapped = ValueError("in a callback")
    wrapped.__cause__ = worker
    assert lost_process_reason(wrapped).startswith(
        "a data loader worker process was lost: DataLoader worker (pid 8717) is killed by signal: Killed (killed from"
    )
    assert lost_process_reason(RuntimeError("CUDA out of memory")) is None
    assert lost_process_reason(ValueError("Connection closed by peer")) is None
