"""Where and when a benchmark ran: the machine, its load, the checkout's revision, the date and
the command, as every table's caption states them (docs/benchmarks.md)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path


def cpu_model() -> str:
    """The CPU model name (``/proc/cpuinfo`` on Linux, ``platform.processor()`` otherwise)."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, or an empty string where there are none."""
    if not hasattr(os, "getloadavg"):
        return ""
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def machine_line(load: str | None = None) -> str:
    """CPU model, cores, Python and OS of this machine, and ``load`` (the load average when the
    suite started; now when not given)."""
    load = load_average() if load is None else load
    return (
        f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{platform.system()} {platform.release()}"
        + (f", load average at start {load}" if load else "")
    )


def git_revision() -> str:
    """The checkout's commit (with ``+dirty`` when the tree has changes), or ``unknown``."""
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def now_utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")


def command_line() -> str:
    """The command that is running, as the user would type it."""
    argv = sys.argv[1:] if sys.argv else []
    return "bpda-slam " + " ".join(argv) if argv else "bpda-slam bench"
