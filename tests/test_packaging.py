"""The repository's own contract: CI runs the README's test command, the CLI dispatches."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    quick_start = text.split("## Quick start", 1)[1]
    return re.findall(r"```bash\n(.+?)\n```", quick_start, flags=re.S)


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    commands = _readme_commands()
    assert len(commands) >= 2, "the Quick start must have two commands"
    test_command = commands[1].strip()
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines


def test_cli_lists_commands_and_rejects_unknown() -> None:
    result = subprocess.run([sys.executable, "-m", "gamdtp", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "preprocess" in result.stdout
    result = subprocess.run([sys.executable, "-m", "gamdtp", "no-such-command"], capture_output=True, text=True)
    assert result.returncode == 2 and "unknown command" in result.stderr


def test_missing_extra_names_the_extra() -> None:
    from datamodules._optional import MissingExtraError, require

    try:
        require("gamdtp_no_such_module", "the test")
    except MissingExtraError as error:
        assert "pip install 'gamdtp[gamdtp_no_such_module]'" in str(error)
    else:
        raise AssertionError("require() did not raise")


def test_readme_python_examples_run() -> None:
    blocks = re.findall(r"```python\n(.+?)\n```", (ROOT / "README.md").read_text(), flags=re.S)
    assert blocks, "the README has no Python example"
    for block in blocks:
        namespace: dict[str, object] = {}
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own documentation
    out = namespace["out"]
    assert tuple(out.shape) == (100, 64)  # type: ignore[attr-defined]
