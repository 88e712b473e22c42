"""The ONNX export with the exporter's own optimizer against :mod:`gamdtp.export.onnx_optimizer` (issue 26).

One network (``--size`` as in ``bench_model.py``; ``tests`` is the test suite's tiny network) is exported twice in
this process, each on one CPU thread: ``torch.onnx.export(..., optimize=True)`` (what the exporter does by default:
onnxscript's optimizer with all its default rules) and :func:`gamdtp.export.formats.export_network` (the same
conversion, then the same optimizer without ``SlicesSplit``). Printed: the CPU seconds of each export, their ratio,
whether the two saved files are byte-identical, their node counts, and the ``Slice`` pairs of each that cut an axis
in halves (:func:`~gamdtp.export.onnx_optimizer.halves_slice_pairs`; ``SlicesSplit`` takes such a pair in one order
of the graph only). ``--streaming`` exports the
streaming step and the map encoder instead (two graphs each way).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_onnx_optimizer.py                  # the tests' network, scene program
    OMP_NUM_THREADS=1 python benchmarks/bench_onnx_optimizer.py --streaming
    OMP_NUM_THREADS=1 python benchmarks/bench_onnx_optimizer.py --size ep0
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_model import SIZES  # noqa: E402
from gamdtp.export import formats  # noqa: E402
from gamdtp.export.onnx_optimizer import halves_slice_pairs  # noqa: E402
from gamdtp.network import GAMDTP, GAMDTPConfig  # noqa: E402
from tests.test_network import TINY  # noqa: E402


def _cpu_seconds(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=["tests", *sorted(SIZES)], default="tests")
    parser.add_argument("--streaming", action="store_true", help="the streaming step and map encoder")
    parser.add_argument("--keep", type=Path, help="copy the exported files into this folder")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = TINY if args.size == "tests" else SIZES[args.size]
    network = GAMDTP(GAMDTPConfig(**config)).float().eval()
    import onnx

    with tempfile.TemporaryDirectory() as folder:
        ours, theirs = Path(folder) / "ours.onnx", Path(folder) / "default.onnx"
        rule_left_out = formats.onnx_optimizer.without_slices_split
        try:  # the exporter's optimizer with every default rule
            formats.onnx_optimizer.without_slices_split = contextlib.nullcontext
            default_s = _cpu_seconds(lambda: formats.export_network(network, "onnx", theirs, args.streaming))
        finally:
            formats.onnx_optimizer.without_slices_split = rule_left_out
        ours_s = _cpu_seconds(lambda: formats.export_network(network, "onnx", ours, args.streaming))
        files = [(ours, theirs)] + ([(formats._map_path(ours), formats._map_path(theirs))] if args.streaming else [])
        print(f"network {args.size}, {'streaming step + map encoder' if args.streaming else 'scene program'}")
        print(f"export with the exporter's optimizer   {default_s:8.1f} s CPU")
        print(f"export with gamdtp's (no SlicesSplit)  {ours_s:8.1f} s CPU   ratio {ours_s / default_s:.2f}")
        for mine, default in files:
            models = onnx.load(str(mine)), onnx.load(str(default))
            same = mine.read_bytes() == default.read_bytes()
            nodes = [len(model.graph.node) for model in models]
            pairs = [len(halves_slice_pairs(model)) for model in models]
            print(
                f"{mine.name}: byte-identical {same}; nodes {nodes[0]} (default {nodes[1]}); halves slice pairs "
                f"{pairs[0]} (default {pairs[1]})"
            )
            if args.keep:
                args.keep.mkdir(parents=True, exist_ok=True)
                for file in (mine, default):
                    (args.keep / file.name).write_bytes(file.read_bytes())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
