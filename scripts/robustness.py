#!/usr/bin/env python
"""Robustness harness: the estimator's defaults on files whose covariances are wrong on purpose.

For every source and every pair of covariance factors ``(A, B)`` (DESIGN.md §1: ``A`` on every
odometry covariance, ``B`` on every detection covariance) it

1. converts the source to a scenario file with ``bpda-slam convert SOURCE --out F.mcap
   --odometry-scale A --detection-scale B`` (datasets/convert.py; ground truth kept, no data
   set settings: a scenario file cannot carry them, so every run sees the default configuration);
2. runs ``bpda-slam run F.mcap --metrics-json M.json --quiet`` (the default strategy) and, when
   the file's detections carry ground-truth ids, ``--strategy oracle`` as well;
3. prints one markdown row per run with the DESIGN.md §5 metrics: landmark F1, ARI, ATE
   (unaligned and SE(3)-aligned, m), the dead-reckoning ATE (the odometry chain alone against
   the same ground truth, unaligned as the run's ATE), the confirmed landmarks and frames/s.

Victoria Park has no ground-truth poses: its built-in loader carries the batch reference
solution as the frames' ground-truth poses and the reference trees as ground-truth landmarks
(datasets/victoria_park/), and the metrics compare against those. The conversion writes them
as the file's ``/ground_truth/poses`` and ``/ground_truth/landmarks``, so the converted file is
scored against the same reference. Its source is ``victoria-park?odometry=file``: the
recording's own odometry and detection covariances, no calibration, no settings.

The runs are the real command line in subprocesses, at most ``--jobs`` (2) at a time; timings
are comparable only within one invocation (NOTES.md, "Machine speed").

    .venv/bin/python scripts/robustness.py --output docs/robustness-baseline.md \
        --json docs/robustness-baseline.json
    .venv/bin/python scripts/robustness.py --render docs/robustness-baseline.json  # re-print

The JSON report holds every run's full metrics, so a later estimator can be compared with this
one key by key.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLI = str(Path(sys.executable).with_name("bpda-slam"))

DEFAULT_SOURCES = (
    "sim:office",
    "sim:aliased",
    "sim:clutter",
    "sim:noisy-classifier",
    "sim:loop",
    "rgbd:office",
    "victoria-park?odometry=file",
)
DEFAULT_SCALES = ((1.0, 1.0), (0.01, 0.25), (25.0, 4.0))
REFERENCE_SOURCES = ("victoria-park", "victoria-park?odometry=file")
"""Run by name, not converted: the built-in loader with its calibration and settings (what
the converted file lacks), and with the file's odometry (which the converted file must match)."""


@dataclass
class Job:
    """One run: a file (or a data set name), a strategy, and where its metrics go."""

    source: str
    scales: tuple[float, float] | None  # None: the source itself by name (a reference row)
    strategy: str | None
    target: str
    metrics: Path
    result: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    wall_s: float = 0.0


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")


def _run(cmd: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1][:200] if lines else "(no output)"


def convert_source(source: str, scales: tuple[float, float], work: Path, timeout: float) -> Path:
    """``bpda-slam convert`` of ``source`` with ``scales``; the file written."""
    out = work / f"{_slug(source)}__A{scales[0]:g}_B{scales[1]:g}.mcap"
    cmd = [CLI, "convert", source, "--out", str(out)]
    cmd += ["--odometry-scale", f"{scales[0]:g}", "--detection-scale", f"{scales[1]:g}"]
    proc = _run(cmd, timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"convert {source} {scales}: {_last_line(proc.stderr)}")
    return out


def run_job(job: Job, timeout: float) -> Job:
    cmd = [CLI, "run", job.target, "--metrics-json", str(job.metrics), "--quiet"]
    if job.strategy is not None:
        cmd += ["--strategy", job.strategy]
    t0 = time.perf_counter()
    try:
        proc = _run(cmd, timeout)
    except subprocess.TimeoutExpired:
        job.error = f"timed out after {timeout:g} s"
        return job
    job.wall_s = time.perf_counter() - t0
    if proc.returncode != 0:
        job.error = _last_line(proc.stderr)
        return job
    job.result = json.loads(job.metrics.read_text(encoding="utf-8"))
    return job


def source_facts(source: str | Path) -> dict[str, Any]:
    """Whether the data set's detections carry ground-truth ids, and the dead-reckoning ATE:
    the odometry deltas composed from frame 0's (the initial pose) against the ground-truth
    poses, unaligned and SE(3)-aligned (core.metrics.ate_rmse), or ``None`` without them."""
    from bpda_slam.core.metrics import ate_rmse
    from bpda_slam.datasets.registry import open_dataset

    ds = open_dataset(str(source))
    has_ids = any(d.has_gt for f in ds for d in f.detections)
    T = np.eye(4)
    chain = []
    for f in ds:
        T = T @ f.odometry.T_prev_curr
        chain.append(T.copy())
    gt = [f.T_world_body_gt for f in ds]
    out: dict[str, Any] = {"has_ids": has_ids, "dr_ate": None, "dr_ate_aligned": None}
    if all(g is not None for g in gt):
        est, ref = np.stack(chain), np.stack(gt)
        out["dr_ate"] = ate_rmse(est, ref, align=False)
        out["dr_ate_aligned"] = ate_rmse(est, ref, align=True)
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if abs(v) >= 100:
            return f"{v:.0f}"
        return f"{v:.{digits}g}" if abs(v) < 1 else f"{v:.{digits + 1}g}"
    return str(v)


LEGEND = """\
Each source is converted with `bpda-slam convert SOURCE --out F.mcap --odometry-scale A \
--detection-scale B` (every odometry covariance times A, every detection covariance times B;
ground truth kept; no data set settings, which a scenario file cannot carry) and run with
`bpda-slam run F.mcap --metrics-json M.json --quiet`: the default configuration, plus
`--strategy oracle` where the detections carry ground-truth ids. Columns (docs/metrics.md):
landmark F1 (unaligned, 1 m matching), ARI of the detections' clustering, ATE RMSE of the
converged trajectory unaligned and SE(3)-aligned, the dead-reckoning ATE (the odometry chain
alone, unaligned, against the same ground truth), confirmed landmarks (ground-truth
landmarks), the run's frames/s and the command's wall time (process start included).
`victoria-park?odometry=file` has no ground truth: its "ground truth" poses and landmarks are
the built-in loader's batch reference solution, which the conversion stores as the file's
`/ground_truth/poses` and `/ground_truth/landmarks`, and its ids are the file's reference
association. The rows "built-in, by name" run the loader directly: `victoria-park` with its
self-calibrated odometry and the settings it states, and `victoria-park?odometry=file`, which
the converted file at A = B = 1 must reproduce."""

HEADER = (
    "| source | A (odom) | B (det) | strategy | F1 | ARI | ATE (m) | aligned ATE (m) "
    "| dead reckoning ATE (m) | landmarks (gt) | frames/s | run (s) |"
)
RULE = "|" + "---|" * 12


def table_row(row: dict[str, Any]) -> str:
    """One markdown row of a run record (:func:`run_record`)."""
    m = row["metrics"] or {}
    scales = row["scales"]
    a, b = ("own", "own") if scales is None else (f"{scales[0]:g}", f"{scales[1]:g}")
    name = row["source"] if scales is not None else f"{row['source']} (built-in, by name)"
    strategy = row["strategy"] or "bpda-gmm (default)"
    if row["error"] is not None:
        return f"| {name} | {a} | {b} | {strategy} | failed: {row['error']} |" + " |" * 7
    dr = row["dead_reckoning"] or {}
    gt = m.get("num_gt_landmarks")
    landmarks = f"{m.get('num_landmarks')} ({gt if gt is not None else 'n/a'})"
    cells = [
        name,
        a,
        b,
        strategy,
        _fmt(m.get("landmark_f1")),
        _fmt(m.get("ari")),
        _fmt(m.get("ate_rmse")),
        _fmt(m.get("ate_rmse_aligned")),
        _fmt(dr.get("dr_ate")),
        landmarks,
        _fmt(m.get("frames_per_s"), 2),
        f"{row['wall_s']:.0f}",
    ]
    return "| " + " | ".join(cells) + " |"


def run_record(job: Job, facts: dict[str, Any] | None) -> dict[str, Any]:
    """What the JSON report keeps of one run."""
    return {
        "source": job.source,
        "scales": None if job.scales is None else list(job.scales),
        "strategy": job.strategy,
        "error": job.error,
        "wall_s": job.wall_s,
        "dead_reckoning": facts,
        "metrics": job.result,
    }


def render(doc: dict[str, Any]) -> str:
    """The markdown report of a JSON report (what ``--json`` writes)."""
    lines = [
        "# Robustness to wrong covariances: measurements",
        "",
        f"`{doc['command']}`",
        "",
        LEGEND,
        "",
        "| | |",
        "|---|---|",
        f"| command | `{doc['command']}` |",
        f"| commit | `{doc['commit']}` (estimator: core/ as of `{doc['core_commit']}`) |",
        f"| machine | {doc['machine']}; {doc['jobs']} run(s) at a time |",
        f"| date | {doc['date']} |",
        f"| harness time | {doc['harness_s']:.0f} s |",
        "",
        HEADER,
        RULE,
    ]
    lines += [table_row(row) for row in doc["rows"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sources", nargs="+", default=list(DEFAULT_SOURCES))
    ap.add_argument(
        "--scales",
        nargs="+",
        default=[f"{a:g},{b:g}" for a, b in DEFAULT_SCALES],
        help="odometry,detection factor pairs, e.g. 1,1 0.01,0.25 25,4",
    )
    ap.add_argument("--no-reference", action="store_true", help="skip the built-in reference rows")
    ap.add_argument("--no-oracle", action="store_true", help="skip the oracle runs")
    ap.add_argument("--jobs", type=int, default=2, choices=(1, 2))
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "robustness")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per command")
    ap.add_argument("--output", type=Path, help="also write the markdown report here")
    ap.add_argument("--json", type=Path, help="write the JSON report (every run's metrics) here")
    ap.add_argument(
        "--render", type=Path, help="only render the markdown of a JSON report written before"
    )
    args = ap.parse_args(argv)
    if args.render is not None:
        report = render(json.loads(args.render.read_text(encoding="utf-8")))
        sys.stdout.write(report)
        if args.output:
            args.output.write_text(report, encoding="utf-8")
        return 0
    try:
        scales = [tuple(float(x) for x in s.split(",")) for s in args.scales]
    except ValueError:
        ap.error(f"--scales: expected pairs like 0.01,0.25, got {args.scales}")
    if any(len(s) != 2 for s in scales):
        ap.error(f"--scales: expected pairs like 0.01,0.25, got {args.scales}")
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    pairs = [(src, s) for src in args.sources for s in scales]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        converted = dict(
            zip(
                pairs,
                pool.map(lambda p: _try_convert(p[0], p[1], args.work, args.timeout), pairs),
                strict=True,
            )
        )
    facts: dict[tuple[str, tuple[float, float] | None], dict[str, Any]] = {}
    jobs: list[Job] = []
    for (src, s), path in converted.items():
        if isinstance(path, str):  # the conversion failed
            jobs.append(Job(src, s, None, "", Path(), error=path))
            continue
        facts[(src, s)] = source_facts(path)
        strategies: list[str | None] = [None]
        if facts[(src, s)]["has_ids"] and not args.no_oracle:
            strategies.append("oracle")
        for strategy in strategies:
            metrics = args.work / f"{path.stem}__{strategy or 'default'}.json"
            jobs.append(Job(src, s, strategy, str(path), metrics))
    if not args.no_reference:
        for src in REFERENCE_SOURCES:
            metrics = args.work / f"{_slug(src)}__builtin.json"
            jobs.append(Job(src, None, None, src, metrics))
            facts[(src, None)] = source_facts(src)
    todo = [j for j in jobs if j.error is None]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(lambda j: run_job(j, args.timeout), todo))

    exe = Path(sys.executable)
    python = str(exe.relative_to(ROOT)) if exe.is_relative_to(ROOT) else "python"
    command = f"{python} scripts/robustness.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    doc = {
        "command": command.strip(),
        "commit": _git_head(),
        "core_commit": _git_head("core"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "jobs": args.jobs,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "harness_s": time.perf_counter() - started,
        "rows": [run_record(j, facts.get((j.source, j.scales))) for j in jobs],
    }
    report = render(doc)
    sys.stdout.write(report)
    if args.output:
        args.output.write_text(report, encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0 if all(j.error is None for j in jobs) else 1


def _try_convert(src: str, s: tuple[float, float], work: Path, timeout: float) -> Path | str:
    try:
        return convert_source(src, s, work, timeout)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        return str(exc)


def _git_head(path: str | None = None) -> str:
    """The short commit of HEAD, or of the last commit that changed ``path``."""
    what = ["log", "-1", "--format=%h", "--", path] if path else ["rev-parse", "--short", "HEAD"]
    proc = subprocess.run(
        ["git", "-C", str(ROOT), *what],
        capture_output=True,
        text=True,
        check=False,
    )
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    if path:
        return proc.stdout.strip()
    return proc.stdout.strip() + (" (with uncommitted changes)" if dirty else "")


if __name__ == "__main__":
    sys.exit(main())
