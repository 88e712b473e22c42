"""Checks of a submission file from someone else, made before any of its data is read.

``gamdtp validate-submission`` reads files that others send. A hostile file can declare far more
data than it holds (a zip bomb, an h5 dataset or parquet file whose declared shape or row count needs
terabytes), name zip members with absolute or ``..`` paths, hold data of unexpected types, or point
an h5 dataset at another file of the machine (external storage, external links, virtual datasets).
Each function here looks only at the metadata (zip central directory, h5 object headers, parquet
footer) and raises :class:`RefusedFile` with a one-line reason; what they let through is bounded by
``max_bytes`` of decoded data, so the data read afterwards is too.
"""

from __future__ import annotations

import zipfile
from pathlib import Path, PurePosixPath
from typing import Any

DEFAULT_MAX_MIB = 2048
"""The default bound on the data a submission may declare (``--max-mib``)."""

MAX_ZIP_MEMBERS = 1000
PANDAS_ROW_BYTES = 512


class RefusedFile(ValueError):
    """A submission file refused before reading its data (the message says why, in one line)."""


def _mib(size: float) -> str:
    return f"{size / 2**20:,.0f} MiB"


def _check_total(declared: float, max_bytes: int, what: str) -> None:
    if declared > max_bytes:
        raise RefusedFile(
            f"{what} declares {_mib(declared)} of data, more than the limit of {_mib(max_bytes)} "
            "(raise it with --max-mib if the file is genuine)"
        )


def unsafe_member_name(name: str) -> str:
    """Why a zip member name is unsafe (absolute, a drive, ``..``, backslashes, control characters), or ``""``."""
    if "\\" in name:
        return "contains a backslash"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return "is an absolute path"
    if ".." in PurePosixPath(name).parts:
        return "climbs out of the archive with '..'"
    if any(ord(c) < 32 for c in name):
        return "contains control characters"
    return ""


def check_zip(archive: zipfile.ZipFile, max_bytes: int) -> list[zipfile.ZipInfo]:
    """The file members of a zip whose central directory is safe to read: refused are member names that
    are unsafe or repeated, more than :data:`MAX_ZIP_MEMBERS` members, encrypted members, and declared
    (uncompressed) sizes above ``max_bytes`` in all. Python's ``zipfile`` never inflates a member
    beyond its declared size (a member that holds more fails its CRC check), so reading them is bounded."""
    infos = archive.infolist()
    if len(infos) > MAX_ZIP_MEMBERS:
        raise RefusedFile(f"the zip has {len(infos)} members, more than {MAX_ZIP_MEMBERS}")
    seen: set[str] = set()
    for info in infos:
        reason = unsafe_member_name(info.filename)
        if reason:
            raise RefusedFile(f"zip member {info.filename!r} {reason}")
        if info.filename in seen:
            raise RefusedFile(f"zip member {info.filename!r} appears more than once")
        seen.add(info.filename)
        if info.flag_bits & 0x1:
            raise RefusedFile(f"zip member {info.filename!r} is encrypted")
        _check_total(info.file_size, max_bytes, f"zip member {info.filename!r}")
    _check_total(sum(info.file_size for info in infos), max_bytes, "the zip")
    return [info for info in infos if not info.is_dir()]


def check_file_sizes(paths: list[Path], max_bytes: int) -> None:
    """Plain files: their sizes on disk in all at most ``max_bytes``."""
    _check_total(sum(path.stat().st_size for path in paths), max_bytes, "the csv files")


def check_h5_table(file: Any, name: str, columns: int, what: str, max_bytes: int) -> Any:
    """The h5 dataset ``name`` of an open ``h5py.File`` if it is a plain numeric table of ``columns`` columns
    (``what`` names them) stored in this file, with at most ``max_bytes`` as float64; its data is not read."""
    import h5py

    link = file.get(name, getlink=True)
    if not isinstance(link, h5py.HardLink):
        raise RefusedFile(f"{name!r} is a {type(link).__name__}, not a dataset stored in this file")
    dataset = file[name]
    if not isinstance(dataset, h5py.Dataset):
        raise RefusedFile(f"{name!r} is a {type(dataset).__name__}, not a dataset")
    if dataset.is_virtual or dataset.external:
        raise RefusedFile(f"dataset {name!r} takes its data from other files (virtual or external storage)")
    dtype = dataset.dtype
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in "fiu":
        raise RefusedFile(f"dataset {name!r} has type {dtype}, expected plain numbers (float or int)")
    if len(dataset.shape) != 2 or dataset.shape[1] != columns:
        raise RefusedFile(f"dataset {name!r} must have {columns} columns ({what}), got shape {dataset.shape}")
    _check_total(dataset.shape[0] * columns * 8.0, max_bytes, f"dataset {name!r}")
    return dataset


def check_parquet(path: Path, types: dict[str, str], max_bytes: int) -> None:
    """A parquet file's footer: exactly the columns of ``types`` (``"string"``, ``"float"`` or
    ``"float list"``) with those Arrow types, and a decoded size of at most ``max_bytes``: its
    uncompressed pages, and also 8 bytes a value plus :data:`PANDAS_ROW_BYTES` a row (the Python objects
    pandas makes), so that run-length or dictionary encoded columns count what they expand to."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    checks = {
        "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
        "float": pa.types.is_floating,
        "float list": lambda t: (
            (pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t))
            and pa.types.is_floating(t.value_type)
        ),
    }
    metadata = pq.read_metadata(path)
    schema = metadata.schema.to_arrow_schema()
    if sorted(schema.names) != sorted(types):
        raise RefusedFile(f"columns must be {list(types)}, got {schema.names}")
    for field in schema:
        if not checks[types[field.name]](field.type):
            raise RefusedFile(f"column {field.name!r} has type {field.type}, expected {types[field.name]}")
    groups = [metadata.row_group(i) for i in range(metadata.num_row_groups)]
    _check_total(sum(group.total_byte_size for group in groups), max_bytes, "the parquet file")
    values = sum(group.column(i).num_values for group in groups for i in range(group.num_columns))
    _check_total(8.0 * values + PANDAS_ROW_BYTES * metadata.num_rows, max_bytes, "the parquet file")
