"""``gamdtp export``: a trained checkpoint as an ONNX or PT2 (AOTInductor) file.

    gamdtp export --ckpt_path runs/.../best.ckpt --config configs/argoverse1.yaml \\
        --format onnx --output gamdtp.onnx [--split val] [--scenario KEY] [--data.root ...]

The configs (and any further ``--data.*`` / ``--model.*`` option) are those of ``gamdtp fit``; the
weights come from the checkpoint (read with ``weights_only=True``). One scene of the configured
split (``--scenario``, default its first) is the example the exporter traces; the exported
network takes scenes of any size (see :mod:`gamdtp.export`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import torch


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gamdtp export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt_path", type=Path, required=True, help="the trained checkpoint (.ckpt)")
    parser.add_argument("--config", "-c", action="append", required=True, help="the training config(s)")
    parser.add_argument("--format", choices=("onnx", "pt2"), required=True)
    parser.add_argument("--output", type=Path, required=True, help="the file to write (.onnx / .pt2)")
    parser.add_argument(
        "--split",
        default="val",
        choices=("train", "val", "test"),
        help="split of the example",
    )
    parser.add_argument("--scenario", help="key of the example scene (default: the split's first)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from datamodules.graph import build_graph
    from gamdtp.cli import UserError, _raising_parse_errors
    from gamdtp.export.exporter import ExportError, export
    from gamdtp.export.prepare import prepare
    from gamdtp.lightning_cli import build

    args, overrides = build_parser().parse_known_args(argv)
    if not args.ckpt_path.is_file():
        raise UserError(f"checkpoint {args.ckpt_path} does not exist; pass the path of a .ckpt file")
    expected = ".onnx" if args.format == "onnx" else ".pt2"
    if args.output.suffix != expected:
        raise UserError(f"--output {args.output}: a {args.format} export is written to a {expected} file")
    with _raising_parse_errors():  # a bad config or option: one line, as for `gamdtp fit`
        cli = build([arg for config in args.config for arg in ("--config", config)] + overrides)
    state = torch.load(args.ckpt_path, map_location="cpu", weights_only=True)
    if "state_dict" not in state:
        raise UserError(f"checkpoint {args.ckpt_path} holds no state_dict (not a Lightning checkpoint)")
    cli.model.load_state_dict(state["state_dict"])
    model = cli.model.net.eval()
    source = cli.datamodule.source(args.split)
    keys = source.keys()
    if not keys:
        raise UserError(f"split {args.split} of {source.split_dir} has no scenario to trace the export with")
    key = keys[0] if args.scenario is None else args.scenario
    if key not in keys:
        raise UserError(f"--scenario {key}: not a scenario of split {args.split} ({source.split_dir})")
    example = prepare(model, build_graph(source.read(key)))
    try:
        path = export(model, example, args.output, args.format)
    except ExportError as error:
        raise UserError(str(error)) from error
    print(f"wrote {path} ({args.format}, traced on scenario {key})")
    return 0
