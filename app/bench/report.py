"""The benchmark report: ``report.md``, ``results.json`` and PNG plots (docs/benchmarks.md).

Everything here is computed from the results of a suite; no number is written by hand. Each
table carries a caption with the command, the seeds, the machine and the date. Conclusions are
generated from the same aggregates (:mod:`bpda_slam.app.bench.analysis`).

:func:`run_suite` is the entry point: it executes a suite's runs
(:mod:`bpda_slam.app.bench.runner`) and writes its report.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .analysis import (
    ATE_TIE,
    ATE_TIE_ABS,
    F1_BAND,
    F1_TIE,
    ablation,
    ablation_deltas,
    alpha_ranges,
    backend_profiles,
    comparison,
    comparison_findings,
    mean_over_datasets,
    recommended_defaults,
    sensitivity,
    time_ratios,
)
from .plots import plot_association_scaling, plot_backend, plot_sensitivity
from .provenance import command_line, git_revision, load_average, machine_line, now_utc
from .runner import (
    BenchError,
    RichProgress,
    RunResult,
    RunSpec,
    json_default,
    read_journal,
    result_json,
    run_all,
)
from .suites import Suite, custom_suite, default_value
from .tables import render_table


@dataclass(frozen=True)
class Context:
    """What every table's caption states."""

    command: str
    machine: str
    date: str
    revision: str
    executor: str

    def caption(self, seeds: Sequence[int]) -> str:
        return (
            f"_command: `{self.command}` · seeds: {', '.join(map(str, seeds))} · "
            f"machine: {self.machine} · date: {self.date} · revision: {self.revision}_"
        )


def make_context(
    command: str,
    executor: str,
    load: str | None = None,
    revision: str | None = None,
    date: str | None = None,
) -> Context:
    """The caption of every table; ``load``, ``revision`` and ``date`` as taken when the suite
    started (now when not given)."""
    return Context(
        command, machine_line(load), date or now_utc(), revision or git_revision(), executor
    )


def _by_spec(results: Sequence[RunResult]) -> dict[RunSpec, RunResult]:
    return {r.spec: r for r in results}


def _seeds(cells: Sequence[tuple[Any, ...]]) -> list[int]:
    return sorted({c[-1].seed for c in cells})


# ---------------------------------------------------------------------------------- report
def _num(v: Any, fmt: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{fmt}}"


def _jsonable(agg: dict[tuple[str, str], dict]) -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}
    for (g, label), row in agg.items():
        out.setdefault(g, {})[label] = row
    return out


def write_report(
    out_dir: Path,
    suite: Suite,
    results: Sequence[RunResult],
    ctx: Context,
    wall_s: float | None = None,
) -> Path:
    """Write ``report.md``, ``results.json`` and the plots of ``suite`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    res = _by_spec(results)
    md: list[str] = [f"# Benchmark report: suite `{suite.name}`", ""]
    md += [
        f"- command: `{ctx.command}`",
        f"- seeds: {', '.join(map(str, suite.seeds))} (comparison)"
        + (f"; ablation {', '.join(map(str, suite.ablation_seeds))}" if suite.ablation else "")
        + (
            f"; sensitivity {', '.join(map(str, suite.sensitivity_seeds))}"
            if suite.sensitivity
            else ""
        ),
        f"- machine: {ctx.machine}",
        f"- date: {ctx.date}; revision {ctx.revision}",
        f"- executor: {ctx.executor}"
        + (f"; wall time {wall_s:.0f} s" if wall_s is not None else "")
        + f"; sum of the runs' own wall times {sum(r.wall_s for r in results):.0f} s",
        f"- runs: {len(results)} ({sum(r.ok for r in results)} ok, "
        f"{sum(bool(r.error) and not r.timed_out for r in results)} failed, "
        f"{sum(r.timed_out for r in results)} timed out)",
        "- values: mean ± sample standard deviation over seeds; **bold**: the best value per "
        "column, the oracle excluded (every row that shares it).",
        "- ATE is of the converged trajectory (Gauss-Newton iterated after the last frame), "
        "unaligned and SE(3)-aligned ('ATE al.'). Landmark metrics (F1, duplicates) count the "
        "ground-truth landmarks with at least `landmarks.min_observations` true detections in "
        "the sequence (those any strategy can confirm); `results.json` keeps the total as "
        "`gt_landmarks_total`.",
        "- frames/s and every timing are wall-clock on a machine shared with other work; "
        "runs of a suite with `--jobs N` run concurrently.",
    ]
    for note in suite.notes:
        md.append(f"- {note}")
    md.append("")
    data: dict[str, Any] = {
        "suite": suite.name,
        "command": ctx.command,
        "machine": ctx.machine,
        "date": ctx.date,
        "revision": ctx.revision,
        "executor": ctx.executor,
        "wall_s": wall_s,
        "notes": list(suite.notes),
        "seeds": {
            "comparison": list(suite.seeds),
            "ablation": list(suite.ablation_seeds),
            "sensitivity": list(suite.sensitivity_seeds),
        },
    }

    # 1. comparison
    comp = comparison(suite, res)
    if comp:
        md += ["## 1. Comparison of association strategies", ""]
        md += [
            "Every strategy of DESIGN.md §4 on every data set with ground truth "
            f"({len(suite.comparison)} data sets).",
            "",
        ]
        md.append(render_table(comp, caption=ctx.caption(suite.seeds)))
        md += ["**What the numbers say**", ""]
        md += comparison_findings(comp)
        md.append("")
        data["comparison"] = _jsonable(comp)

    # 2. ablation
    abl = ablation(suite, res)
    if abl:
        md += ["## 2. Ablation of bpda-gmm", ""]
        md += [
            "The full method against itself without tempering (`tempering.enabled=false`), "
            "without the CRP prior (`frontend.use_crp=false`: a fixed null weight "
            f"`frontend.fixed_null_weight` = {default_value('frontend.fixed_null_weight'):g} and a "
            "uniform prior over candidates) and with each `backend.mode`. Bold: the best "
            "variant per column.",
            "",
        ]
        md.append(
            render_table(
                abl,
                exclude_from_best=(),
                caption=ctx.caption(suite.ablation_seeds),
                row_header="variant",
            )
        )
        deltas = ablation_deltas(abl)
        if deltas:
            md += [
                "**Change against the full method** (variant minus full, mean over data sets; "
                "positive F1 / accuracy and negative duplicates / ATE are improvements)",
                "",
                "| variant | ΔF1 | Δdupl. | ΔATE (m) | Δassoc. acc. | data sets |",
                "|---|---|---|---|---|---|",
            ]
            for r in deltas:
                md.append(
                    f"| {r['variant']} | {_num(r['landmark_f1'], '+.3f')} | "
                    f"{_num(r['duplicate_landmarks'], '+.2f')} | {_num(r['ate_rmse'], '+.3f')} | "
                    f"{_num(r['association_accuracy'], '+.3f')} | {r['landmark_f1_datasets']} |"
                )
            md += ["", ctx.caption(suite.ablation_seeds), ""]
        data["ablation"] = {"table": _jsonable(abl), "deltas": deltas}

    # 3. sensitivity
    sens = sensitivity(suite, res)
    if any(sens.values()):
        md += _sensitivity_md(suite, sens, out_dir, ctx)
        rec = recommended_defaults(sens, suite.grid)
        data["sensitivity"] = sens
        data["recommended_defaults"] = rec
        data["alpha_f1_band"] = alpha_ranges(sens)

    # 4. scaling
    md += _scaling_md(suite, res, out_dir, ctx, data)

    # the floor (the speed suite)
    speed = [res[s] for s in suite.speed_specs() if s in res]
    if speed:
        from .speed import speed_md

        rows = [r.metrics for r in speed if r.ok]
        failed = [f"{r.spec.describe()} failed: {r.error}" for r in speed if not r.ok]
        md += speed_md(rows, failed, out_dir, ctx.caption([suite.seeds[0]]))
        data["speed"] = rows

    md.append(
        "_results.json holds every run's metrics and the aggregates of every table; "
        "journal.jsonl the raw results in the order they finished._"
    )
    data["runs"] = [result_json(r) for r in results]
    (out_dir / "results.json").write_text(json.dumps(data, indent=1, default=json_default), "utf-8")
    path = out_dir / "report.md"
    path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return path


def _sensitivity_md(
    suite: Suite, sens: dict[str, dict[str, list[dict]]], out_dir: Path, ctx: Context
) -> list[str]:
    md = ["## 3. Sensitivity", ""]
    md += [
        "One parameter at a time, every other at its default, `bpda-gmm` on "
        f"{', '.join(suite.sensitivity)}. Plots: F1, duplicates and ATE against the parameter "
        "per data set (mean ± std over seeds; the dotted line is the current default).",
        "",
    ]
    for key, values in suite.grid:
        per = sens.get(key) or {}
        if not per:
            continue
        png = f"sensitivity_{key.replace('.', '_')}.png"
        plot_sensitivity(key, per, out_dir / png)
        md += [f"### `{key}`", "", f"![{key}]({png})", ""]
        md.append("| value | " + " | ".join(f"F1 {d}" for d in per) + " | mean F1 | mean ATE (m) |")
        md.append("|---|" + "---|" * (len(per) + 2))
        for v in values:
            cells = []
            for d in per:
                row = next((r for r in per[d] if r["value"] == v), None)
                cells.append(
                    "n/a"
                    if row is None or row.get("landmark_f1") is None
                    else f"{row['landmark_f1']:.3f} ± {row['landmark_f1_std']:.3f}"
                )
            mf1 = mean_over_datasets(per, v, "landmark_f1")
            mate = mean_over_datasets(per, v, "ate_rmse")
            mark = " (default)" if v == default_value(key) else ""
            md.append(f"| {v:g}{mark} | " + " | ".join(cells) + f" | {_num(mf1)} | {_num(mate)} |")
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    bands = alpha_ranges(sens)
    if bands:
        md += [f"**Range of `alpha` where F1 stays within {F1_BAND} of its best**", ""]
        md += ["| data set | best alpha | best F1 | range | note |", "|---|---|---|---|---|"]
        for d, b in bands.items():
            if b is None:
                continue
            notes = []
            if b["open_low"]:
                notes.append("reaches the lowest value tried")
            if b["open_high"]:
                notes.append("reaches the highest value tried")
            if not b["contiguous"]:
                notes.append("other values outside the range are within the band too")
            md.append(
                f"| {d} | {b['best_value']:g} | {b['best_f1']:.3f} | "
                f"{b['low']:g} – {b['high']:g} | {'; '.join(notes)} |"
            )
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    rec = recommended_defaults(sens, suite.grid)
    if rec:
        md += ["### Recommended defaults", ""]
        if len(suite.sensitivity_seeds) < 2:
            md += [
                "**Caution:** this suite runs one seed per value. F1 differences of a few "
                "thousandths are a single landmark here and smaller than the seed-to-seed "
                "spread of the comparison (its ± columns): take the defaults from a suite with "
                "several seeds per value (the full suite).",
                "",
            ]
        md += [
            "The defaults of the configuration (`core/config.py`) are chosen from this study: "
            "per parameter, the value with the highest F1 averaged over the data sets above, "
            f"values within {F1_TIE} of it counting as a tie broken by the lower mean ATE "
            f"(mean ATEs within {ATE_TIE:.0%} or {ATE_TIE_ABS * 1000:g} mm of the lowest tie "
            "again, and the value closest to the current default wins). "
            "Where the current default differs from the recommendation, the table says so.",
            "",
            "| parameter | current default | recommended | mean F1 (rec.) | mean F1 (default) "
            "| mean ATE (rec.) | mean ATE (default) | tied values |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rec:
            same = "" if r["recommended"] == r["current_default"] else " **(differs)**"
            md.append(
                f"| `{r['key']}` | {r['current_default']:g} | {r['recommended']:g}{same} | "
                f"{_num(r['mean_f1'])} | {_num(r['default_mean_f1'])} | {_num(r['mean_ate'])} | "
                f"{_num(r['default_mean_ate'])} | {', '.join(f'{v:g}' for v in r['tied_values'])} |"
            )
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    return md


def _scaling_md(
    suite: Suite,
    res: dict[RunSpec, RunResult],
    out_dir: Path,
    ctx: Context,
    data: dict[str, Any],
) -> list[str]:
    md: list[str] = []
    sc_spec, log_spec = suite.scaling_spec(), suite.log_spec()
    ratios = time_ratios(suite, res)
    profiles = backend_profiles(suite, res)
    if not (sc_spec or log_spec or ratios or profiles):
        return md
    md += ["## 4. How the cost grows", ""]
    sc = res.get(sc_spec) if sc_spec else None
    if sc is not None and sc.ok:
        m = sc.metrics
        plot_association_scaling(m, out_dir / "scaling_association.png")
        md += [
            "### Association time per detection against the size of the map",
            "",
            f"Synthetic maps at a constant density of {m['density_per_m2']} landmarks per m² "
            "(the world grows with the map, so a gate holds as many landmarks as in the "
            f"simulated worlds), {m['frames']} frames of detections at random poses per size, "
            f"associated by `{m['strategy']}` through the estimator's front-end "
            "(`app/bench/scaling.py` explains the set-up). Per-detection time = the frame's "
            "association time / its detections; p50 and p95 over frames (wall clock, and 'CPU': "
            "this process's CPU time, which leaves out time other processes hold the CPU). "
            "'steady': the spatial "
            "index just rebuilt; 'pending': the most moved landmarks it tolerates before a "
            "rebuild (searched by brute force).",
            "",
            "![association scaling](scaling_association.png)",
            "",
            "| landmarks | world (m) | detections/frame | gated candidates/detection | "
            "p50 (ms) | p95 (ms) | p95 CPU (ms) | pending | p50 pending (ms) | "
            "p95 pending (ms) | p95 pending CPU (ms) | build (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for k, n in enumerate(m["landmarks"]):
            md.append(
                f"| {n:,} | {m['world_side_m'][k]:.0f} | "
                f"{m['steady_detections_per_frame'][k]:.1f} | {m['steady_candidates'][k]:.2f} | "
                f"{m['steady_p50_ms'][k]:.3f} | {m['steady_p95_ms'][k]:.3f} | "
                f"{m['steady_p95_cpu_ms'][k]:.3f} | {m['pending'][k]:,} | "
                f"{m['pending_p50_ms'][k]:.3f} | {m['pending_p95_ms'][k]:.3f} | "
                f"{m['pending_p95_cpu_ms'][k]:.3f} | {m['build_s'][k]:.1f} |"
            )
        md += ["", ctx.caption([sc.spec.seed]), ""]
        g = m.get("growth_1k_100k")
        if g:
            hi = m["landmarks"].index(g["to"])
            md.append(
                f"Association cost against map size (from {g['from']:,} to {g['to']:,} "
                f"landmarks the p95 grows < 3x and stays < 1 ms at {g['to']:,}):"
            )
            md.append("")
            for state in ("steady", "pending"):
                for clock, name in (("", "wall clock"), ("_cpu", "CPU time")):
                    p95 = m[f"{state}_p95{clock}_ms"][hi]
                    ratio = g[f"{state}{clock}"]
                    md.append(
                        f"- index {state}, {name}: p95 grows {ratio:.2f}x "
                        f"({'meets' if ratio < 3.0 else 'misses'} < 3x) and is {p95:.3f} ms "
                        f"at {g['to']:,} ({'meets' if p95 < 1.0 else 'misses'} < 1 ms)."
                    )
            md.append("")
        data["scaling"] = m
    elif sc is not None:
        md += [f"- association scaling failed: {sc.error}", ""]
    if profiles:
        plot_backend(profiles, out_dir / "scaling_backend.png")
        md += [
            "### Back-end time per frame against trajectory length",
            "",
            f"From the comparison runs (seed {suite.seeds[0]}): mean back-end milliseconds of "
            "log-spaced bins of frames (solid: bpda-gmm, dotted: oracle).",
            "",
            "![back-end time](scaling_backend.png)",
            "",
            "| data set | strategy | frames | first 10% (ms/frame) | last 10% (ms/frame) | "
            "growth |",
            "|---|---|---|---|---|---|",
        ]
        for d, by in profiles.items():
            for s, p in by.items():
                first, last = _ends(p)
                growth = last / first if first and last else None
                md.append(
                    f"| {d} | {s} | {int(p['frame'][-1])} | {_num(first, '.2f')} | "
                    f"{_num(last, '.2f')} | {_num(growth, '.1f')}x |"
                )
        md += ["", ctx.caption(suite.seeds[:1]), ""]
        data["backend_profiles"] = profiles
    if ratios:
        md += [
            "### Total time of bpda-gmm relative to the oracle",
            "",
            "Run time of `bpda-gmm` over that of `oracle` on the same data and seed in this "
            "suite run (mean ± std over seeds).",
            "",
            "| data set | bpda-gmm (s) | oracle (s) | ratio |",
            "|---|---|---|---|",
        ]
        for d, r in ratios.items():
            md.append(
                f"| {d} | {r['bpda_gmm_s']:.1f} | {r['oracle_s']:.1f} | "
                f"{r['ratio']:.2f} ± {r['ratio_std']:.2f} |"
            )
        md += ["", ctx.caption(suite.seeds), ""]
        data["time_ratio_bpda_gmm_to_oracle"] = ratios
    lo = res.get(log_spec) if log_spec else None
    if lo is not None and lo.ok:
        m = lo.metrics
        md += [
            "### Logging overhead",
            "",
            f"`bpda-gmm` on {m['dataset']} ({m['frames']} frames) without and with a run log "
            f"(`run(..., log=...)`), alternated {m['repeats']} time(s); ratio of the medians.",
            "",
            "| without log (s) | with log (s) | ratio | log size (MB) | same association |",
            "|---|---|---|---|---|",
            f"| {statistics.median(m['without_log_s']):.2f} | "
            f"{statistics.median(m['with_log_s']):.2f} | {m['ratio']:.2f} | "
            f"{m['log_bytes'] / 1e6:.1f} | {'yes' if m['same_metrics'] else 'no'} |",
            "",
            ctx.caption([lo.spec.seed]),
            "",
        ]
        data["log_overhead"] = m
    elif lo is not None:
        md += [f"- logging overhead failed: {lo.error}", ""]
    return md


def _ends(p: dict[str, list[float]]) -> tuple[float | None, float | None]:
    """Mean back-end ms over the first and the last 10% of frames (from the bins)."""
    frames, ms = p.get("frame") or [], p.get("backend_ms") or []
    if not frames:
        return None, None
    n = frames[-1]
    starts = [0.0, *frames[:-1]]
    first = [(hi - lo, v) for lo, hi, v in zip(starts, frames, ms, strict=True) if hi <= 0.1 * n]
    last = [(hi - lo, v) for lo, hi, v in zip(starts, frames, ms, strict=True) if lo >= 0.9 * n]
    if not first:
        first = [(frames[0], ms[0])]
    if not last:
        last = [(frames[-1] - starts[-1], ms[-1])]

    def wmean(xs: list[tuple[float, float]]) -> float:
        return sum(w * v for w, v in xs) / sum(w for w, _ in xs)

    return wmean(first), wmean(last)


# ------------------------------------------------------------------------------ entry point
def run_suite(
    suite: Suite,
    out: Path,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    command: str | None = None,
) -> Path:
    """Execute every run of ``suite`` (a :class:`~bpda_slam.app.bench.suites.Suite`) and write
    ``out/report.md``, ``out/results.json`` and the plots; ``out/journal.jsonl`` makes an
    interrupted suite resume. ``out/invocations.json`` lists every invocation (date, revision,
    load, wall time, runs executed): the report states the date, revision and load of the one
    that started the suite and the wall time of all of them. Returns the report's path."""
    if jobs < 1:
        raise BenchError(f"--jobs must be at least 1, got {jobs}")
    out.mkdir(parents=True, exist_ok=True)
    specs = suite.specs()
    journal = out / "journal.jsonl"
    wanted = set(specs)
    resumed = (
        len({r.spec for r in read_journal(journal) if r.final and r.spec in wanted})
        if journal.exists()
        else 0
    )
    history_path = out / "invocations.json"
    history: list[dict[str, Any]] = []
    if journal.exists() and history_path.exists():
        try:
            history = list(json.loads(history_path.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, TypeError):
            history = []
    executor = (
        f"Dask distributed scheduler {scheduler}"
        if scheduler
        else f"{jobs} local worker process{'es' if jobs > 1 else ''}"
    )
    this = {
        "date": now_utc(),
        "revision": git_revision(),
        "load": load_average(),
        "command": command or command_line(),
        "executor": executor,
    }
    t0 = time.perf_counter()
    with RichProgress(f"bench {suite.name}", enabled=progress) as bar:
        results = run_all(specs, jobs, bar, journal=journal, scheduler=scheduler)
    this["wall_s"] = time.perf_counter() - t0
    this["executed"] = len(specs) - resumed
    history.append(this)
    history_path.write_text(json.dumps(history, indent=1), encoding="utf-8")
    first = history[0]  # the date, revision and load of the invocation that started the suite
    summary = executor
    if len(history) > 1:
        summary += (
            f"; {len(history)} invocations since {first['date']} executed "
            + " + ".join(str(h.get("executed", "?")) for h in history)
            + " runs"
        )
    wall = sum(float(h.get("wall_s", 0.0)) for h in history)
    ctx = make_context(first["command"], summary, first["load"], first["revision"], first["date"])
    return write_report(out, suite, results, ctx, wall)


def main_comparison(
    out: Path,
    datasets: Sequence[str],
    strategies: Sequence[str],
    seeds: Sequence[int],
    jobs: int,
    scheduler: str | None = None,
) -> Path:
    """The comparison table of DESIGN.md §4 strategies on the given data sets and seeds (the
    ``custom`` suite; also what docs/results.md is made from)."""
    return run_suite(custom_suite(datasets, strategies, seeds), out, jobs, scheduler)
