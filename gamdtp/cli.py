"""The ``gamdtp`` command: one entry point, one sub-command per job.

Each sub-command lives in its own module and is imported only when it is used, so ``gamdtp --help``
is instant and a missing optional dependency only affects the command that needs it.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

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
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: gamdtp <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `gamdtp <command> --help` for the options of one command."]
    return "\n".join(lines)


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
    target, _ = COMMANDS[command]
    module_name, function_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name and module_name.startswith(error.name):
            print(f"gamdtp: the command {command!r} is not available in this version", file=sys.stderr)
            return 2
        raise
    return int(getattr(module, function_name)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
