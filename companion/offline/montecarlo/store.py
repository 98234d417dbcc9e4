"""Where a campaign's per-sample table goes, chunk by chunk: samples.parquet (pyarrow) and, for
campaigns small enough to read as text, samples.csv.

Each chunk is appended as it completes (in index order, campaign._ordered), so a campaign of a
million engagements holds a few chunks in memory, never the table; the statistics and the
figures then read the columns they need back from the Parquet file, one at a time
(`column`). pyarrow is imported here only, when a table is written.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from companion.offline.montecarlo.campaign import chunk_table

CSV_MAX_ROWS = 200_000  # above this samples.csv is not written (Parquet only): ~60 MB of text


def _csv_strings(values: np.ndarray) -> list:
    """samples.csv's cells: floats as repr (round-trip exact), nan as an empty cell."""
    if values.dtype.kind == "f":
        return ["" if v != v else repr(v) for v in values.tolist()]
    return values.tolist()


class TableSink:
    """samples.parquet (always) and samples.csv (n <= CSV_MAX_ROWS) in `out_dir`."""

    def __init__(self, out_dir: str | Path, n: int, row_group: int = 100_000) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.parquet = self.dir / "samples.parquet"
        self.csv = self.dir / "samples.csv" if n <= CSV_MAX_ROWS else None
        self.row_group = row_group
        self._writer = None
        self._csv_fh = None
        self._csv = None
        self.rows = 0

    @property
    def files(self) -> list[Path]:
        return [self.parquet] + ([self.csv] if self.csv else [])

    def write(self, lo: int, part: dict, out: dict) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols, data = chunk_table(lo, part, out)
        arrays = []
        for name, v in zip(cols, data, strict=True):
            if name == "reason":
                arrays.append(pa.array([str(r) for r in v], type=pa.string()))
            else:
                arrays.append(pa.array(np.asarray(v)))
        table = pa.Table.from_arrays(arrays, names=cols)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.parquet, table.schema)
        self._writer.write_table(table, row_group_size=self.row_group)
        if self.csv is not None:
            if self._csv is None:
                self._csv_fh = open(self.csv, "w", newline="", encoding="utf-8")  # noqa: SIM115
                self._csv = csv.writer(self._csv_fh)
                self._csv.writerow(cols)
            self._csv.writerows(zip(*(_csv_strings(np.asarray(v)) for v in data), strict=True))
        self.rows += len(data[0])

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._csv_fh is not None:
            self._csv_fh.close()
            self._csv_fh = self._csv = None

    def column(self, name: str) -> np.ndarray:
        """One column of the written table, as numpy (strings as an object array)."""
        import pyarrow.parquet as pq

        col = pq.read_table(self.parquet, columns=[name]).column(name)
        return col.to_numpy(zero_copy_only=False)


def read_table(path: str | Path) -> dict[str, np.ndarray]:
    """samples.parquet back as a dict of numpy columns (for tests and analysis)."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    return {name: t.column(name).to_numpy(zero_copy_only=False) for name in t.column_names}
