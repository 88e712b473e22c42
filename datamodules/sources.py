"""Scenario sources: where the raw scenarios of one dataset split are, and how to read one.

The cache (:mod:`datamodules.cache`, built by :mod:`datamodules.cache_build`) is the same for every dataset. What differs is only

* how to list the scenarios of a raw split *cheaply* (:meth:`ScenarioSource.keys`: directory names,
  file names, or the ``case_id`` column of a csv; never a full parse), and
* how to turn one listed scenario (a *key*) into a :class:`~datamodules.scenario.RawScenario`
  (:meth:`ScenarioSource.read`, delegating to the dataset's reader in :mod:`datamodules.readers`).

A source is a small, picklable object: the preprocessing workers receive a copy of it. Keys are
short strings that are also safe as file names (the cache stores ``<key>.pt``). Keys that come
from the same raw file share a *group* (:meth:`ScenarioSource.group`); a worker reads a whole group
with one :meth:`ScenarioSource.read_many` call, so a csv that holds many cases is parsed once.

:meth:`ScenarioSource.options` lists every option that changes what is read; the cache
fingerprints it, so changing an option (for example the INTERACTION window stride) invalidates the
cache instead of silently reusing scenarios read the old way.

Raw layouts (``root`` is the dataset folder):

========== ====================================================================================
dataset    layout
========== ====================================================================================
av2        ``root/<split>/<scenario_id>/scenario_<id>.parquet`` + ``log_map_archive_<id>.json``
argoverse1 ``root/<split>/data/<sequence>.csv`` (or ``root/<split>/<sequence>.csv``); the map
           folder is ``map_dir`` (see :class:`Argoverse1Source`)
interaction ``root/<split>/*.csv`` case files (v1.2), maps in ``root/maps/<location>.osm``; or
           raw recordings ``root/<split>/<location>/vehicle_tracks_<n>.csv`` cut into windows
           (see :class:`InteractionSource`)
========== ====================================================================================
"""

from __future__ import annotations

import abc
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar

from datamodules.errors import ScenarioReadError, ScenarioSkipped
from datamodules.readers.interaction import list_interaction_cases, location_of, read_interaction_cases
from datamodules.readers.interaction_recordings import cut_recording, window_starts
from datamodules.scenario import RawScenario

JSONValue = Any  # str | int | float | bool | None | list | dict of those
_SAFE_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ScenarioSource(abc.ABC):
    """The raw scenarios of one split of one dataset.

    Args:
        root: the dataset folder (the layout is in the module docstring).
        split: the split folder name (``train``, ``val``, ``test``, or any folder under ``root``).
        num_historical_steps: observed steps, the last one being the current step.
        num_future_steps: steps to predict.
    """

    dataset: ClassVar[str]
    default_num_historical_steps: ClassVar[int]
    default_num_future_steps: ClassVar[int]
    task_size: ClassVar[int] = 64
    """At most this many keys of one group go to a worker at a time."""

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        num_historical_steps: int | None = None,
        num_future_steps: int | None = None,
    ) -> None:
        self.root = Path(root).expanduser()
        self.split = split
        self.num_historical_steps = (
            self.default_num_historical_steps if num_historical_steps is None else int(num_historical_steps)
        )
        self.num_future_steps = self.default_num_future_steps if num_future_steps is None else int(num_future_steps)

    @property
    def split_dir(self) -> Path:
        return self.root / self.split

    @property
    def cache_name(self) -> str:
        """The name of this source's folder in the cache (one per dataset and split)."""
        return f"{self.dataset}_{self.split.replace('/', '_')}"

    def check_split_dir(self) -> Path:
        """Return the split folder, or raise ``FileNotFoundError`` saying what is expected there."""
        if not self.split_dir.is_dir():
            raise FileNotFoundError(
                f"{self.dataset} split {self.split!r}: folder {self.split_dir} does not exist; "
                f"expected {self.layout_hint()} (check the dataset root and the split name)"
            )
        return self.split_dir

    @abc.abstractmethod
    def layout_hint(self) -> str:
        """Words describing what the split folder should hold (for error messages)."""

    @abc.abstractmethod
    def keys(self) -> list[str]:
        """The split's scenario keys, sorted, found without parsing any scenario."""

    @abc.abstractmethod
    def read(self, key: str) -> RawScenario:
        """Read one scenario; raises :class:`ScenarioReadError` or :class:`ScenarioSkipped`."""

    @abc.abstractmethod
    def path(self, key: str) -> Path:
        """The raw file or folder a key is read from (for messages)."""

    def group(self, key: str) -> str:
        """Keys with the same group are read together by one :meth:`read_many` call."""
        return key

    def read_many(self, keys: Sequence[str]) -> Iterator[tuple[str, RawScenario | ScenarioReadError | ScenarioSkipped]]:
        """Read several keys of one group, yielding each scenario or the data error it raised.

        Errors that are not data errors (programming errors) propagate.
        """
        for key in keys:
            try:
                yield key, self.read(key)
            except (ScenarioReadError, ScenarioSkipped) as error:
                yield key, error

    def options(self) -> dict[str, JSONValue]:
        """Every option that changes what is read (fingerprinted by the cache)."""
        return {
            "num_historical_steps": self.num_historical_steps,
            "num_future_steps": self.num_future_steps,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, split={self.split!r}, options={self.options()})"


class AV2Source(ScenarioSource):
    """Argoverse 2 motion forecasting: one folder per scenario (the key is the scenario id)."""

    dataset = "av2"
    default_num_historical_steps = 50
    default_num_future_steps = 60

    def layout_hint(self) -> str:
        return "one folder per scenario holding scenario_<id>.parquet and log_map_archive_<id>.json"

    def keys(self) -> list[str]:
        split_dir = self.check_split_dir()
        return sorted(entry.name for entry in split_dir.iterdir() if entry.is_dir() and not entry.name.startswith("."))

    def path(self, key: str) -> Path:
        return self.split_dir / key

    def read(self, key: str) -> RawScenario:
        from datamodules.readers.av2 import read_av2_scenario

        return read_av2_scenario(
            self.path(key),
            split=self.split,
            num_historical_steps=self.num_historical_steps,
            num_future_steps=self.num_future_steps,
        )


class Argoverse1Source(ScenarioSource):
    """Argoverse 1.1 motion forecasting: one csv per sequence (the key is the file stem).

    Args:
        map_dir: the map folder given to the reader (default: the reader's default, derived from
            ``root``).
    """

    dataset = "argoverse1"
    default_num_historical_steps = 20
    default_num_future_steps = 30

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        map_dir: str | Path | None = None,
        map_radius: float = 50.0,
        min_heading_displacement: float = 1.0,
        **steps: Any,
    ) -> None:
        super().__init__(root, split, **steps)
        self.map_dir = None if map_dir is None else Path(map_dir).expanduser()
        self.map_radius = float(map_radius)
        self.min_heading_displacement = float(min_heading_displacement)

    def layout_hint(self) -> str:
        return "the sequence csv files, in a data/ sub-folder or directly"

    def _csv_dir(self) -> Path:
        data_dir = self.split_dir / "data"
        return data_dir if data_dir.is_dir() else self.split_dir

    def keys(self) -> list[str]:
        self.check_split_dir()
        return sorted((entry.stem for entry in self._csv_dir().glob("*.csv")), key=_natural)

    def path(self, key: str) -> Path:
        return self._csv_dir() / f"{key}.csv"

    def read(self, key: str) -> RawScenario:
        from datamodules.readers.argoverse1 import read_argoverse1_scenario

        return read_argoverse1_scenario(
            self.path(key),
            split=self.split,
            map_dir=self.map_dir,
            num_historical_steps=self.num_historical_steps,
            num_future_steps=self.num_future_steps,
            map_radius=self.map_radius,
            min_heading_displacement=self.min_heading_displacement,
        )

    def options(self) -> dict[str, JSONValue]:
        from datamodules.readers.argoverse1 import DEFAULT_MAP_DIRS

        map_dirs = [self.map_dir] if self.map_dir is not None else [self.root / name for name in DEFAULT_MAP_DIRS]
        return {
            **super().options(),
            "map_dir": None if self.map_dir is None else str(self.map_dir),
            "map_radius": self.map_radius,
            "min_heading_displacement": self.min_heading_displacement,
            "map_files": _file_signature(map_dirs, "*"),
        }


class InteractionSource(ScenarioSource):
    """INTERACTION: v1.2 case files, or raw recordings cut into windows.

    The split folder holds either case csv files (``<location>_<split>.csv``; the key of a case
    is ``<file stem>-<case_id>``, all cases of a file are one group) or one folder per location
    with raw recordings ``vehicle_tracks_<n>.csv`` (+ ``pedestrian_tracks_<n>.csv``), cut into
    windows of ``num_historical_steps + num_future_steps`` frames every ``window_stride`` frames
    (the key is ``<location>-<recording>-f<start frame>``, a recording is one group).

    Args:
        map_dir: the folder of the ``<location>.osm`` maps (default ``root/maps``).
        window_stride: frames between the starts of consecutive recording windows.
        windows: which recording windows this source holds: ``"all"``, or the ``"train"`` /
            ``"val"`` part of a time-based split of each recording
            (:func:`~datamodules.readers.interaction_recordings.split_windows_in_time`, with
            ``val_fraction`` and ``gap_frames``, cut at a frame set by the recording's frame span
            alone, so the training part may use a smaller ``window_stride`` than the validation
            part); each part and stride has its own cache folder.
        train_fraction: the ``"train"`` part keeps only its windows in the last ``train_fraction``
            of its frames, those nearest the validation part (learning curves).
        files: case files only: keep the files whose stem is listed (``None``: every csv file).
        case_range: case files only: ``[first, last]``, keep the cases with ``first <= case_id <= last``
            (``None``: every case). With ``files``, the way to hold out cases of one file, e.g.
            cases 1-32 of a location for training and 33-40 for validation; each selection has its
            own cache folder.
    """

    dataset = "interaction"
    default_val_fraction = 0.2
    default_num_historical_steps = 10
    default_num_future_steps = 30
    task_size = 256

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        map_dir: str | Path | None = None,
        window_stride: int = 10,
        windows: str = "all",
        val_fraction: float = default_val_fraction,
        gap_frames: int | None = None,
        train_fraction: float = 1.0,
        files: Sequence[str] | None = None,
        case_range: Sequence[int] | None = None,
        **steps: Any,
    ) -> None:
        super().__init__(root, split, **steps)
        self.files = None if files is None else sorted(str(name) for name in files)
        if self.files is not None and not self.files:
            raise ValueError("files must name at least one case file stem (or be None for all)")
        self.case_range = None if case_range is None else (int(case_range[0]), int(case_range[-1]))
        if case_range is not None and (len(case_range) != 2 or self.case_range[0] > self.case_range[1]):
            raise ValueError(f"case_range must be [first, last] with first <= last, got {list(case_range)}")
        if windows not in ("all", "train", "val"):
            raise ValueError(f"windows must be 'all', 'train' or 'val', not {windows!r}")
        if int(window_stride) < 1:
            raise ValueError(f"window_stride must be >= 1, got {window_stride}")
        self.map_dir = Path(map_dir).expanduser() if map_dir is not None else self.root / "maps"
        self.window_stride = int(window_stride)
        self.windows = windows
        self.val_fraction = float(val_fraction)
        self.gap_frames = self.window_frames if gap_frames is None else int(gap_frames)
        if not 0.0 < float(train_fraction) <= 1.0:
            raise ValueError(f"train_fraction must be in (0, 1], got {train_fraction}")
        self.train_fraction = float(train_fraction)
        self._is_recording_split: bool | None = None

    @property
    def window_frames(self) -> int:
        return self.num_historical_steps + self.num_future_steps

    @property
    def cache_name(self) -> str:
        """``<dataset>_<split>``; for recordings also the options that choose the windows (part, stride,
        and a non-default split), so that differently cut windows of one recording never share a cache
        folder (one would otherwise rebuild it under the other)."""
        name = super().cache_name
        if not self.is_recording_split():
            if self.files is not None:
                name += "_" + "+".join(self.files)
            if self.case_range is not None:
                name += f"_cases{self.case_range[0]}-{self.case_range[1]}"
            return name
        if self.windows != "all":
            name += f"_{self.windows}"
            if (self.val_fraction, self.gap_frames) != (self.default_val_fraction, self.window_frames):
                name += f"_val{self.val_fraction:g}_gap{self.gap_frames}"
            if self.windows == "train" and self.train_fraction != 1.0:
                name += f"_last{self.train_fraction:g}"
        return name + f"_stride{self.window_stride}"

    def layout_hint(self) -> str:
        return "INTERACTION case csv files, or one folder per location with vehicle_tracks_<n>.csv recordings"

    def _case_files(self) -> list[Path]:
        """The split's case csv files, those named by ``files`` only (each must exist)."""
        found = sorted(self.split_dir.glob("*.csv"))
        if self.files is None:
            return found
        missing = sorted(set(self.files) - {path.stem for path in found})
        if missing:
            raise FileNotFoundError(f"{self.split_dir}: no case file {missing} (files: {self.files})")
        return [path for path in found if path.stem in self.files]

    def _recordings(self) -> list[Path]:
        return sorted(self.split_dir.glob("*/vehicle_tracks_*.csv"))

    def is_recording_split(self) -> bool:
        """Whether the split folder holds raw recordings (else case files)."""
        if self._is_recording_split is None:
            self._is_recording_split = not any(self.split_dir.glob("*.csv")) and bool(self._recordings())
        return self._is_recording_split

    def keys(self) -> list[str]:
        self.check_split_dir()
        if not self.is_recording_split():
            if self.windows != "all":
                raise ValueError(
                    f"{self.split_dir} holds case files: windows={self.windows!r} applies to recordings only"
                )
            first, last = self.case_range if self.case_range is not None else (None, None)
            return [
                f"{csv.stem}-{case}"
                for csv in self._case_files()
                for case in list_interaction_cases(csv)
                if first is None or first <= case <= last
            ]
        if self.files is not None or self.case_range is not None:
            raise ValueError(f"{self.split_dir} holds recordings: files / case_range apply to case files only")
        return [
            f"{vehicle_csv.parent.name}-{vehicle_csv.stem}-f{start}"
            for vehicle_csv in self._recordings()
            for start in self._window_starts(vehicle_csv)
        ]

    def _window_starts(self, vehicle_csv: Path) -> list[int]:
        """The start frames of this source's windows of one recording."""
        return window_starts(
            vehicle_csv, self.window_frames, self.window_stride, self.windows, self.val_fraction, self.gap_frames,
            self.train_fraction,
        )  # fmt: skip

    def _parse(self, key: str) -> tuple[Path, int]:
        """The file and the case id / start frame of a key."""
        stem, _, number = key.rpartition("-")
        if self.is_recording_split():
            location, _, recording = stem.partition("-")
            return self.split_dir / location / f"{recording}.csv", int(number.removeprefix("f"))
        return self.split_dir / f"{stem}.csv", int(number)

    def path(self, key: str) -> Path:
        return self._parse(key)[0]

    def group(self, key: str) -> str:
        return key.rpartition("-")[0]

    def _map_path(self, location: str) -> Path:
        return self.map_dir / f"{location}.osm"

    def read(self, key: str) -> RawScenario:
        ((_, result),) = self.read_many([key])
        if isinstance(result, Exception):
            raise result
        return result

    def read_many(self, keys: Sequence[str]) -> Iterator[tuple[str, RawScenario | ScenarioReadError | ScenarioSkipped]]:
        parsed = [self._parse(key) for key in keys]
        path = parsed[0][0]
        if any(other != path for other, _ in parsed):
            raise ValueError(f"read_many got keys of several files: {sorted({str(p) for p, _ in parsed})}")
        numbers = [number for _, number in parsed]
        skipped: list[tuple[int, str]] = []
        options = {"num_historical_steps": self.num_historical_steps, "num_future_steps": self.num_future_steps}
        try:
            if self.is_recording_split():
                result = cut_recording(
                    path, self._map_path(path.parent.name), stride=self.window_stride,
                    split=self.split if self.windows == "all" else self.windows, start_frames=numbers, **options,
                )  # fmt: skip
                scenarios = {int(raw.extras["start_frame"]): raw for raw in result.scenarios}
                skipped = result.skipped
            else:
                cases = read_interaction_cases(
                    path,
                    self._map_path(location_of(path)),
                    split=self.split,
                    case_ids=numbers,
                    skipped=skipped,
                    **options,
                )
                scenarios = {raw.case_id: raw for raw in cases}
        except ScenarioReadError as error:
            for key in keys:
                yield key, error
            return
        reasons = dict(skipped)
        for key, number in zip(keys, numbers, strict=True):
            if number in scenarios:
                yield key, scenarios[number]
            elif number in reasons:
                yield key, ScenarioSkipped(path, reasons[number])
            else:
                raise RuntimeError(f"{path}: the reader returned nothing for {key!r}")

    def options(self) -> dict[str, JSONValue]:
        selection = {"files": self.files, "case_range": None if self.case_range is None else list(self.case_range)}
        return {
            **super().options(),
            "map_dir": str(self.map_dir),
            "window_stride": self.window_stride,
            "windows": self.windows,
            "val_fraction": self.val_fraction,
            "gap_frames": self.gap_frames,
            **{key: value for key, value in selection.items() if value is not None},  # (older caches lack them)
            "map_files": _file_signature([self.map_dir], "*.osm"),
        }


def _file_signature(folders: Sequence[Path], pattern: str) -> list[list[JSONValue]]:
    """``[folder/name, size]`` of the files matching ``pattern`` in ``folders`` (map changes invalidate)."""
    return [
        [f"{folder.name}/{path.name}", path.stat().st_size]
        for folder in folders
        if folder.is_dir()
        for path in sorted(folder.glob(pattern))
        if path.is_file()
    ]


def _natural(name: str) -> tuple[int, int | str]:
    """Sort numeric file stems by number (``2`` before ``10``), others by name after them."""
    return (0, int(name)) if name.isdigit() else (1, name)


def check_key(key: str) -> str:
    """Return ``key`` if it is usable as a cache file name, else raise ``ValueError``."""
    if not _SAFE_KEY.match(key) or len(key) > 200:
        raise ValueError(f"scenario key {key!r} is not a safe file name (letters, digits, '.', '_', '-')")
    return key
