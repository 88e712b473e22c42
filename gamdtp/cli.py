"""The ``gamdtp`` command: one entry point, one sub-command per job.

Each sub-command lives in its own module and is imported only when it is used, so ``gamdtp --help``
is instant and a missing optional dependency only affects the command that needs it.

A known user error (a config file that is not valid YAML or has an unknown key or a value of the
wrong type, a data root or checkpoint that does not exist, a checkpoint that the safe loader
refuses, a cache that is not ready or busy, a folder that cannot be written) prints one line to stderr, ``gamdtp <command>: error: ...``,
saying what to fix, and exits with status 2 (1 for unreadable data); ``GAMDTP_DEBUG=1`` shows the
traceback instead. Config files are read with a safe YAML loader: ``!!python/...`` tags are refused.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import os
import pickle
import re
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

# sub-command -> ("module:function", one-line help). Each function takes the remaining argv and
# returns an exit code.
COMMANDS: dict[str, tuple[str, str]] = {
    "fit": ("gamdtp.lightning_cli:main_fit", "train a model (Lightning CLI)"),
    "validate": ("gamdtp.lightning_cli:main_validate", "evaluate on the validation split (Lightning CLI)"),
    "test": ("gamdtp.lightning_cli:main_test", "evaluate on the test split (Lightning CLI)"),
    "predict": ("gamdtp.lightning_cli:main_predict", "predict and write leaderboard files (Lightning CLI)"),
    "preprocess": ("datamodules.preprocess:main", "convert raw dataset files into the graph cache"),
    "validate-submission": ("gamdtp.submission.validate:main", "check a leaderboard file before upload"),
    "demo": ("gamdtp.demo:main", "run the end-to-end demo"),
    "plot": ("gamdtp.viz.cli:main", "draw scenes and predictions into PNG files"),
    "export": ("gamdtp.export.cli:main", "export a checkpoint as ONNX or a PT2 (AOTInductor) package"),
}
LIGHTNING_COMMANDS = frozenset({"fit", "validate", "test", "predict"})
DEBUG_VARIABLE = "GAMDTP_DEBUG"
_CKPT_KEYWORDS = frozenset({"last", "best", "hpc", "registry"})  # Lightning's named checkpoints
_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT})


class UserError(Exception):
    """A mistake in the command line, a config or the data that the user can fix (one-line message)."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: gamdtp <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `gamdtp <command> --help` for the options of one command."]
    return "\n".join(lines)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _option_values(argv: Sequence[str], names: tuple[str, ...]) -> list[str]:
    """Values of ``--name value`` / ``--name=value`` options in ``argv``."""
    values = []
    for i, arg in enumerate(argv):
        if arg in names and i + 1 < len(argv):
            values.append(argv[i + 1])
        elif "=" in arg and arg.split("=", 1)[0] in names:
            values.append(arg.split("=", 1)[1])
    return values


def check_config_file(path: str) -> None:
    """Raise :class:`UserError` unless ``path`` is a readable file of safe, valid YAML."""
    import yaml

    file = Path(path).expanduser()
    if not file.is_file():
        raise UserError(f"config file {path} does not exist; pass the path of a YAML config")
    try:
        yaml.safe_load(file.read_text())
    except yaml.constructor.ConstructorError as error:
        mark = error.problem_mark
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise UserError(
            f"config file {path}{where}: {_one_line(error.problem or error)}; configs are plain YAML read with a "
            "safe loader, remove the tag"
        ) from error
    except yaml.YAMLError as error:
        mark, context = getattr(error, "problem_mark", None), getattr(error, "context_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = _one_line(getattr(error, "problem", None) or error)
        if context is not None and getattr(error, "context", None):
            problem += f"; {error.context} started at line {context.line + 1}, column {context.column + 1}"
        raise UserError(f"config file {path}{where}: invalid YAML ({problem}); fix the syntax") from error
    except (OSError, UnicodeDecodeError) as error:
        raise UserError(f"config file {path} cannot be read ({_one_line(error)})") from error


def check_lightning_arguments(argv: Sequence[str]) -> None:
    """Cheap checks of a Lightning command line before the (slow) CLI starts: the ``--config``
    files and a ``--ckpt_path`` that names a local file."""
    for path in _option_values(argv, ("--config", "-c")):
        check_config_file(path)
    for ckpt in _option_values(argv, ("--ckpt_path",)):
        if ckpt in _CKPT_KEYWORDS or ckpt in ("null", "None", "") or "://" in ckpt:
            continue
        if not Path(ckpt).expanduser().is_file():
            raise UserError(
                f"checkpoint {ckpt} does not exist; pass the path of a .ckpt file (or --ckpt_path last to resume "
                "the latest checkpoint of trainer.default_root_dir)"
            )


def _parse_error_message(message: str) -> str:
    """jsonargparse's (multi-line) parse error as one line that says what to fix."""
    key = re.match(r'Parser key "([^"]+)":', message)
    given = re.search(r"(?:Given|Got) value: (.*)", message)
    if key:
        expected = re.findall(r"Expected a <class '([^']+)'>", message)
        detail = f"expected {' or '.join(expected)}" if expected else _one_line(message.split(":", 1)[1])[:200]
        value = f" {given.group(1).strip()!r}" if given else ""
        return f"invalid value{value} for {key.group(1)} ({detail}); fix it in the config or on the command line"
    unknown = re.search(r"does not accept options? (.*)", message)
    if unknown:
        return (
            f"unknown option {_one_line(unknown.group(1))} (in a config file or on the command line); check the "
            "spelling, `gamdtp <command> --help` lists the options"
        )
    return _one_line(message)


class _ParseError(Exception):
    """A jsonargparse parse error, raised instead of printing the usage and exiting."""


@contextlib.contextmanager
def _raising_parse_errors() -> Iterator[None]:
    """Make the top-level jsonargparse parsers raise :class:`_ParseError` instead of exiting.

    Parsers built with ``exit_on_error=False`` (jsonargparse's inner ones) are left alone.
    """
    import jsonargparse

    original = jsonargparse.ArgumentParser.error

    def error(self, message: str, ex: Exception | None = None):  # noqa: ANN202 - NoReturn
        if self.exit_on_error:
            raise _ParseError(message) from ex
        return original(self, message, ex)

    jsonargparse.ArgumentParser.error = error  # type: ignore[method-assign]
    try:
        yield
    finally:
        jsonargparse.ArgumentParser.error = original  # type: ignore[method-assign]


def _user_error(error: BaseException, argv: Sequence[str]) -> UserError | None:
    """The :class:`UserError` for a known user error raised by a command, else ``None``."""
    from datamodules._optional import MissingExtraError
    from datamodules.atomic import UnwritableFolderError

    if isinstance(error, UserError):
        return error
    if isinstance(error, (_ParseError, argparse.ArgumentError)):  # the latter from parsers with exit_on_error=False
        return UserError(_parse_error_message(str(error)))
    if isinstance(error, pickle.UnpicklingError):
        ckpt = _option_values(argv, ("--ckpt_path",))
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        reason = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), lines[0] if lines else "")
        what = f"checkpoint {ckpt[-1]}" if ckpt else "a file"
        return UserError(
            f"{what} was refused by the safe loader (torch.load(weights_only=True)); it holds arbitrary Python "
            f"objects and may be a crafted file, nothing in it was run: {_one_line(reason)}"
        )
    if isinstance(error, MissingExtraError):
        return UserError(_one_line(error))
    export = sys.modules.get("gamdtp.export.formats")
    if export is not None and isinstance(error, export.ExportError):
        return UserError(_one_line(error))
    if isinstance(error, UnwritableFolderError):
        return UserError(_one_line(error), status=1)
    if isinstance(error, OSError) and error.errno in _DISK_ERRNOS:  # a full / read-only disk under a library
        return UserError(_one_line(f"cannot write {error.filename or 'a file'}: {error.strerror}"), status=1)
    data_errors: tuple[type[BaseException], ...] = ()
    if "datamodules.cache_build" in sys.modules:
        from datamodules.cache import CacheFileError
        from datamodules.cache_build import CacheNotReadyError
        from datamodules.cache_locks import CacheBusyError
        from datamodules.errors import ScenarioReadError

        data_errors = (CacheFileError, CacheNotReadyError, ScenarioReadError, CacheBusyError)
    if data_errors and isinstance(error, data_errors):
        notes = "; ".join(getattr(error, "__notes__", []))
        return UserError(_one_line(f"{error}{'; ' + notes if notes else ''}"), status=1)
    if isinstance(error, (FileNotFoundError, NotADirectoryError)):
        return UserError(_one_line(error))
    lightning = sys.modules.get("lightning.fabric.utilities.exceptions")
    if lightning is not None and isinstance(error, lightning.MisconfigurationException):
        return UserError(f"{_one_line(error)}; fix the trainer options in the config")
    return None


def _run(command: str, rest: list[str]) -> int:
    lightning = command in LIGHTNING_COMMANDS
    if lightning and not {"-h", "--help"} & set(rest):
        check_lightning_arguments(rest)
    target, _ = COMMANDS[command]
    module_name, function_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name and module_name.startswith(error.name):
            print(f"gamdtp: the command {command!r} is not available in this version", file=sys.stderr)
            return 2
        raise
    if not lightning:
        return int(getattr(module, function_name)(rest) or 0)
    with _raising_parse_errors():
        return int(getattr(module, function_name)(rest) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(_usage())
        return 0
    if args[0] == "--version":
        from gamdtp import __version__

        print(__version__)
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(f"gamdtp: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        return _run(command, rest)
    except Exception as error:
        if os.environ.get(DEBUG_VARIABLE):
            raise
        user_error = _user_error(error, rest)
        if user_error is None:
            raise
        print(f"gamdtp {command}: error: {user_error} (set {DEBUG_VARIABLE}=1 for the traceback)", file=sys.stderr)
        return user_error.status


if __name__ == "__main__":
    sys.exit(main())
