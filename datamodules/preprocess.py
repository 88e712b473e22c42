"""``gamdtp preprocess``: convert raw dataset splits into the graph cache, in parallel.

Examples::

    gamdtp preprocess --dataset av2 --root data/av2 --split train --split val --num-workers 16
    gamdtp preprocess --dataset argoverse1 --root data/argoverse1 --split train --map-dir data/argoverse1/map_files
    gamdtp preprocess --dataset interaction --root data/interaction --split recorded_trackfiles \\
        --window-stride 10 --windows train

A run can be interrupted at any time: finished scenarios are kept (each file is written
atomically) and the next run converts only the rest. A split whose cache is complete and current
is left as it is, without listing the raw files again (``--rescan`` converts scenarios added
since, ``--force`` rebuilds everything). For each split the command prints the scenarios
written, those already cached, those skipped (grouped by reason), the time and the speed.

Two runs on one cache folder never build it at once: the second waits for the first and then finds
its work done. A rebuild that would delete files (``--force``, or a cache of another version or
options) stops with an error while another process (a training run) reads the folder.

Exit status: 0 done; 1 a scenario could not be read (the message names the file; ``--on-error
skip`` counts such scenarios as skips instead), the cache folder cannot be written (full,
read-only), or it cannot be rebuilt now because another process reads it; 2 wrong arguments or
data root.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any

from datamodules.atomic import UnwritableFolderError
from datamodules.benchmarks import BENCHMARKS, STEP_OPTIONS, make_source
from datamodules.cache import CacheFileError, default_cache_dir, split_cache_dir
from datamodules.cache_build import ensure_cache
from datamodules.cache_locks import CacheBusyError
from datamodules.errors import ScenarioReadError


def _option_datasets() -> dict[str, tuple[str, ...]]:
    """Source option -> the datasets whose source takes it (from :data:`~datamodules.benchmarks.BENCHMARKS`)."""
    found: dict[str, list[str]] = {}
    for benchmark in BENCHMARKS.values():
        for name in (*STEP_OPTIONS, *benchmark.source_options):
            found.setdefault(name, []).append(benchmark.name)
    return {name: tuple(datasets) for name, datasets in found.items()}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp preprocess",
        description="Convert raw scenarios into the graph cache (parallel, resumable).",
    )
    parser.add_argument("--dataset", required=True, choices=sorted(BENCHMARKS), help="which dataset the root holds")
    parser.add_argument("--root", required=True, help="the dataset folder (holding the split folders)")
    parser.add_argument(
        "--split", required=True, action="append", help="a split folder under the root; repeat for several"
    )
    parser.add_argument(
        "--num-workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes, 0 = this process (default: all cores)",
    )
    parser.add_argument("--cache-dir", help="where the cache goes (default: <root>/processed)")
    parser.add_argument(
        "--on-error", choices=("raise", "skip"), default="raise",
        help="an unreadable scenario stops the run (raise, default) or is counted as a skip",
    )  # fmt: skip
    parser.add_argument("--force", action="store_true", help="rebuild even a complete, current cache")
    parser.add_argument(
        "--rescan", action="store_true", help="list the raw split again and convert scenarios added since the last run"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--num-historical-steps", type=int, help="observed steps (default: the dataset's)")
    parser.add_argument("--num-future-steps", type=int, help="steps to predict (default: the dataset's)")
    parser.add_argument("--map-dir", help="argoverse1: map folder; interaction: folder of <location>.osm")
    parser.add_argument("--map-radius", type=float, help="argoverse1: lane crop margin around the agents (m)")
    parser.add_argument("--window-stride", type=int, help="interaction recordings: frames between window starts")
    parser.add_argument(
        "--windows", choices=("all", "train", "val"), help="interaction recordings: all windows or a time-split part"
    )
    parser.add_argument("--val-fraction", type=float, help="interaction recordings: share of time for 'val'")
    parser.add_argument("--gap-frames", type=int, help="interaction recordings: frames between 'train' and 'val'")
    parser.add_argument(
        "--train-fraction", type=float, help="interaction recordings: 'train' keeps the last share of its frames"
    )
    parser.add_argument(
        "--files",
        nargs="+",
        metavar="STEM",
        help="interaction case files: only these csv stems (a data.parts selection)",
    )
    parser.add_argument(
        "--case-range", nargs=2, type=int, metavar=("FIRST", "LAST"),
        help="interaction case files: only the cases FIRST <= case_id <= LAST",
    )  # fmt: skip
    return parser


def _source_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    options = {}
    for name, datasets in _option_datasets().items():
        value = getattr(args, name)
        if value is None:
            continue
        if args.dataset not in datasets:
            parser.error(f"--{name.replace('_', '-')} applies to {', '.join(datasets)} only, not {args.dataset}")
        options[name] = value
    return options


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``gamdtp preprocess`` with ``argv``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.num_workers < 0:
        parser.error(f"--num-workers must be >= 0, got {args.num_workers}")
    options = _source_options(parser, args)
    for split in args.split:
        try:
            source = make_source(args.dataset, args.root, split, **options)
            cache_dir = args.cache_dir if args.cache_dir is not None else default_cache_dir(source)
            manifest, report = ensure_cache(
                source,
                cache_dir,
                force=args.force,
                rescan=args.rescan,
                num_workers=args.num_workers,
                on_error=args.on_error,
                quiet=args.quiet,
            )
        except (CacheBusyError, UnwritableFolderError) as error:  # another run reads the cache; a full disk
            print(f"gamdtp preprocess: error: {error}", file=sys.stderr)
            return 1
        except (FileNotFoundError, ValueError) as error:
            if isinstance(error, (ScenarioReadError, CacheFileError)):
                notes = "".join(f"\n  {note}" for note in getattr(error, "__notes__", []))
                print(f"gamdtp preprocess: error: {error}{notes}", file=sys.stderr)
                return 1
            print(f"gamdtp preprocess: error: {error}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("gamdtp preprocess: interrupted; finished scenarios are kept, run again to resume", file=sys.stderr)
            return 130
        if report is None:
            print(
                f"{args.dataset} {split}: up to date, {len(manifest['keys'])} scenarios "
                f"({len(manifest['skipped'])} skipped) in {split_cache_dir(cache_dir, source)} (--force rebuilds)"
            )
        else:
            print(report.summary())
    return 0
