"""A second sample folder laid out like ``GAMDTP_SAMPLE_DATA``, with other scenes and other file names.

Tests that find their files from the layout run against it as well as against the samples, so that a
test naming a sample file, or assuming one file per location, fails here. The folder is built in a
temporary folder at test time (never in the repository):

* ``av2/`` and ``argoverse1/`` are links to the samples' folders (their file names are ids already);
* ``interaction/train/`` holds three of the samples' case files under new location names, the
  largest (the one with the most cases) first in neither order, each with its map copied under the
  new name into ``interaction/maps/``;
* ``interaction/submission_example/`` holds the example submission under a new name.
"""

from __future__ import annotations

import shutil
from pathlib import Path

RENAMED_LOCATIONS = ("XX_Renamed_C", "XX_Renamed_B", "XX_Renamed_A")
"""New location names, in the order the chosen files are given them (so the sort order changes)."""


def write_renamed_samples(samples: Path, target: Path) -> dict[str, str]:
    """Build the renamed folder in ``target``; return ``{new location: original location}``."""
    target.mkdir(parents=True)
    for dataset in ("av2", "argoverse1"):
        if (samples / dataset).is_dir():
            (target / dataset).symlink_to(samples / dataset, target_is_directory=True)
    source, destination = samples / "interaction", target / "interaction"
    for folder in ("train", "maps", "submission_example"):
        (destination / folder).mkdir(parents=True)
    files = sorted(
        (source / "train").glob("*_train.csv"),
        key=lambda path: (path.stat().st_size, path.name),
    )
    chosen = [files[-1], *files[: len(RENAMED_LOCATIONS) - 1]] if len(files) > 1 else files
    renamed = {}
    for new, path in zip(RENAMED_LOCATIONS, chosen):
        old = path.name.removesuffix("_train.csv")
        shutil.copyfile(path, destination / "train" / f"{new}_train.csv")
        shutil.copyfile(source / "maps" / f"{old}.osm", destination / "maps" / f"{new}.osm")
        renamed[new] = old
    for index, example in enumerate(sorted((source / "submission_example").glob("*_sub.csv"))):
        shutil.copyfile(example, destination / "submission_example" / f"XX_Example_{index}_sub.csv")
    return renamed
