"""``gamdtp plot``: draw scenarios of a raw split, with a model's predictions, into PNG files.

Examples::

    gamdtp plot --dataset av2 --root data/av2 --split val --model gamdtp.baselines.ConstantVelocity
    gamdtp plot --dataset interaction --root data/interaction --split val \\
        --scenario DR_USA_Roundabout_FT_val-12 --checkpoint runs/.../best.ckpt --frame agent

Scenarios are read from the raw files (the dataset's source + reader, then
:func:`datamodules.graph.build_graph` and :class:`datamodules.transforms.TargetBuilder`), or from
the graph cache with ``--cache-dir``. ``--scenario`` takes the source's keys: the scenario id
(Argoverse 2), the csv file stem (Argoverse 1), ``<case file stem>-<case_id>`` or
``<location>-<recording>-f<start frame>`` (INTERACTION). One PNG per scenario is written to
``--output``; the written paths are printed, one a line.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch_geometric.data import Batch, HeteroData

from datamodules._optional import MissingExtraError, require
from datamodules.benchmarks import BENCHMARKS, data_benchmark, make_source

DEFAULT_NUM_SCENARIOS = 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp plot",
        description="Draw scenarios (map, agents, ground truth) and a model's predictions into PNG files.",
    )
    parser.add_argument("--dataset", required=True, choices=tuple(BENCHMARKS))
    parser.add_argument("--root", required=True, type=Path, help="the dataset folder (raw layout)")
    parser.add_argument("--split", required=True, help="split folder under --root (train, val, test, ...)")
    parser.add_argument(
        "--scenario",
        nargs="+",
        default=None,
        metavar="KEY",
        help="scenario keys to draw (AV2 scenario id, AV1 csv stem, INTERACTION <file>-<case_id>); "
        "default: the first --num-scenarios of the split",
    )
    parser.add_argument(
        "--num-scenarios", type=int, default=DEFAULT_NUM_SCENARIOS, help="how many when --scenario is not given"
    )
    parser.add_argument("--checkpoint", type=Path, default=None, help="a Lightning checkpoint of a ForecastingModule")
    parser.add_argument(
        "--model",
        default=None,
        metavar="CLASS",
        help="the module class (e.g. gamdtp.baselines.ConstantVelocity: no checkpoint needed); "
        "with --checkpoint the class to load it as (default gamdtp.model.GAMDTPModule)",
    )
    parser.add_argument("--output", type=Path, default=Path("plots"), help="folder for the PNG files (default: plots)")
    parser.add_argument("--frame", choices=("world", "agent"), default="world")
    parser.add_argument(
        "--radius", type=float, default=None, help="half-width (m) of the window around the focal agent"
    )
    parser.add_argument("--lane-ids", action="store_true", help="write lane ids on the map")
    parser.add_argument("--dpi", type=int, default=150)
    parser.add_argument("--cache-dir", type=Path, default=None, help="read graphs from this cache (built if missing)")
    parser.add_argument(
        "--map-dir", type=Path, default=None, help="map folder (Argoverse 1, INTERACTION), if not the default"
    )
    parser.add_argument("--device", default="cpu", help="torch device for the model (default cpu)")
    return parser


def _import_class(path: str) -> type:
    module_name, _, class_name = path.rpartition(".")
    if not module_name:
        raise ValueError(f"--model {path!r}: give the full class path, e.g. gamdtp.baselines.ConstantVelocity")
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"--model {path!r}: cannot import it ({error})") from error


def load_model(args: argparse.Namespace, dataset: str, num_historical_steps: int, num_future_steps: int) -> Any:
    """The ForecastingModule named by ``--checkpoint`` / ``--model`` (``None`` when neither)."""
    from gamdtp.model import ForecastingModule, GAMDTPModule

    if args.checkpoint is None and args.model is None:
        return None
    cls = GAMDTPModule if args.model is None else _import_class(args.model)
    if not (isinstance(cls, type) and issubclass(cls, ForecastingModule)):
        raise TypeError(f"--model {args.model!r} is not a gamdtp.model.ForecastingModule subclass")
    if args.checkpoint is not None:
        if not args.checkpoint.is_file():
            raise FileNotFoundError(f"--checkpoint {args.checkpoint} does not exist")
        model = cls.load_from_checkpoint(args.checkpoint, map_location=args.device, weights_only=True)
    else:
        model = cls(dataset=dataset, num_historical_steps=num_historical_steps, num_future_steps=num_future_steps)
    checks = (
        ("dataset", dataset),
        ("num_historical_steps", num_historical_steps),
        ("num_future_steps", num_future_steps),
    )
    for name, expected in checks:
        if getattr(model, name) != expected:
            raise ValueError(
                f"the model was built for {name}={getattr(model, name)!r} but the data has {name}={expected!r}"
            )
    return model.to(args.device).eval()


def _selected_keys(all_keys: Sequence[str], wanted: Sequence[str] | None, count: int, where: str) -> list[str]:
    if wanted is None:
        return list(all_keys[: max(count, 0)])
    known = set(all_keys)
    missing = [key for key in wanted if key not in known]
    if missing:
        examples = ", ".join(list(all_keys[:5])) or "none"
        raise KeyError(f"{where}: no scenario {missing[0]!r} (keys look like: {examples})")
    return list(wanted)


def iter_scenes(args: argparse.Namespace, source: Any) -> Iterator[tuple[str, HeteroData]]:
    """``(key, graph with targets)`` for the selected scenarios, from the raw files or the cache."""
    from datamodules.errors import ScenarioSkipped
    from datamodules.graph import build_graph
    from datamodules.transforms import TargetBuilder

    targets = TargetBuilder(min(data_benchmark(source.dataset).num_visible_steps, source.num_historical_steps))
    if args.cache_dir is not None:
        from datamodules.dataset import ScenarioDataset

        dataset = ScenarioDataset(None, source, None, transform=targets, cache_dir=args.cache_dir, quiet=True)
        index = {key: i for i, key in enumerate(dataset.keys)}
        for key in _selected_keys(dataset.keys, args.scenario, args.num_scenarios, f"cache of {source.split_dir}"):
            yield key, dataset[index[key]]
        return
    for key in _selected_keys(source.keys(), args.scenario, args.num_scenarios, str(source.split_dir)):
        try:
            yield key, targets(build_graph(source.read(key)))
        except ScenarioSkipped as skipped:  # e.g. an INTERACTION case with no agent to predict
            print(f"gamdtp plot: skipped {key}: {skipped}", file=sys.stderr)


def _file_name(dataset: str, split: str, key: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"{dataset}_{split}_{key}") + ".png"


def draw(args: argparse.Namespace) -> list[Path]:
    """Write one PNG per selected scenario; returns the written paths."""
    from gamdtp.viz.plot import plot_scenario

    plt = require("matplotlib.pyplot", "gamdtp plot")
    options = {} if args.map_dir is None else {"map_dir": args.map_dir}
    source = make_source(args.dataset, args.root, args.split, **options)
    model = load_model(args, source.dataset, source.num_historical_steps, source.num_future_steps)
    args.output.mkdir(parents=True, exist_ok=True)
    written = []
    for key, data in iter_scenes(args, source):
        prediction = None
        if model is not None:
            batch = Batch.from_data_list([data]).to(args.device)
            with torch.no_grad():
                prediction = model.predict_step(batch, 0)
        ax = plot_scenario(data, prediction, frame=args.frame, radius=args.radius, show_lane_ids=args.lane_ids)
        path = args.output / _file_name(source.dataset, args.split, key)
        ax.figure.savefig(path, dpi=args.dpi)
        plt.close(ax.figure)
        print(path, flush=True)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        require("matplotlib", "gamdtp plot").use("Agg")  # files only: no window
        written = draw(args)
    except (FileNotFoundError, KeyError, TypeError, ValueError, MissingExtraError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"gamdtp plot: {message}", file=sys.stderr)
        return 2
    if not written:
        print(f"gamdtp plot: no scenarios in {args.root / args.split}", file=sys.stderr)
        return 1
    return 0
