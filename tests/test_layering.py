"""The package layering: ``gamdtp`` builds on ``datamodules``, never the other way round."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_IMPORT_ALL_WITHOUT_GAMDTP = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    sys.modules["gamdtp"] = None  # any `import gamdtp...` now raises ImportError
    import datamodules
    names = [info.name for info in pkgutil.walk_packages(datamodules.__path__, "datamodules.")]
    for name in names:
        importlib.import_module(name)
    leaked = sorted(name for name in sys.modules if name.split(".")[0] == "gamdtp" and sys.modules[name] is not None)
    assert not leaked, leaked
    print(len(names))
    """
)


@pytest.mark.slow
def test_datamodules_imports_nothing_from_gamdtp() -> None:
    """Every module of ``datamodules`` imports with ``gamdtp`` made unimportable."""
    result = subprocess.run(
        [sys.executable, "-c", _IMPORT_ALL_WITHOUT_GAMDTP],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    expected = {path.relative_to(ROOT) for path in (ROOT / "datamodules").rglob("*.py") if path.name != "__init__.py"}
    assert int(result.stdout.split()[-1]) >= len(expected)  # the walk reached every module


def test_the_guard_catches_an_import_of_gamdtp() -> None:
    """The guard of the test above does refuse ``gamdtp`` (so a module importing it would fail there)."""
    script = 'import sys\nsys.modules["gamdtp"] = None\nimport gamdtp.network\n'
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode != 0 and "ModuleNotFoundError" in result.stderr


MAX_MODULE_LINES = 600
"""A datamodules module longer than this holds more than one job: split it (docs/ARCHITECTURE.md)."""


def test_datamodules_modules_stay_small() -> None:
    long = {
        str(path.relative_to(ROOT)): count
        for path in (ROOT / "datamodules").rglob("*.py")
        if (count := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"
