"""Run logs and result exports of two strategies on one world, written by the command line
(``bpda-slam run SPEC --strategy S --log S.mcap --export S.json``), for the tests of the
two-log view; and the disagreement count computed from the two exports alone."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

PAIR_SPEC = "sim:clutter?frames=150"
"""A shortened sim:clutter, quick to run, on which bpda-gmm and nn still associate enough
detections differently (docs/viewer.md "Two runs side by side" gives the count)."""
STRATEGIES = ("bpda-gmm", "nn")


def run_logs(spec: str, out: Path, strategies: tuple[str, ...] = STRATEGIES) -> dict[str, Path]:
    """``{strategy: log path}``; the exports are beside them (``<strategy>.json``). The runs
    are started together (separate processes)."""
    out.mkdir(parents=True, exist_ok=True)
    procs = {}
    for s in strategies:
        cmd = [sys.executable, "-m", "bpda_slam.app.cli", "run", spec, "--strategy", s]
        cmd += ["--log", str(out / f"{s}.mcap"), "--export", str(out / f"{s}.json"), "--quiet"]
        procs[s] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    for s, p in procs.items():
        text, _ = p.communicate(timeout=600)
        assert p.returncode == 0, f"run {s} failed: {text.decode(errors='replace')}"
    return {s: out / f"{s}.mcap" for s in strategies}


def export_assignment(path: Path) -> dict[tuple[int, int], int | None]:
    """(frame, detection index) -> final landmark, from a result export (DESIGN.md §6)."""
    data = json.loads(path.read_text(encoding="utf-8"))
    return {(int(a["frame"]), int(a["index"])): a["landmark"] for a in data["associations"]}


def expected_disagreements(
    export_a: Path, export_b: Path
) -> tuple[int, dict[int, int], dict[tuple[int, int], tuple[int | None, int | None]]]:
    """From the two exports only: the number of detections whose landmarks do not
    correspond, the correspondence (A's landmark -> B's, the one-to-one matching with the
    most shared detections) and every detection's (A landmark, B landmark)."""
    from scipy.optimize import linear_sum_assignment

    a, b = export_assignment(export_a), export_assignment(export_b)
    keys = set(a) | set(b)
    both = [k for k in keys if a.get(k) is not None and b.get(k) is not None]
    la = sorted({a[k] for k in both})
    lb = sorted({b[k] for k in both})
    m = np.zeros((len(la), len(lb)))
    for k in both:
        m[la.index(a[k]), lb.index(b[k])] += 1
    rows, cols = linear_sum_assignment(-m)
    corr = {la[r]: lb[c] for r, c in zip(rows, cols, strict=True) if m[r, c] > 0}
    one_only = sum((a.get(k) is None) != (b.get(k) is None) for k in keys)
    unmatched = sum(corr.get(a[k]) != b[k] for k in both)
    # the count does not depend on how ties are broken: both-held minus the best matching
    assert unmatched == len(both) - int(m[rows, cols].sum())
    return one_only + unmatched, corr, {k: (a.get(k), b.get(k)) for k in keys}
