"""The per-sample table streamed to Parquet chunk by chunk: read back it is the in-memory table
bit for bit, and the statistics and figures computed from the stream are the in-memory ones."""

import csv
import json

import numpy as np
import pytest

from companion.figures.montecarlo import write_figures
from companion.offline.montecarlo.campaign import (
    INPUT_COLUMNS,
    INPUTS,
    OUTPUTS,
    per_sample_table,
    run_campaign,
    statistics,
)
from companion.offline.montecarlo.settings import load_campaign
from companion.offline.montecarlo.store import TableSink, read_table

from .conftest import CASE2, companion

pytest.importorskip("pyarrow")


def _bits(x):
    x = np.asarray(x)
    return x.tobytes() if x.dtype.kind == "f" else [str(v) for v in x.tolist()]


@pytest.mark.parametrize(("model", "n", "chunk"), [("ideal", 5000, 1234), ("kinematic", 9, 4)])
def test_parquet_round_trip_and_statistics_from_the_stream(
    tmp_path, short_kinematic, model, n, chunk
):
    cfg, campaign = load_campaign(CASE2 if model == "ideal" else short_kinematic)
    mem = run_campaign(cfg, campaign, n, 6, model, workers=1)
    sink = TableSink(tmp_path / "out", n)
    streamed = run_campaign(cfg, campaign, n, 6, model, workers=1, chunk_size=chunk, sink=sink)
    assert streamed.arrays is None and streamed.samples is None
    back = read_table(tmp_path / "out" / "samples.parquet")
    assert list(back) == ["index"] + INPUT_COLUMNS + OUTPUTS
    assert back["index"].tolist() == list(range(n))
    for name, col in zip(INPUT_COLUMNS, INPUTS, strict=True):
        assert _bits(back[name]) == _bits(mem.samples[col]), name
    for name in OUTPUTS:
        assert _bits(back[name]) == _bits(mem.arrays[name]), name
    assert back["feasible"].dtype == bool and back["reason"].dtype == object
    ts = lambda s: {k: v for k, v in s.items() if k != "timing"}  # noqa: E731
    assert ts(statistics(streamed)) == ts(statistics(mem))
    # samples.csv written from the stream is the in-memory table, row for row.
    cols, rows = per_sample_table(mem)
    with open(tmp_path / "out" / "samples.csv", newline="", encoding="utf-8") as fh:
        text = list(csv.reader(fh))
    assert text[0] == cols and len(text) == n + 1
    for got, want in zip(text[1:], rows, strict=True):
        assert got == [
            "" if isinstance(v, float) and v != v else (repr(v) if isinstance(v, float) else str(v))
            for v in (x.item() if hasattr(x, "item") else x for x in want)
        ]
    # Figures from the stream.
    figs = write_figures(tmp_path / "figs", streamed)
    assert len(figs) == 4 and all(p.read_bytes()[:4] == b"\x89PNG" for p in figs)


def test_cli_out_writes_parquet(tmp_path):
    out = tmp_path / "mc"
    p = companion("montecarlo", CASE2, "--n", "700", "--json", "--out", out)
    assert p.returncode == 0, p.stderr
    files = json.loads(p.stdout)["files"]
    assert str(out / "samples.parquet") in files
    back = read_table(out / "samples.parquet")
    assert back["index"].size == 700
    summary = json.loads((out / "summary.json").read_text())
    assert summary["feasible"] == int(back["feasible"].sum())
