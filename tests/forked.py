"""``gamdtp`` commands in a forked copy of the test process, for the tests that kill, stop or signal a run.

A forked process is what a new ``gamdtp`` process is to these tests (its own pid, process group, signal
handlers, environment, working folder and output), without a new interpreter's start-up: importing the CLI
(torch, Lightning, PyG) costs about 7 s of CPU here, the command itself often less. The modules are imported
here once, before the first fork (:func:`preload`).
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import signal
import subprocess
import sys
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

FORK = multiprocessing.get_context("fork")


def preload() -> None:
    """Import what a ``gamdtp`` command imports, in this process (each forked copy then has it)."""
    import gamdtp.cli  # noqa: F401
    import gamdtp.lightning_cli  # noqa: F401


def _as_a_new_process(new_session: bool) -> None:
    """Undo what this process set up that a new interpreter would not have: pytest's log handlers on the root
    logger (a new process's warnings go to stderr), signal handlers, this process's multiprocessing forkserver
    (not the copy's child: the copy starts its own); ``new_session``: its own process group, as
    ``subprocess``'s ``start_new_session`` gives."""
    if new_session:
        os.setsid()
    for name in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
        signal.signal(name, signal.SIG_DFL)
    logging.root.handlers.clear()
    logging.root.setLevel(logging.WARNING)
    multiprocessing.forkserver._forkserver.__init__()  # the state of a new process's (no server started)


def _child(argv: Sequence[str], env: Mapping[str, str], log: str, cwd: str, new_session: bool) -> None:
    """The forked process: ``gamdtp <argv>`` with ``env`` over this environment, one intra-op thread (what
    ``OMP_NUM_THREADS=1`` gives a new process), its output in ``log``; exits with the command's status."""
    _as_a_new_process(new_session)
    stream = open(log, "w", buffering=1)  # noqa: SIM115 - open until os._exit
    os.dup2(stream.fileno(), 1)
    os.dup2(stream.fileno(), 2)
    sys.stdout = sys.stderr = stream
    os.chdir(cwd)
    for name in ("PL_GLOBAL_SEED", "PL_SEED_WORKERS"):  # as a new process starts: no seed of this one
        os.environ.pop(name, None)
    os.environ.update(env)
    code = 1
    try:
        import torch

        from gamdtp.cli import main

        torch.set_num_threads(1)
        code = main(list(argv))
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    except BaseException:  # noqa: BLE001 - printed, as an uncaught exception would be
        traceback.print_exc()
    finally:
        stream.flush()
        os._exit(code)


def start(
    argv: Sequence[str], log: Path, cwd: Path, env: Mapping[str, str] | None = None, new_session: bool = True
) -> Any:  # noqa: ANN401 - a multiprocessing Process
    """A forked ``gamdtp <argv>``, started (``.pid``, ``.exitcode``: the negative signal number when a signal
    ended it, as :class:`subprocess.Popen`'s ``returncode``)."""
    preload()
    process = FORK.Process(target=_child, args=(list(argv), dict(env or {}), str(log), str(cwd), new_session))
    process.start()
    return process


def wait(process: Any, timeout: float) -> int:  # noqa: ANN401
    """The exit status of ``process`` (killed with its group after ``timeout`` s: a hung run fails the test)."""
    if not multiprocessing.connection.wait([process.sentinel], timeout=timeout):
        os.killpg(process.pid, signal.SIGKILL)
        process.join()
        raise TimeoutError(f"gamdtp did not end within {timeout} s")
    process.join()
    return process.exitcode


def run(
    argv: Sequence[str],
    log: Path,
    cwd: Path,
    env: Mapping[str, str] | None = None,
    timeout: float = 300.0,
    new_session: bool = True,
) -> subprocess.CompletedProcess[str]:
    """``gamdtp <argv>`` forked and waited for: its status and its output (stdout and stderr, both in ``log``)
    as ``stderr``."""
    process = start(argv, log, cwd, env, new_session)
    code = wait(process, timeout)
    return subprocess.CompletedProcess(list(argv), code, "", log.read_text())


def _script_child(code: str, env: Mapping[str, str], out: int, err: str) -> None:
    """The forked process of :class:`Script`: ``code`` run as ``python -c`` runs it, stdout into the pipe ``out``,
    stderr into the file ``err``; exits with 0, the ``SystemExit`` status, or 1 on an exception."""
    _as_a_new_process(new_session=True)
    errors = open(err, "w", buffering=1)  # noqa: SIM115 - open until os._exit
    os.dup2(out, 1)
    os.dup2(errors.fileno(), 2)
    sys.stdout, sys.stderr = os.fdopen(1, "w", buffering=1), errors
    os.environ.update(env)
    status = 0
    try:
        import torch

        torch.set_num_threads(1)
        exec(compile(code, "<script>", "exec"), {"__name__": "__main__"})  # noqa: S102 - the test's own script
    except SystemExit as exit_:
        status = exit_.code if isinstance(exit_.code, int) else 1
    except BaseException:  # noqa: BLE001
        traceback.print_exc()
        status = 1
    finally:
        sys.stdout.flush()
        errors.flush()
        os._exit(status)


class Script:
    """A Python script run by a forked copy of this process, as ``subprocess.Popen([python, "-c", code],
    stdout=PIPE, stderr=PIPE, text=True)`` runs it: ``pid``, ``stdout`` (a text stream), :meth:`poll`, :meth:`communicate`,
    ``returncode``. Its stderr goes to ``err`` (a file path) and is returned by :meth:`communicate`."""

    def __init__(self, code: str, err: Path, env: Mapping[str, str] | None = None) -> None:
        read, write = os.pipe()
        self.err = err
        self.process = FORK.Process(target=_script_child, args=(code, dict(env or {}), write, str(err)))
        self.process.start()
        os.close(write)
        self.stdout = os.fdopen(read, "r")
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    def poll(self) -> int | None:
        if self.process.exitcode is not None:
            self.process.join()
            self.returncode = self.process.exitcode
        return self.returncode

    def communicate(self, timeout: float) -> tuple[str, str]:
        """The rest of its stdout and its whole stderr, once it ended (killed after ``timeout`` s)."""
        self.returncode = wait(self.process, timeout)
        out = self.stdout.read()
        self.stdout.close()
        return out, self.err.read_text()
