"""Functions run in children forked from a copy of the test process taken before any test ran.

A child forked from the test process itself inherits whatever the tests before it left: objects that other tests
keep alive (caches, registries) can be released halfway through the child's run, and a measurement of the child's
memory then moves with the order of the tests (``tests/test_steady_memory.py`` saw its heap fall 0.98 MiB halfway
through a run in a full suite, and pass alone). :class:`CleanForks` forks a server process once, when the session's
tests are collected (the modules imported, no test run); each :meth:`CleanForks.run` forks a child from that server,
so every child starts from the same state whatever ran before.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import traceback
from collections.abc import Callable
from typing import Any


def _serve(requests: multiprocessing.connection.Connection) -> None:
    """The server: forks one child per request (``(function, args)``), replies with its pid and then with its exit
    status and the traceback it failed with (``""`` when it did not; the child's ``function(*args)`` result comes
    back through what it writes); ends with its connection."""
    while True:
        try:
            function, args = requests.recv()
        except EOFError:  # the test process has gone
            os._exit(0)
        failure, child_failure = multiprocessing.Pipe(duplex=False)
        pid = os.fork()
        if pid == 0:
            requests.close()
            failure.close()
            code, error = 1, ""
            try:
                function(*args)
                code = 0
            except BaseException:  # noqa: BLE001 - sent back for the test's report
                error = traceback.format_exc()
            finally:
                child_failure.send(error)
                os._exit(code)
        child_failure.close()
        requests.send(pid)
        try:
            error = failure.recv()  # before waiting: a long traceback fills the pipe until it is read
        except EOFError:  # killed before it could say
            error = ""
        failure.close()
        _, status = os.waitpid(pid, 0)
        requests.send((os.waitstatus_to_exitcode(status), error))


class CleanForks:
    """A server process forked now; :meth:`run` runs a function in a child forked from it.

    The server is forked with ``os.fork`` (not as a ``multiprocessing`` child, which this process would wait for at
    exit): it ends when this process's end of their connection closes, at the latest when this process exits."""

    def __init__(self) -> None:
        self._requests, server_end = multiprocessing.Pipe()
        pid = os.fork()
        if pid == 0:
            self._requests.close()
            _serve(server_end)
        server_end.close()
        self._server = pid

    def run(self, function: Callable[..., Any], args: tuple, timeout: float) -> tuple[int, str]:
        """``function(*args)`` in a child forked from the server; its exit status (``-9`` when it ran past
        ``timeout`` seconds and was killed) and the traceback of what it raised (``""`` if nothing)."""
        self._requests.send((function, args))
        pid = self._requests.recv()
        if not self._requests.poll(timeout):
            os.kill(pid, signal.SIGKILL)
        return self._requests.recv()

    def close(self) -> None:
        """End the server and reap it."""
        self._requests.close()
        os.waitpid(self._server, 0)
