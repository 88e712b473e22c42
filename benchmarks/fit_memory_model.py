"""Fit the memory model of the paper configurations and report its error on scenes it was not fit on.

For each configuration (:data:`gamdtp.memory_model.PAPER_CONFIGS`: the three dataset configs and HPNet layered on
each), the module is built from the config files as ``gamdtp fit`` builds it, and the kept-for-backward bytes of
its training step (exact: :func:`datamodules.memory_sizes.module_step_bytes`) are measured on single scenes and
on batches: the real samples of the dataset (``GAMDTP_SAMPLE_DATA``) and, for Argoverse 2, also generated scenes
(:mod:`datamodules.synthetic`, several traffic densities, so the sizes span and pass the real samples'). The
scenes are split in two halves (a fixed shuffle); the model is fit on one half with the procedure a run uses at
its start (:func:`datamodules.memory_sizes.fit_from_measurements`) and its relative error is reported on every
scene of the other half alone and on batches of them. Then, for 24, 40 and 80 GiB GPUs, the
``data.max_batch_memory`` that leaves room for the rest of a step (:func:`gamdtp.memory_model.max_batch_memory`)
and the scenes per batch it holds: of the median and of the largest measured real scene.

Each model is written to ``--out/<config>.json`` (a :class:`~datamodules.memory_sizes.MemoryModel`, readable by
``--data.memory_model``; it holds for the CPU / pure-PyTorch code path in float32, where it was measured).

Usage::

    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/fit_memory_model.py                 # all six
    GAMDTP_SAMPLE_DATA=/work/shared/data python benchmarks/fit_memory_model.py --configs interaction
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import sample_scenarios  # noqa: E402
from datamodules.graph import build_graph  # noqa: E402
from datamodules.memory_sizes import scene_sizes  # noqa: E402
from datamodules.transforms import TargetBuilder  # noqa: E402
from gamdtp.memory_model import (  # noqa: E402
    GIB,
    GPUS_GIB,
    PAPER_CONFIGS,
    Measurements,
    fit_and_hold_out,
    max_batch_memory,
    module_from_configs,
    parameters,
    scenes_per_batch,
    size_spec,
    write_model,
)

SAMPLE_NAMES = {"argoverse1": "av1", "av2": "av2", "interaction": "interaction"}
TRAFFIC = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)


def scenes(dataset: str, limit: int, generated: int) -> list[tuple[str, object]]:
    """``(kind, raw scenario)``: the real samples (up to ``limit``), and ``generated`` generated AV2 scenes."""
    root = os.environ.get("GAMDTP_SAMPLE_DATA")
    out: list[tuple[str, object]] = []
    if root:
        out += [("real", raw) for raw in sample_scenarios(Path(root), SAMPLE_NAMES[dataset], limit)]
    if dataset == "av2" and generated:
        from datamodules.readers.av2 import read_av2_scenario
        from datamodules.synthetic import write_synthetic_av2_scenario

        with tempfile.TemporaryDirectory() as tmp:
            for i in range(generated):
                folder = write_synthetic_av2_scenario(tmp, 100 + i, traffic=TRAFFIC[i % len(TRAFFIC)])
                out.append(("generated", read_av2_scenario(folder, split="train")))
    if not out:
        raise SystemExit(f"no scenes for {dataset}: set GAMDTP_SAMPLE_DATA to the real samples' folder")
    return out


def run(name: str, args: argparse.Namespace) -> dict:
    module, data = module_from_configs(PAPER_CONFIGS[name])
    spec = size_spec(module)
    kinds, raws = zip(*scenes(data.dataset, args.limit, args.generated))
    graphs = [TargetBuilder(data.num_visible_steps)(build_graph(raw)) for raw in raws]
    sizes = np.stack([scene_sizes(graph, spec) for graph in graphs])
    order = np.random.default_rng(0).permutation(len(graphs))
    fit_scenes = sorted(int(i) for i in order[: (len(graphs) + 1) // 2])
    measure = Measurements(module, graphs, print if args.verbose else None)
    start = time.perf_counter()
    model, held = fit_and_hold_out(sizes, measure, spec, fit_scenes)
    seconds = time.perf_counter() - start
    real = [i for i, kind in enumerate(kinds) if kind == "real"]
    real_errors = [e for b, e in zip(held["batches"], held["errors"]) if all(kinds[i] == "real" for i in b)]
    typical = np.median(sizes[real], axis=0) if real else np.median(sizes, axis=0)
    largest = sizes[real][np.argmax(sizes[real] @ model.weights())] if real else sizes.max(axis=0)
    count = parameters(module)
    gpus = {}
    for gib in GPUS_GIB:
        budget = max_batch_memory(gib * GIB, count)
        gpus[str(gib)] = {
            "max_batch_memory_gib": budget / GIB,
            "median_scenes": scenes_per_batch(model, typical, budget),
            "largest_scenes": scenes_per_batch(model, largest, budget),
        }
    result = {
        "config": list(PAPER_CONFIGS[name]),
        "parameters": count,
        "scenes": {"real": len(real), "generated": len(kinds) - len(real), "fit_on": len(fit_scenes)},
        "measured_steps": len(measure.done),
        "seconds": seconds,
        "fit_errors": model.errors["fit"],
        "held_out_batches": held["batches"],
        "held_out_errors": held["errors"],
        "held_out_real_errors": real_errors,
        "median_scene_gib": float(model.predict(typical)) / GIB,
        "largest_scene_gib": float(model.predict(largest)) / GIB,
        "gpus": gpus,
    }
    model.identity = {"config": list(PAPER_CONFIGS[name]), "device": "cpu", "precision": "32-true"}
    model.errors["held_out"] = held["errors"]
    model.fit_seconds = seconds
    write_model(model, Path(args.out) / f"{name}.json")
    (Path(args.out) / f"{name}.result.json").write_text(json.dumps(result, indent=1))
    return result


def row(name: str, result: dict) -> str:
    def span(errors: list[float]) -> str:
        return f"{100 * min(errors):+.1f} to {100 * max(errors):+.1f} %" if errors else "-"

    gpus = " | ".join(
        f"{g['max_batch_memory_gib']:.1f} GiB: {g['median_scenes']} / {g['largest_scenes']}"
        for g in result["gpus"].values()
    )
    scenes = result["scenes"]
    return (
        f"| {name} | {scenes['real']} + {scenes['generated']} | {span(result['fit_errors'])} | "
        f"{span(result['held_out_errors'])} | {span(result['held_out_real_errors'])} | "
        f"{result['median_scene_gib']:.2f} / {result['largest_scene_gib']:.2f} | {gpus} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", choices=sorted(PAPER_CONFIGS), default=list(PAPER_CONFIGS))
    parser.add_argument("--limit", type=int, default=60, help="real scenes per dataset at most")
    parser.add_argument("--generated", type=int, default=12, help="generated Argoverse 2 scenes (av2 configs)")
    parser.add_argument("--out", default="benchmarks/results/memory_models")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--verbose", action="store_true", help="print every measured step")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        "| config | scenes (real + generated) | fit error | held-out error | held-out error, real only | "
        "median / largest real scene (GiB) | "
        + " | ".join(f"{g} GiB: max_batch_memory: scenes" for g in GPUS_GIB)
        + " |"
    )
    print("|" + " --- |" * (6 + len(GPUS_GIB)))
    for name in args.configs:
        print(row(name, run(name, args)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
