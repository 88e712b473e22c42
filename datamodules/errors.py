"""Errors shared by every dataset reader.

A reader that cannot turn its input into a correct :class:`~datamodules.scenario.RawScenario` raises
:class:`ScenarioReadError` (a ``ValueError``) naming the file and the problem; it never returns a
silently wrong record. A scenario that is deliberately left out for a documented reason (for
example an INTERACTION case with no agent to predict) raises :class:`ScenarioSkipped` instead, so
that the preprocessing step can count the skip and report it at the end.
"""

from __future__ import annotations

from os import PathLike


class ScenarioReadError(ValueError):
    """A raw scenario file is missing, unreadable or inconsistent.

    Attributes:
        path: the file (or folder) that could not be read.
        reason: what is wrong with it, in words.
    """

    def __init__(self, path: str | PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.path, self.reason))


class ScenarioSkipped(Exception):
    """A scenario is left out on purpose, for a documented reason; callers count and report it.

    Attributes:
        path: the file (or folder) of the skipped scenario.
        reason: why it is skipped (a short, stable phrase so that skips can be grouped).
    """

    def __init__(self, path: str | PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: skipped: {reason}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.path, self.reason))
