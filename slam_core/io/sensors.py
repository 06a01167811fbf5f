"""Fast, strict readers for the sensor CSV files.

pyarrow parses the files (multi-threaded, ~1 s for a full drive's 230 MB lidar file).
When it refuses a file, a slow line-by-line pass finds the first bad line and cell so the
error names them exactly; the fast path never pays for that.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from slam_core.errors import DatasetError

# pyarrow reads in 1 MiB blocks and needs a whole line in a block; a longer line is not
# a sensor row, and reading it whole would cost its size in memory.
MAX_LINE_BYTES = 1 << 20


def _lines(handle: BinaryIO, path: Path) -> Iterator[tuple[int, bytes]]:
    number = 0
    while raw := handle.readline(MAX_LINE_BYTES + 1):
        number += 1
        if len(raw) > MAX_LINE_BYTES:
            raise DatasetError(
                f"line is longer than {MAX_LINE_BYTES} bytes", file=path, line=number
            )
        yield number, raw


def _diagnose(path: Path, n_columns: int | None, integer_columns: set[int]) -> DatasetError:
    """Locate the first malformed line of a CSV file pyarrow refused."""
    with path.open("rb") as handle:
        for number, raw in _lines(handle, path):
            try:
                line = raw.decode("utf-8").strip()
            except UnicodeDecodeError:
                return DatasetError("line is not UTF-8 text", file=path, line=number)
            if not line:
                continue
            cells = line.split(",")
            if n_columns is None:
                n_columns = len(cells)
            if len(cells) != n_columns:
                return DatasetError(
                    f"expected {n_columns} columns, found {len(cells)}", file=path, line=number
                )
            for col, cell in enumerate(cells):
                cell = cell.strip()
                try:
                    if col in integer_columns:
                        if not -(2**63) <= int(cell) < 2**63:
                            return DatasetError(
                                f"'{cell[:40]}' is outside the int64 range",
                                file=path,
                                line=number,
                                field=f"column {col}",
                            )
                    else:
                        float(cell)
                except ValueError:
                    kind = "an integer" if col in integer_columns else "a number"
                    return DatasetError(
                        f"'{cell[:40]}' is not {kind}",
                        file=path,
                        line=number,
                        field=f"column {col}",
                    )
    return DatasetError("could not be parsed as CSV", file=path)


def read_csv_columns(
    path: Path,
    *,
    n_columns: int | None,
    integer_columns: tuple[int, ...] = (0,),
    float_dtype: type[np.floating] = np.float64,
) -> tuple[list[np.ndarray], int]:
    """Columns of a header-less CSV file as numpy arrays, and the column count.

    ``n_columns=None`` takes the count from the first line (the lidar file, whose beam
    count comes from the data). Integer columns are int64, the others ``float_dtype``.
    """
    if not path.is_file():
        raise DatasetError("missing sensor file", file=path)
    if path.stat().st_size == 0:
        raise DatasetError("empty file", file=path)
    if n_columns is None:
        with path.open("rb") as handle:
            first = next(_lines(handle, path), (1, b""))[1].strip()
        if not first:
            raise DatasetError("first line is empty", file=path, line=1)
        n_columns = first.count(b",") + 1
    ints = set(integer_columns)
    names = [f"c{i}" for i in range(n_columns)]
    float_type = pa.float32() if float_dtype == np.float32 else pa.float64()
    types = {name: (pa.int64() if i in ints else float_type) for i, name in enumerate(names)}
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(column_names=names, block_size=1 << 20),
            parse_options=pacsv.ParseOptions(delimiter=","),
            convert_options=pacsv.ConvertOptions(
                column_types=types,
                # Only an empty cell is missing; 'nan' must parse as NaN and be reported.
                null_values=[""],
                strings_can_be_null=False,
                quoted_strings_can_be_null=False,
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise _diagnose(path, n_columns, ints) from exc
    if table.num_rows == 0:
        raise DatasetError("no data rows", file=path)
    columns = []
    for i in range(n_columns):
        column = table.column(i)
        if column.null_count:
            row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
            raise DatasetError("empty cell", file=path, line=row + 1, field=f"column {i}")
        columns.append(numeric_numpy(column))
    return columns, n_columns


_NUMPY_TYPES = {pa.int64(): np.int64, pa.float32(): np.float32, pa.float64(): np.float64}


def numeric_numpy(column: pa.ChunkedArray) -> np.ndarray:
    """A numeric column without nulls as one new numpy array, read from its buffers:
    pyarrow's own ``to_numpy`` imports pandas on first use (over a second of a run's
    start-up, for nothing pandas does)."""
    dtype = np.dtype(_NUMPY_TYPES[column.type])
    parts = [
        np.frombuffer(
            chunk.buffers()[1], dtype, count=len(chunk), offset=chunk.offset * dtype.itemsize
        )
        for chunk in column.chunks
    ]
    return np.concatenate(parts) if parts else np.empty(0, dtype)


def check_finite(values: np.ndarray, path: Path, first_column: int = 1) -> None:
    """Raise on the first NaN or inf of an (N,) or (N, K) array, naming line and column."""
    # A sum is finite exactly when every value is (cheap on the good path); find the cell
    # only when it is not.
    if np.isfinite(values.sum(dtype=np.float64)):
        return
    bad = ~np.isfinite(values)
    if bad.any():
        row, *col = np.argwhere(bad)[0]
        column = first_column + (int(col[0]) if col else 0)
        value = values[(row, *col)]
        raise DatasetError(
            f"value {value} is not finite", file=path, line=int(row) + 1, field=f"column {column}"
        )


def check_timestamps(t_ns: np.ndarray, path: Path) -> None:
    """Timestamps must be positive and strictly increasing (no repeats, no steps back)."""
    if t_ns[0] <= 0:
        raise DatasetError(
            f"timestamp {t_ns[0]} is not positive", file=path, line=1, field="column 0"
        )
    steps = np.diff(t_ns)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        what = "repeats" if steps[i - 1] == 0 else "goes backwards"
        raise DatasetError(
            f"timestamp {t_ns[i]} {what} (previous line: {t_ns[i - 1]})",
            file=path,
            line=i + 1,
            field="column 0",
        )
