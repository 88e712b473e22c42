"""Cost of the per-sample augmentation seeds of the training loader, in one process.

:class:`datamodules.loader.SeededSamples` seeds Python's, NumPy's and torch's global generators for
every training sample (:func:`datamodules.loader.sample_seed`) and puts them back afterwards, so that
a resumed run draws the uninterrupted run's flips and occlusions. This script generates realistic
synthetic Argoverse 2 scenes (:mod:`datamodules.synthetic`), caches them, and times one pass over the
training dataset (cache load + flip + agent and lane occlusion + targets) read directly
(``dataset[i]``, the baseline) and through ``SeededSamples`` (``samples[(i, seed)]``), the passes of
the two alternating; it prints the best of ``--repeats`` passes of each and their ratio. It also times
the seeding alone (``SeededSamples`` around a dataset that returns at once), which a loaded machine's
noise does not hide.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_seeded_loader.py --scenes 32 --repeats 5
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from datamodules.datamodule import GAMDTPDataModule
from datamodules.loader import SeededSamples, sample_seed
from datamodules.synthetic import write_synthetic_av2_split


def _best_passes(reads: list[Callable[[int], object]], count: int, repeats: int) -> list[float]:
    """Seconds of the fastest of ``repeats`` passes over ``range(count)`` of each ``read``, passes alternating."""
    best = [float("inf")] * len(reads)
    for _ in range(repeats):
        for number, read in enumerate(reads):
            start = time.perf_counter()
            for i in range(count):
                read(i)
            best[number] = min(best[number], time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder) / "av2"
        write_synthetic_av2_split(root, "train", args.scenes, seed=0)
        module = GAMDTPDataModule(
            str(root), val_split=None, test_split=None, preprocess_workers=0, agent_occlusion_ratio=0.1
        )
        module.prepare_data()
        module.setup("fit")
        dataset = module.datasets["train"]
        samples = SeededSamples(dataset)
        plain, seeded = _best_passes(
            [lambda i: dataset[i], lambda i: samples[(i, sample_seed(7, i))]], len(dataset), args.repeats
        )
    nothing = SeededSamples(range(1000))
    bare, seeding = _best_passes([lambda i: i, lambda i: nothing[(i, sample_seed(7, i))]], 1000, args.repeats)
    per_scene = 1e3 / len(dataset)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {len(dataset)} scenes")
    print(f"dataset[i]                  {plain * per_scene:7.3f} ms / scene (baseline)")
    print(f"SeededSamples[(i, seed)]    {seeded * per_scene:7.3f} ms / scene")
    print(f"ratio seeded / baseline     {seeded / plain:7.3f}")
    share = (seeding - bare) / 1000 / (plain / len(dataset))  # 1000 items in the seeding passes
    print(f"seeding alone               {seeding - bare:7.3f} ms / scene ({100 * share:.1f} % of the baseline)")


if __name__ == "__main__":
    main()
