"""``gamdtp export``: a trained checkpoint as an ONNX file or a PT2 (AOTInductor) package.

    gamdtp export --ckpt_path runs/.../best.ckpt --config configs/interaction_ep0_cpu.yaml \\
        --format onnx --output gamdtp.onnx

writes ``gamdtp.onnx`` and ``gamdtp.onnx.json`` (input / output names and the network's config);
:class:`gamdtp.export.ExportedGAMDTP` runs them on scenes. With ``--streaming`` it writes the streaming
step (``gamdtp.onnx``), the map encoder (``gamdtp.map.onnx``) and the ``.json`` with the cache keys;
:class:`gamdtp.export.formats.ExportedStreaming` runs them frame by frame.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence
from pathlib import Path

from gamdtp.export.formats import FORMATS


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


def main(argv: Sequence[str] | None = None) -> int:
    from gamdtp.cli import UserError
    from gamdtp.export.formats import export_network
    from gamdtp.export.inputs import check_exportable

    args = build_parser().parse_args(argv)
    if not args.ckpt_path.is_file():
        raise FileNotFoundError(f"--ckpt_path {args.ckpt_path} does not exist")
    module = _module_class(args.config).load_from_checkpoint(args.ckpt_path, map_location="cpu", weights_only=True)
    try:
        check_exportable(module.net.config)
    except ValueError as error:
        raise UserError(f"{args.ckpt_path}: {error}") from error
    path = export_network(module.net, args.format, args.output, streaming=args.streaming)
    also = f", {path.stem}.map{path.suffix}" if args.streaming else ""
    print(f"gamdtp export: wrote {path}{also} and {path.name}.json")
    return 0
