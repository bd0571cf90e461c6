"""Run files: every recorded tick as a row, `.parquet` or `.csv` by the suffix, with metadata.

Parquet keeps the metadata in the file's schema; CSV gets a `<name>.meta.json` beside it. Units are
SI, forces in the world frame with DESIGN.md's signs, positions in the workpiece frame.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from controller.modes import Mode, Phase
from controller.record import COL, COLUMNS

FORMAT_VERSION = 1
META_KEY = b"polishcell"


class RunFileError(ValueError):
    """A run file that cannot be written or read as asked."""


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".parquet", ".csv"):
        raise RunFileError(f"run file must end in .parquet or .csv, got {path.name!r}")
    return suffix


def to_columns(rows: np.ndarray) -> dict[str, Any]:
    """Record rows (n, len(COLUMNS)) to named columns; mode and phase as names."""
    if rows.ndim != 2 or rows.shape[1] != len(COLUMNS):
        raise RunFileError(f"rows must have shape (n, {len(COLUMNS)}), got {rows.shape}")
    cols: dict[str, Any] = {name: rows[:, i] for i, name in enumerate(COLUMNS)}
    cols["mode"] = [Mode(int(v)).name.lower() for v in rows[:, COL["mode"]]]
    cols["phase"] = [Phase(int(v)).name.lower() for v in rows[:, COL["phase"]]]
    cols["in_contact"] = rows[:, COL["in_contact"]] > 0.5
    cols["spindle"] = rows[:, COL["spindle"]] > 0.5
    return cols


def write_run(
    path: str | Path,
    rows: np.ndarray,
    metadata: dict[str, Any],
    columns: Sequence[str] | None = None,
) -> Path:
    """Write the rows' columns (all, or those named, in that order)."""
    path = Path(path)
    suffix = _suffix(path)
    cols = to_columns(rows)
    names = list(COLUMNS) if columns is None else list(columns)
    unknown = [n for n in names if n not in COL]
    if unknown:
        raise RunFileError(f"no such columns: {unknown}")
    cols = {n: cols[n] for n in names}
    meta = {"format_version": FORMAT_VERSION, "columns": names, **metadata}
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".parquet":
        arrays = {}
        for name, values in cols.items():
            if isinstance(values, np.ndarray) and values.dtype.kind == "f":
                arrays[name] = pa.array(values, mask=np.isnan(values))
            else:
                arrays[name] = pa.array(values)
        table = pa.table(arrays)
        table = table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
        pq.write_table(table, path)
    else:
        with path.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(names)
            for i in range(rows.shape[0]):
                writer.writerow([_cell(cols[name][i]) for name in names])
        Path(str(path) + ".meta.json").write_text(json.dumps(meta, indent=2))
    return path


def _cell(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, str):
        return value
    v = float(value)
    return "" if math.isnan(v) else repr(v)


def read_run(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Columns (numpy arrays; mode/phase as str arrays) and metadata of a run file."""
    path = Path(path)
    suffix = _suffix(path)
    if not path.exists():
        raise RunFileError(f"no such run file: {path}")
    if suffix == ".parquet":
        table = pq.read_table(path)
        raw = (table.schema.metadata or {}).get(META_KEY)
        if raw is None:
            raise RunFileError(f"{path.name} has no polishcell metadata")
        meta = json.loads(raw)
        out: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            if pa.types.is_floating(col.type):
                out[name] = col.to_numpy(zero_copy_only=False).astype(float)
            else:
                out[name] = np.asarray(col.to_pylist())
        return out, meta
    meta_path = Path(str(path) + ".meta.json")
    if not meta_path.exists():
        raise RunFileError(f"{path.name} has no metadata file {meta_path.name}")
    meta = json.loads(meta_path.read_text())
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        data: list[list[str]] = [[] for _ in header]
        for record in reader:
            for i, v in enumerate(record):
                data[i].append(v)
    out = {}
    for name, values in zip(header, data, strict=True):
        if name in ("mode", "phase"):
            out[name] = np.asarray(values)
        elif name in ("in_contact", "spindle"):
            out[name] = np.asarray([v == "1" for v in values])
        else:
            out[name] = np.asarray([float(v) if v else math.nan for v in values])
    return out, meta


def write_run_bytes(
    rows: np.ndarray, metadata: dict[str, Any], fmt: str, columns: Sequence[str] | None = None
) -> tuple[bytes, str]:
    """A run file in memory: (content, media type) for `csv` or `parquet`; all columns, or those
    named."""
    import tempfile

    suffix = {"csv": ".csv", "parquet": ".parquet"}.get(fmt)
    if suffix is None:
        raise RunFileError(f"format must be csv or parquet, got {fmt!r}")
    with tempfile.TemporaryDirectory() as tmp:
        path = write_run(Path(tmp) / f"run{suffix}", rows, metadata, columns)
        data = path.read_bytes()
    media = "text/csv" if fmt == "csv" else "application/vnd.apache.parquet"
    return data, media
