"""The one header line every benchmark prints: what it ran on and how busy that was.

Imported by the benchmark scripts of this folder (run as ``python tests/benchmarks/X.py``,
so this folder is on sys.path): ``from machine import machine``.
"""

from __future__ import annotations

import os
import platform


def machine() -> str:
    """Host, OS, CPUs, processor, load average (1/5/15 min), Python and numpy versions: on a
    shared machine the load says how far the wall-clock figures can be trusted."""
    try:
        load = "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        load = "load average n/a"
    try:
        import numpy

        np_version = f", numpy {numpy.__version__}"
    except ImportError:
        np_version = ""
    return (
        f"{platform.node()}: {platform.system()} {platform.release()} {platform.machine()}, "
        f"{os.cpu_count()} CPUs, {platform.processor() or 'cpu n/a'}, {load}, "
        f"Python {platform.python_version()} ({platform.python_implementation()}){np_version}"
    )
