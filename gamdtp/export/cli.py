"""``gamdtp export``: a trained checkpoint as an ONNX file or a PT2 (AOTInductor) package.

    gamdtp export --ckpt_path runs/.../best.ckpt --config configs/interaction_ep0_cpu.yaml \\
        --format onnx --output gamdtp.onnx

writes ``gamdtp.onnx`` and ``gamdtp.onnx.json`` (input / output names and the network's config);
:class:`gamdtp.export.formats.ExportedGAMDTP` runs them on scenes. Tracing and converting take a minute
or more on a CPU: each phase is printed to stderr as it starts, with the elapsed seconds, and a line
every :data:`HEARTBEAT_SECONDS` while one runs; the written paths are printed last, to stdout. With ``--streaming`` it writes the streaming
step (``gamdtp.onnx``), the map encoder (``gamdtp.map.onnx``) and the ``.json`` with the cache keys;
:class:`gamdtp.export.formats.ExportedStreaming` runs them frame by frame.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

from gamdtp.export.formats import FORMATS

HEARTBEAT_SECONDS = 30.0
"""While a phase of the export runs, a line every this many seconds says it still does."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gamdtp export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt_path", required=True, type=Path, help="a checkpoint of a GAMDTPModule")
    parser.add_argument(
        "--config",
        default=None,
        help="the training config; its model.class_path is the class the checkpoint is loaded as "
        "(default gamdtp.model.GAMDTPModule); the network is rebuilt from the checkpoint's hyper-parameters",
    )
    parser.add_argument("--format", required=True, choices=FORMATS)
    parser.add_argument("--output", required=True, type=Path, help="the file to write (and <output>.json)")
    parser.add_argument(
        "--streaming",
        action="store_true",
        help="export the streaming step (one frame at a time, its caches as inputs and outputs) and the map "
        "encoder (<stem>.map<suffix>) instead of the whole network; run them with gamdtp.export.ExportedStreaming",
    )
    return parser


def _module_class(config: str | None) -> type:
    from gamdtp.cli import UserError, check_config_file
    from gamdtp.model import GAMDTPModule

    if config is None:
        return GAMDTPModule
    import yaml

    check_config_file(config)
    model = (yaml.safe_load(Path(config).expanduser().read_text()) or {}).get("model") or {}
    path = model.get("class_path", "gamdtp.model.GAMDTPModule") if isinstance(model, dict) else None
    module_name, _, name = str(path).rpartition(".")
    cls = getattr(importlib.import_module(module_name), name, None) if module_name else None
    if not (isinstance(cls, type) and issubclass(cls, GAMDTPModule)):
        raise UserError(f"--config {config}: model.class_path {path!r} is not a GAMDTPModule class")
    return cls


class _Progress:
    """Lines ``gamdtp export [  12.3 s] <phase>`` on stderr, and ``... still <phase>`` every
    :data:`HEARTBEAT_SECONDS` while that phase runs (a daemon thread, stopped on exit)."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.phase = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="gamdtp-export-progress", daemon=True)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def __call__(self, phase: str) -> None:
        with self._lock:
            self.phase = phase
            self._print(phase)

    def _print(self, text: str) -> None:
        print(f"gamdtp export [{self.elapsed:6.1f} s] {text}", file=sys.stderr, flush=True)

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_SECONDS):
            with self._lock:
                if self.phase:
                    self._print(f"... still running: {self.phase}")

    def __enter__(self) -> _Progress:
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join()


def main(argv: Sequence[str] | None = None) -> int:
    from gamdtp.cli import UserError
    from gamdtp.export.formats import export_network
    from gamdtp.export.inputs import check_exportable

    args = build_parser().parse_args(argv)
    if not args.ckpt_path.is_file():
        raise FileNotFoundError(f"--ckpt_path {args.ckpt_path} does not exist")
    with _Progress() as progress:
        progress(f"loading {args.ckpt_path}")
        module = _module_class(args.config).load_from_checkpoint(args.ckpt_path, map_location="cpu", weights_only=True)
        try:
            check_exportable(module.net.config)
        except ValueError as error:
            raise UserError(f"{args.ckpt_path}: {error}") from error
        path = export_network(module.net, args.format, args.output, streaming=args.streaming, progress=progress)
    files = [path] + ([path.with_name(f"{path.stem}.map{path.suffix}")] if args.streaming else [])
    files.append(path.with_name(f"{path.name}.json"))
    names = ", ".join(str(file) for file in files[:-1]) + f" and {files[-1]}"
    loader = "ExportedStreaming" if args.streaming else "ExportedGAMDTP"
    print(
        f"gamdtp export: wrote {names} in {progress.elapsed:.1f} s "
        f"(run it with gamdtp.export.formats.{loader}({str(path)!r}))",
        flush=True,
    )
    return 0
