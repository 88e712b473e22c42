"""The ``gamdtp`` command: one entry point, one sub-command per job.

Each sub-command lives in its own module and is imported only when it is used, so ``gamdtp --help``
is instant and a missing optional dependency only affects the command that needs it.

A known user error (a config file that is not valid YAML; an unknown key, with the closest accepted one;
a value of the wrong type, or not one of the accepted words, or refused by a module; a data root,
split or checkpoint that does not exist; a split with no scene; a checkpoint of another setup or that
the safe loader refuses; a cache that is not ready or busy; a folder that cannot be written) prints one
line to stderr, ``gamdtp <command>: error: ...``, saying what to fix, and exits with status 2 (1 for
unreadable data); ``GAMDTP_DEBUG=1`` shows the traceback instead. Config files are read with a safe
YAML loader: ``!!python/...`` tags are refused.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import difflib
import errno
import importlib
import inspect
import os
import pickle
import re
import sys
from collections.abc import Iterable, Iterator, Sequence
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
    "average": ("gamdtp.averaging:main", "average the weights of several checkpoints of one config"),
    "plot": ("gamdtp.viz.cli:main", "draw scenes and predictions into PNG files"),
    "export": ("gamdtp.export.cli:main", "export a checkpoint as ONNX or a PT2 (AOTInductor) package"),
    "profile": ("gamdtp.profiling:main", "parameters, FLOPs, memory and latency of a config on your scenes"),
}
LIGHTNING_COMMANDS = frozenset({"fit", "validate", "test", "predict"})
CONFIG_COMMANDS = LIGHTNING_COMMANDS | {"profile"}  # read --config like fit (checked first, parse errors one line)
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


def one_line(text: str) -> str:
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
            f"config file {path}{where}: {one_line(error.problem or error)}; configs are plain YAML read with a "
            "safe loader, remove the tag"
        ) from error
    except yaml.YAMLError as error:
        mark, context = getattr(error, "problem_mark", None), getattr(error, "context_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = one_line(getattr(error, "problem", None) or error)
        if context is not None and getattr(error, "context", None):
            problem += f"; {error.context} started at line {context.line + 1}, column {context.column + 1}"
        raise UserError(f"config file {path}{where}: invalid YAML ({problem}); fix the syntax") from error
    except (OSError, UnicodeDecodeError) as error:
        raise UserError(f"config file {path} cannot be read ({one_line(error)})") from error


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


def close_match(word: str, candidates: Iterable[str]) -> str | None:
    """The candidate closest to a misspelt ``word``, if one is close enough."""
    matches = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return matches[0] if matches else None


def choice_error(key: str, value: object, choices: Sequence[object]) -> str:
    """One line for a value that is not one of ``choices``: the key, the value, the accepted ones and the
    closest of them."""
    match = close_match(str(value), [str(choice) for choice in choices])
    suggestion = f"; did you mean {match!r}?" if match else ""
    accepted = ", ".join(repr(choice) for choice in choices)
    return f"invalid value {value!r} for {key}: expected one of {accepted}{suggestion}"


def class_options(class_path: str) -> list[str]:
    """The options (``init_args``) a class takes: its ``__init__`` parameters, and for a
    :class:`gamdtp.model.ForecastingModule` every classified option (the network's fields included)."""
    module_name, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), name)
        parameters = inspect.signature(cls.__init__).parameters.values()
    except (ImportError, AttributeError, TypeError, ValueError):
        return []
    variadic = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    names = [p.name for p in parameters if p.name != "self" and p.kind not in variadic]
    return list(dict.fromkeys([*names, *getattr(cls, "OPTION_KINDS", {})]))


def _unknown_option(
    key: str, options: Sequence[str], what: str, given: str = "", where: str = "", prefix: str = ""
) -> str:
    """One line for an unknown option ``prefix + key`` (of ``where``, given the value ``given``, if known): the
    closest of ``options`` (names after ``prefix``), else the options of ``what`` (when they fit in a line)."""
    match = close_match(key, options)
    if match:
        hint = f"did you mean {prefix}{match}?"
    elif options and len(options) <= 40:
        hint = f"{what} takes {', '.join(options)}"
    else:
        hint = "`gamdtp <command> --help` lists the options"
    return (
        f"unknown option {prefix}{key}{where}{given} (in a config file or on the command line); check the spelling: "
        f"{hint}"
    )


def _given_value(message: str, name: str) -> str:
    """The value given to option ``name`` in a jsonargparse message's ``Given value: ...``, or ``""``."""
    given = re.search(r"Given value: (.*)", message)
    if not given:
        return ""
    text = given.group(1).strip()
    nested = re.match(r"NestedArg\(key='[^']*', val=(.*)\)$", text)
    if nested:
        return f" = {nested.group(1)}"
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return ""
    if isinstance(value, dict):
        value = value.get("init_args", value)
    return f" = {value[name]!r}" if isinstance(value, dict) and name in value else ""


def _class_problem(key: str, class_path: str, problem: str, message: str) -> str | None:
    """One line for jsonargparse's "Problem with given class_path" of parser key ``key``."""
    fix = "; fix it in the config or on the command line"
    unknown = re.search(r"Option '([^']+)' is not accepted", problem)
    if unknown:
        name, options, given = unknown.group(1), class_options(class_path), _given_value(message, unknown.group(1))
        if key == "model":
            return _unknown_option(name, options, class_path, given, prefix="model.init_args.")
        return _unknown_option(repr(name), [repr(o) for o in options], class_path, given, f" of {class_path} in {key}")
    nested = re.search(r'Parser key "([^"]+)":\s*Expected a (.*?)\. Got value: (.*)', problem)
    if nested:
        name, expected, value = nested.groups()
        where = f"model.init_args.{name}" if key == "model" else f"{name!r} of {class_path} in {key}"
        return f"invalid value {value.strip()!r} for {where} (expected {_expected(expected)}){fix}"
    missing = re.search(r"module '([^']+)' has no attribute '([^']+)'", problem)
    if missing:
        module_name, name = missing.groups()
        try:
            names = [n for n, v in vars(importlib.import_module(module_name)).items() if inspect.isclass(v)]
        except ImportError:
            names = []
        match = close_match(name, names)
        suggestion = f"; did you mean {module_name}.{match}?" if match else ""
        return f"invalid value for {key}: no class {class_path}{suggestion}"
    return None


def _expected(text: str) -> str:
    """``<class 'int'>`` -> ``int``; ``typing.Literal['a', 'b']`` -> ``one of 'a', 'b'``."""
    literal = re.match(r"typing\.Literal\[(.*)\]$", text.strip())
    if literal:
        return f"one of {literal.group(1)}"
    return re.sub(r"<class '([^']+)'>", r"\1", text.strip())


def parse_error_message(message: str, known_keys: Sequence[str] = ()) -> str:
    """jsonargparse's (multi-line) parse error as one line that says what to fix; ``known_keys``: the
    parser's option names, for a close match to a misspelt one."""
    key = re.match(r'Parser key "([^"]+)":', message)
    problem = re.search(r"Problem with given class_path '([^']+)':\s*\n(.*?)(?:\n\s*- |\Z)", message, re.DOTALL)
    if key and problem:
        line = _class_problem(key.group(1), problem.group(1), problem.group(2), message)
        if line:
            return line
    literal = re.search(r"Expected a typing\.Literal\[(.*)\]\. Got value: (.*)", message)
    if key and literal:
        line = choice_error(key.group(1), literal.group(2).strip(), ast.literal_eval(f"[{literal.group(1)}]"))
        return f"{line}; fix it in the config or on the command line"
    given = re.search(r"(?:Given|Got) value: (.*)", message)
    if key:
        expected = re.findall(r"Expected a <class '([^']+)'>", message)
        detail = f"expected {' or '.join(expected)}" if expected else one_line(message.split(":", 1)[1])[:200]
        value = f" {given.group(1).strip()!r}" if given else ""
        return f"invalid value{value} for {key.group(1)} ({detail}); fix it in the config or on the command line"
    unknown = re.search(r"does not accept options? (.*)|unrecognized arguments: (.*)", message)
    if unknown:
        names = re.findall(r"'([^']+)'|--([\w.]+)", unknown.group(1) or unknown.group(2))
        options = [next(filter(None, name)) for name in names] or [one_line(unknown.group(1) or unknown.group(2))]
        return "; ".join(
            _unknown_option(repr(option), [repr(k) for k in known_keys], "the command") for option in options
        )
    return one_line(message)


class ParseError(Exception):
    """A jsonargparse parse error, raised instead of printing the usage and exiting."""


@contextlib.contextmanager
def _raising_parse_errors() -> Iterator[None]:
    """Make the top-level jsonargparse parsers raise :class:`ParseError` instead of exiting.

    Parsers built with ``exit_on_error=False`` (jsonargparse's inner ones) are left alone.
    """
    import jsonargparse

    original = jsonargparse.ArgumentParser.error

    def error(self, message: str, ex: Exception | None = None):  # noqa: ANN202 - NoReturn
        if self.exit_on_error:
            raise ParseError(message) from ex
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
    if isinstance(error, (ParseError, argparse.ArgumentError)):  # the latter from parsers with exit_on_error=False
        return UserError(parse_error_message(str(error)))
    if isinstance(error, pickle.UnpicklingError):
        ckpt = _option_values(argv, ("--ckpt_path",))
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        reason = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), lines[0] if lines else "")
        what = f"checkpoint {ckpt[-1]}" if ckpt else "a file"
        return UserError(
            f"{what} was refused by the safe loader (torch.load(weights_only=True)); it holds arbitrary Python "
            f"objects and may be a crafted file, nothing in it was run: {one_line(reason)}"
        )
    if isinstance(error, MissingExtraError):
        return UserError(one_line(error))
    model = sys.modules.get("gamdtp.model")
    if model is not None and isinstance(error, model.ModuleConfigError):
        return UserError(one_line(error))
    export = sys.modules.get("gamdtp.export.formats")
    if export is not None and isinstance(error, export.ExportError):
        return UserError(one_line(error))
    if isinstance(error, UnwritableFolderError):
        return UserError(one_line(error), status=1)
    if isinstance(error, OSError) and error.errno in _DISK_ERRNOS:  # a full / read-only disk under a library
        return UserError(one_line(f"cannot write {error.filename or 'a file'}: {error.strerror}"), status=1)
    data_errors: tuple[type[BaseException], ...] = ()
    if "datamodules.cache_build" in sys.modules:
        from datamodules.cache import CacheFileError
        from datamodules.cache_build import CacheNotReadyError
        from datamodules.cache_locks import CacheBusyError
        from datamodules.errors import ScenarioReadError

        data_errors = (CacheFileError, CacheNotReadyError, ScenarioReadError, CacheBusyError)
    if data_errors and isinstance(error, data_errors):
        notes = "; ".join(getattr(error, "__notes__", []))
        return UserError(one_line(f"{error}{'; ' + notes if notes else ''}"), status=1)
    if isinstance(error, (FileNotFoundError, NotADirectoryError)):
        return UserError(one_line(error))
    if "datamodules.memory_batches" in sys.modules:  # memory-bounded batches: a scene over the budget, a bad model
        from datamodules.memory_batches import OverBudgetError
        from datamodules.memory_sizes import MemoryModelError

        if isinstance(error, (OverBudgetError, MemoryModelError)):
            return UserError(one_line(error))
    lightning = sys.modules.get("lightning.fabric.utilities.exceptions")
    if lightning is not None and isinstance(error, lightning.MisconfigurationException):
        return UserError(f"{one_line(error)}; fix the trainer options in the config")
    return None


def _run(command: str, rest: list[str]) -> int:
    lightning = command in CONFIG_COMMANDS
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
