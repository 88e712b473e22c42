"""ONNX export with and without Python's cyclic garbage collector paused (``gamdtp.export.formats.collection_paused``).

The export tests' network (``tests.test_network.TINY``, random weights) is exported to ONNX ``--rounds`` times
each way, alternating: ``paused`` (what ``export_network`` does) and ``collecting`` (the pause replaced by a no-op).
Each export runs in a child forked from this process before any export ran, so every export starts from the heap a
new ``gamdtp export`` process has (an export in a process that already exported meets a larger heap, which the
collector walks less often). Printed: the median seconds of each way and their ratio.

Usage::

    python benchmarks/bench_export_gc.py              # the whole-scene export, 2 rounds (about 4 minutes)
    python benchmarks/bench_export_gc.py --streaming  # the streaming step and map encoder
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gamdtp.export import formats  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402
from tests.test_network import TINY  # noqa: E402 - the export tests' network


def _export_seconds(network: GAMDTP, folder: Path, streaming: bool, paused: bool, result: Any) -> None:
    """Runs in a forked child: one export, its seconds put in ``result``."""
    if not paused:
        formats.collection_paused = contextlib.nullcontext  # type: ignore[assignment]
    start = time.perf_counter()
    formats.export_network(network, "onnx", folder / "model.onnx", streaming=streaming)
    result.put(time.perf_counter() - start)


def _in_a_child(network: GAMDTP, folder: Path, streaming: bool, paused: bool) -> float:
    context = multiprocessing.get_context("fork")
    result = context.Queue()
    child = context.Process(target=_export_seconds, args=(network, folder, streaming, paused, result))
    child.start()
    seconds = result.get()
    child.join()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--streaming", action="store_true", help="export the streaming step instead of the scene")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    network = GAMDTP(GAMDTPConfig(**TINY)).eval()
    seconds: dict[str, list[float]] = {"paused": [], "collecting": []}
    with tempfile.TemporaryDirectory() as folder:
        for round_index in range(args.rounds):
            order = ("paused", "collecting") if round_index % 2 == 0 else ("collecting", "paused")
            for way in order:
                seconds[way].append(_in_a_child(network, Path(folder), args.streaming, way == "paused"))
                print(f"round {round_index}: {way:10s} {seconds[way][-1]:6.1f} s", flush=True)
    median = {way: statistics.median(values) for way, values in seconds.items()}
    program = "streaming step + map encoder" if args.streaming else "scene"
    print(
        f"ONNX export of the {program}: paused {median['paused']:.1f} s, collecting {median['collecting']:.1f} s, "
        f"ratio paused / collecting {median['paused'] / median['collecting']:.3f}"
    )


if __name__ == "__main__":
    main()
