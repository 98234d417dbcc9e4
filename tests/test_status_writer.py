"""Console status and progress bars: redrawn in place on a terminal only; a log file or pipe
gets plain lines (at most one status line every plain_period_s) and no control bytes."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.core.outputs import StatusWriter, progress_enabled

ROOT = Path(__file__).resolve().parents[1]
CONTROL = ("\r", "\x1b")


@pytest.fixture
def tty():
    """A real terminal: the slave side of a pseudo-terminal, read back from the master."""
    master, slave = os.openpty()
    stream = open(slave, "w", buffering=1, encoding="utf-8")  # noqa: SIM115 - closed below
    os.set_blocking(master, False)

    def read() -> str:
        stream.flush()
        chunks = []
        while True:
            try:
                b = os.read(master, 65536)
            except BlockingIOError:
                break
            if not b:
                break
            chunks.append(b)
        return b"".join(chunks).decode()

    yield stream, read
    stream.close()
    os.close(master)


def test_plain_stream_gets_plain_lines_spaced_by_the_period():
    out = io.StringIO()
    w = StatusWriter(out, period_s=0.5, plain_period_s=5.0)
    assert not w.tty
    shown = []
    for t in (0.0, 0.5, 1.0, 4.9, 5.0, 7.0, 10.0, 10.2):
        if w.due(t):
            w.update(f"status {t}", t)
            shown.append(t)
    assert shown == [0.0, 5.0, 10.0]
    w.notice("notice: arrived")
    w.close()
    text = out.getvalue()
    assert not any(c in text for c in CONTROL)
    assert text.splitlines() == ["status 0.0", "status 5.0", "status 10.0", "notice: arrived"]


def test_terminal_redraws_in_place_and_ends_with_a_newline(tty):
    stream, read = tty
    w = StatusWriter(stream, period_s=0.5, plain_period_s=5.0)
    assert w.tty
    for t in (0.0, 0.2, 0.5):
        if w.due(t):
            w.update(f"status {t}", t)
    w.notice("notice: arrived")
    assert w.due(1.0)
    w.update("status 1.0", 1.0)
    w.close()
    text = read().replace("\r\n", "\n")  # the terminal's output processing (ONLCR)
    assert text.count("\r\x1b[K") == 4  # three redraws and the notice
    assert "status 0.2" not in text  # inside the period
    assert text.endswith("status 1.0\n")  # the last status line stays visible
    assert "\r\x1b[Knotice: arrived\n" in text


def test_close_without_status_writes_nothing(tty):
    stream, read = tty
    StatusWriter(stream).close()
    out = io.StringIO()
    StatusWriter(out).close()
    assert read() == "" and out.getvalue() == ""


def test_a_stream_without_isatty_is_plain():
    class Sink:
        def __init__(self):
            self.parts = []

        def write(self, s):
            self.parts.append(s)

        def flush(self):
            pass

    s = Sink()
    w = StatusWriter(s)
    w.update("x", 0.0)
    assert not w.tty and s.parts == ["x\n"]


def test_progress_only_on_a_terminal(tty):
    stream, _ = tty
    assert progress_enabled(stream, quiet=False)
    assert not progress_enabled(stream, quiet=True)
    assert not progress_enabled(io.StringIO(), quiet=False)


def test_simulate_sweep_bar_stays_off_a_pipe(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", "configs/paper/case2.toml", "--model",
         "kinematic", "--plot", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "et_vs_k_sweep.png").is_file()  # the sweep ran
    assert not any(c in p.stderr for c in CONTROL), p.stderr[:300]
    assert "e_t sweep" not in p.stderr
