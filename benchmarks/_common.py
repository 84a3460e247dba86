"""Helpers shared by the benchmark scripts (run as `python benchmarks/bench_*.py`)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (or what platform knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages, as text (the machine may be shared)."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def write_section(path: Path, heading: str, body: str, title: str = "# Benchmarks") -> None:
    """Replace (or append) the ``heading`` section of a markdown file, leaving the others alone."""
    text = path.read_text() if path.exists() else f"{title}\n\nEach section is written by the script it names, under `benchmarks/`.\n"
    lines = text.splitlines(keepends=True)
    start = next((k for k, line in enumerate(lines) if line.rstrip() == heading), None)
    new = f"{heading}\n\n{body.rstrip()}\n"
    if start is None:
        out = text.rstrip("\n") + "\n\n" + new
    else:
        end = next((k for k in range(start + 1, len(lines)) if lines[k].startswith("## ")), len(lines))
        tail = "".join(lines[end:])
        out = "".join(lines[:start]) + new + ("\n" + tail if tail else "")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(out)


def reset_hwm() -> bool:
    """Reset VmHWM to the current VmRSS (``clear_refs`` 5); False where the kernel does not allow it."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def trim() -> None:
    """Return freed heap memory to the kernel (glibc), so VmRSS counts live memory only."""
    import gc

    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
