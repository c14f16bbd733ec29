#!/usr/bin/env python
"""Identical-output check for restructurings: same inputs, same exports, metrics and run logs.

A restructuring must not change behaviour. This script runs a fixed list of jobs with the
installed command line into a folder, then compares two such folders value for value:

    .venv/bin/python scripts/check_identical.py run /tmp/rs/before       # on the base commit
    .venv/bin/python scripts/check_identical.py run /tmp/rs/after        # after the change
    .venv/bin/python scripts/check_identical.py compare /tmp/rs/before /tmp/rs/after

The jobs (``--victoria-park`` adds the real Victoria Park run, which takes minutes):

- ``bpda-slam run sim:office``, ``sim:clutter`` and ``sim:loop?frames=600``, each with
  ``--out`` (the export), ``--metrics-json`` and ``--log``;
- ``bpda-slam convert sim:office --format ros2 --out BAG`` and ``bpda-slam run BAG --ros2``
  with the same three outputs;
- ``bpda-slam convert sim:office --format scenario --out FILE`` and ``bpda-slam run FILE``
  with the same three outputs (the scenario writer and reader).

What counts as identical:

- exports and metrics JSON: every value equal (floats exactly, NaN equal to NaN) except the
  fields that measure time (:data:`TIMING_KEYS`, and any key ending in ``_ms``, ``_ms_p50``,
  ``_ms_p95`` or ``_ms_per_frame``);
- converted files (the ROS 2 bag, the scenario file): byte for byte;
- run logs: equal through the reader ``bpda_slam.datasets.runlog``: metadata (timing fields
  aside), the file status (its byte counts aside: they include the compressed timings),
  counts, topics and message counts, stamps, online and converged trajectories,
  snapshots, ground truth, and frame by frame :meth:`RunLog.state_at` (trajectory, landmarks,
  detections, association records) apart from the frame's measured front-end and back-end
  times. The raw bytes of every message except ``/bpda/timings`` are compared as well and
  reported separately, so a change that only re-encodes equal values is visible.

The exit status is 0 when nothing differs, 1 otherwise; every difference is printed with the
job, the file and the path to the value.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import enum
import hashlib
import json
import math
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLI = str(Path(sys.executable).with_name("bpda-slam"))

# Fields whose values are measured durations or wall-clock times: never compared.
TIMING_KEYS = frozenset(
    {
        "runtime_s",
        "frames_per_s",
        "created",
        "finished",
        "frontend_ms",
        "backend_ms",
        "writer_ms_per_frame",
        "caller_ms_per_frame",
    }
)
_TIMING_SUFFIX = re.compile(r"_ms(_p\d+|_per_frame)?$")
# Topics whose message bytes carry measured times: left out of the raw byte comparison.
TIMING_TOPICS = frozenset({"/bpda/timings"})
# Differences printed per file before the rest are only counted.
MAX_SHOWN = 20


def is_timing_key(key: str) -> bool:
    """Whether a JSON or metadata field measures time (and so differs from run to run)."""
    return key in TIMING_KEYS or bool(_TIMING_SUFFIX.search(key))


@dataclass(frozen=True)
class Job:
    """One run of the command line: an optional conversion to a file, then ``bpda-slam run``.

    ``source`` is a data set name; with ``convert_format`` the source is first written with
    ``bpda-slam convert`` to ``<name>.<suffix>`` and that file is run (``run_args`` say how to
    read it)."""

    name: str
    source: str
    convert_format: str | None = None
    run_args: tuple[str, ...] = ()
    slow: bool = False

    @property
    def converted(self) -> str | None:
        """File name of the converted input, or ``None`` when the source is run directly."""
        return None if self.convert_format is None else f"{self.name}.{self.convert_format}.mcap"

    def outputs(self) -> dict[str, str]:
        """Kind -> file name of the job's outputs inside the output folder."""
        out = {
            "export": f"{self.name}.export.json",
            "metrics": f"{self.name}.metrics.json",
            "log": f"{self.name}.log.mcap",
        }
        if self.converted is not None:
            out["converted"] = self.converted
        return out


JOBS: tuple[Job, ...] = (
    Job("office", "sim:office"),
    Job("clutter", "sim:clutter"),
    Job("loop600", "sim:loop?frames=600"),
    Job("ros2-office", "sim:office", convert_format="ros2", run_args=("--ros2",)),
    Job("scenario-office", "sim:office", convert_format="scenario"),
    Job("victoria-park", "victoria-park", slow=True),
)


def _commands(job: Job, cli: str) -> list[list[str]]:
    """The job's command lines. File names are relative: the commands run inside the output
    folder, so a path recorded in an output (the converted bag's name) is the same in both
    folders."""
    files = job.outputs()
    cmds = []
    source = job.source
    if job.convert_format is not None:
        cmds.append(
            [
                cli,
                "convert",
                job.source,
                "--format",
                job.convert_format,
                "--out",
                files["converted"],
            ]
        )
        source = files["converted"]
    cmds.append(
        [
            cli,
            "run",
            source,
            *job.run_args,
            "--out",
            files["export"],
            "--metrics-json",
            files["metrics"],
            "--log",
            files["log"],
            "--quiet",
        ]
    )
    return cmds


def _git_commit() -> str:
    proc = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=False
    )
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    return proc.stdout.strip() + (" (uncommitted changes)" if dirty else "")


def run_jobs(out: Path, *, cli: str, victoria_park: bool) -> int:
    """Run every job into ``out`` (created; it must not hold an earlier run), one after
    another, and write ``manifest.json``.

    Returns the number of failed commands; a failed job is marked ``ok: false`` in the
    manifest and its missing outputs are reported by :func:`compare_folders`."""
    if (out / "manifest.json").exists():
        raise SystemExit(f"{out}: holds an earlier run (manifest.json); use a new folder")
    out.mkdir(parents=True, exist_ok=True)
    cli = str(Path(cli).resolve()) if Path(cli).exists() else cli
    jobs = [j for j in JOBS if victoria_park or not j.slow]
    manifest: dict[str, Any] = {
        "commit": _git_commit(),
        "cli": cli,
        "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "jobs": {},
    }
    failures = 0
    for job in jobs:
        entry: dict[str, Any] = {"outputs": job.outputs(), "commands": [], "ok": True}
        t0 = time.perf_counter()
        with (out / f"{job.name}.stderr.txt").open("w", encoding="utf-8") as stderr:
            for cmd in _commands(job, cli):
                print(f"$ (cd {out} && {shlex.join(cmd)})", flush=True)
                proc = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=out)
                entry["commands"].append(shlex.join(cmd))
                stderr.write(proc.stderr)
                if proc.returncode != 0:
                    tail = proc.stderr.strip()[-2000:]
                    print(f"  failed ({proc.returncode}): {tail}", flush=True)
                    entry["ok"] = False
                    failures += 1
                    break
        entry["seconds"] = round(time.perf_counter() - t0, 1)
        manifest["jobs"][job.name] = entry
    manifest["finished"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return failures


# ------------------------------------------------------------------------------ comparison


@dataclass
class Diff:
    """The differences found in one file of one job."""

    where: str
    items: list[str] = field(default_factory=list)
    compared: int = 0

    def add(self, path: str, message: str) -> None:
        self.items.append(f"{path}: {message}")


def _normal(value: Any) -> Any:
    """A comparable form of what the reader returns: dataclasses and mappings become dicts,
    enums their values, tuples lists; numpy arrays stay arrays."""
    if isinstance(value, np.ndarray | np.generic):
        return np.asarray(value)
    if isinstance(value, enum.Enum):
        return value.value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _normal(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if type(value).__name__ == "LandmarkSet":
        # a Mapping whose data are arrays: compare the arrays, not states built from them
        return {k: _normal(v) for k, v in vars(value).items() if not k.startswith("_")}
    if isinstance(value, Mapping):
        return {_key(k): _normal(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_normal(v) for v in value]
    return value


def _key(k: Any) -> str:
    return k if isinstance(k, str) else repr(k)


def compare_values(a: Any, b: Any, diff: Diff, path: str = "") -> None:
    """Record in ``diff`` every place where ``a`` and ``b`` differ (timing keys skipped)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a_arr, b_arr = np.asarray(a), np.asarray(b)
        diff.compared += int(a_arr.size)
        if a_arr.shape != b_arr.shape:
            diff.add(path, f"shape {a_arr.shape} != {b_arr.shape}")
        elif a_arr.dtype.kind in "fc" or b_arr.dtype.kind in "fc":
            if not np.array_equal(a_arr, b_arr, equal_nan=True):
                bad = ~((a_arr == b_arr) | (np.isnan(a_arr) & np.isnan(b_arr)))
                where = np.argwhere(bad)
                worst = float(np.nanmax(np.abs(a_arr - b_arr)))
                diff.add(
                    path,
                    f"{int(bad.sum())} of {a_arr.size} values differ (first at "
                    f"{tuple(int(i) for i in where[0])}, largest difference {worst:.3g})",
                )
        elif not np.array_equal(a_arr, b_arr):
            diff.add(path, f"arrays differ ({int((a_arr != b_arr).sum())} of {a_arr.size})")
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if is_timing_key(str(k)):
                continue
            sub = f"{path}/{k}"
            if k not in a:
                diff.add(sub, "only in the second")
            elif k not in b:
                diff.add(sub, "only in the first")
            else:
                compare_values(a[k], b[k], diff, sub)
        return
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diff.add(path, f"length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            compare_values(x, y, diff, f"{path}[{i}]")
        return
    diff.compared += 1
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    if type(a) is not type(b) or a != b:
        diff.add(path, f"{a!r} != {b!r}")


def _metadata_values(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, Any]:
    """Metadata records with their JSON values decoded, so timing fields nested in them (the
    summary's metrics) are skipped like top-level ones."""
    out: dict[str, Any] = {}
    for name, record in metadata.items():
        fields: dict[str, Any] = {}
        for k, v in record.items():
            try:
                fields[k] = json.loads(v)
            except ValueError:
                fields[k] = v
        out[name] = fields
    return out


def _status_values(status: Any) -> dict[str, Any]:
    """A run log's file status without its byte counts: the file's size (and a cut's offset)
    include the compressed ``/bpda/timings`` messages, whose measured times differ from run to
    run."""
    values = _normal(status)
    return {k: v for k, v in values.items() if k not in ("size", "offset")}


def compare_json(a: Path, b: Path, diff: Diff) -> None:
    """Value-for-value comparison of two JSON files."""
    compare_values(
        json.loads(a.read_text(encoding="utf-8")), json.loads(b.read_text(encoding="utf-8")), diff
    )


def compare_bytes(a: Path, b: Path, diff: Diff) -> None:
    """Byte-for-byte comparison of two files (by SHA-256)."""
    ha, hb = (hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b))
    diff.compared += 1
    if ha != hb:
        diff.add(
            "",
            f"bytes differ (sha256 {ha[:12]} != {hb[:12]}; sizes {a.stat().st_size}, "
            f"{b.stat().st_size})",
        )


def compare_logs(a: Path, b: Path, diff: Diff) -> None:
    """Two run logs, equal through the reader ``bpda_slam.datasets.runlog`` (see module doc)."""
    from bpda_slam.datasets.runlog import open_log

    with open_log(a) as la, open_log(b) as lb:
        whole = {
            "metadata": (_metadata_values(la.metadata), _metadata_values(lb.metadata)),
            "status": (_status_values(la.status), _status_values(lb.status)),
            "truncated": (la.truncated, lb.truncated),
            "class_names": (list(la.class_names), list(lb.class_names)),
            "counts": (la.counts, lb.counts),
            "topic_messages": (la.topic_messages, lb.topic_messages),
            "stamps": (la.stamps, lb.stamps),
            "ambiguous_frames": (list(la.ambiguous_frames), list(lb.ambiguous_frames)),
            "tempered_frames": (list(la.tempered_frames), list(lb.tempered_frames)),
            "online_trajectory": (la.online_trajectory, lb.online_trajectory),
            "converged": (la.converged, lb.converged),
            "ground_truth_landmarks": (la.ground_truth_landmarks, lb.ground_truth_landmarks),
            "snapshot_frames": (la.snapshot_frames, lb.snapshot_frames),
        }
        for name, (x, y) in whole.items():
            compare_values(_normal(x), _normal(y), diff, name)
        for t in sorted(set(la.snapshot_frames) & set(lb.snapshot_frames)):
            compare_values(la.snapshot(t), lb.snapshot(t), diff, f"snapshot({t})")
        n = min(la.num_frames, lb.num_frames)
        if la.num_frames != lb.num_frames:
            diff.add("num_frames", f"{la.num_frames} != {lb.num_frames}")
        for t in range(n):
            compare_values(_normal(la.state_at(t)), _normal(lb.state_at(t)), diff, f"state_at({t})")


def _topic_digests(path: Path) -> dict[str, tuple[int, str]]:
    """Topic -> (message count, SHA-256 of its messages' data and log times in file order)."""
    from mcap.reader import make_reader

    digests: dict[str, Any] = {}
    counts: dict[str, int] = {}
    with path.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.topic in TIMING_TOPICS:
                continue
            h = digests.setdefault(channel.topic, hashlib.sha256())
            h.update(message.log_time.to_bytes(8, "little"))
            h.update(len(message.data).to_bytes(8, "little"))
            h.update(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return {t: (counts[t], h.hexdigest()) for t, h in digests.items()}


def compare_log_bytes(a: Path, b: Path, diff: Diff) -> None:
    """The raw data of every message but the timing topics, topic by topic."""
    da, db = _topic_digests(a), _topic_digests(b)
    for topic in sorted(set(da) | set(db)):
        diff.compared += 1
        if da.get(topic) != db.get(topic):
            diff.add(topic, f"message bytes differ ({da.get(topic)} vs {db.get(topic)})")


def _jobs_in(folder: Path) -> dict[str, dict[str, Any]]:
    manifest = folder / "manifest.json"
    if not manifest.exists():
        raise SystemExit(f"{folder}: no manifest.json (write the folder with `run` first)")
    return json.loads(manifest.read_text(encoding="utf-8"))["jobs"]


def compare_folders(a: Path, b: Path) -> list[Diff]:
    """Every job in both folders, file by file; also reports jobs present in only one."""
    ja, jb = _jobs_in(a), _jobs_in(b)
    diffs: list[Diff] = []
    for name in sorted(set(ja) | set(jb)):
        if name not in ja or name not in jb:
            d = Diff(name)
            d.add("", f"job only in {'the second' if name not in ja else 'the first'} folder")
            diffs.append(d)
            continue
        outputs: dict[str, str] = ja[name]["outputs"]
        checks = {
            "export": compare_json,
            "metrics": compare_json,
            "converted": compare_bytes,
            "log": compare_logs,
        }
        for kind, fname in outputs.items():
            fa, fb = a / fname, b / fname
            d = Diff(f"{name} {kind} ({fname})")
            if not fa.exists() or not fb.exists():
                missing = [str(p) for p in (fa, fb) if not p.exists()]
                d.add("", f"missing: {', '.join(missing)}")
            else:
                checks[kind](fa, fb, d)
            diffs.append(d)
            if kind == "log" and fa.exists() and fb.exists():
                raw = Diff(f"{name} log message bytes ({fname})")
                compare_log_bytes(fa, fb, raw)
                diffs.append(raw)
    return diffs


def _report(diffs: list[Diff]) -> Iterator[str]:
    for d in diffs:
        if not d.items:
            yield f"identical  {d.where}: {d.compared} values"
            continue
        yield f"DIFFERENT  {d.where}: {len(d.items)} differences in {d.compared} values"
        for item in d.items[:MAX_SHOWN]:
            yield f"    {item}"
        if len(d.items) > MAX_SHOWN:
            yield f"    ... and {len(d.items) - MAX_SHOWN} more"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the jobs into a folder")
    run.add_argument("out", type=Path)
    run.add_argument("--cli", default=CLI, help=f"the bpda-slam executable (default {CLI})")
    run.add_argument(
        "--victoria-park", action="store_true", help="add the Victoria Park job (minutes)"
    )
    cmp = sub.add_parser("compare", help="compare two folders written by `run`")
    cmp.add_argument("first", type=Path)
    cmp.add_argument("second", type=Path)
    args = parser.parse_args(argv)
    if args.command == "run":
        failures = run_jobs(args.out, cli=args.cli, victoria_park=args.victoria_park)
        print(f"wrote {args.out} ({failures} failed commands)")
        return 1 if failures else 0
    diffs = compare_folders(args.first, args.second)
    for line in _report(diffs):
        print(line)
    different = [d for d in diffs if d.items]
    print(
        f"{len(diffs) - len(different)} of {len(diffs)} files identical"
        + (f"; {len(different)} differ" if different else "")
    )
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
