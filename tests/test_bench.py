"""Benchmark suites (app/bench/): tiny suites through the real code, the aggregation against
hand-computed values, resuming from the journal, Dask against local execution, and the scaling
measurement."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bpda_slam.app.bench import (
    BenchError,
    RunResult,
    RunSpec,
    Suite,
    TaskKind,
    aggregate_cells,
    analysis,
    binned_profile,
    execute,
    quick_suite,
    read_journal,
    render_table,
    run_all,
    run_suite,
)
from bpda_slam.app.bench.scaling import associate_frame, measure_association_scaling
from bpda_slam.app.bench.suites import ablation_variants, normalize_overrides
from bpda_slam.app.cli import app
from bpda_slam.core.config import Config
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.types import Decision
from bpda_slam.datasets.registry import list_datasets, open_dataset

TINY = "sim:aliased?frames=30"
ASSOCIATION = ("association_accuracy", "ari", "landmark_f1", "duplicate_landmarks")


def _result(dataset: str, strategy: str, seed: int, **metrics: float) -> RunResult:
    return RunResult(RunSpec(dataset, strategy, seed), dict(metrics))


# ------------------------------------------------------------------------------ aggregation
def test_aggregate_mean_and_sample_std_by_hand() -> None:
    cells = [
        ("d", "nn", _result("d", "nn", 1, landmark_f1=0.8, ate_rmse=0.2)),
        ("d", "nn", _result("d", "nn", 2, landmark_f1=0.9, ate_rmse=0.4)),
        ("d", "nn", _result("d", "nn", 3, landmark_f1=1.0, ate_rmse=0.3)),
    ]
    row = aggregate_cells(cells)[("d", "nn")]
    assert row["landmark_f1"] == pytest.approx(0.9)
    assert row["landmark_f1_std"] == pytest.approx(0.1)  # sqrt(((.1)^2 + 0 + (.1)^2) / 2)
    assert row["ate_rmse"] == pytest.approx(0.3)
    assert row["ate_rmse_std"] == pytest.approx(0.1)
    assert row["ari"] is None and row["runs"] == 3 and row["seeds"] == [1, 2, 3]


def test_aggregate_leaves_out_failed_timed_out_and_non_finite() -> None:
    ok = _result("d", "nn", 1, landmark_f1=0.5, ate_rmse=float("nan"))
    failed = RunResult(RunSpec("d", "nn", 2), {"landmark_f1": 0.0}, error="boom")
    late = RunResult(RunSpec("d", "nn", 3), {}, error="timed out", timed_out=True)
    row = aggregate_cells([("d", "nn", ok), ("d", "nn", failed), ("d", "nn", late)])[("d", "nn")]
    assert row["landmark_f1"] == 0.5 and row["landmark_f1_std"] == 0.0
    assert row["ate_rmse"] is None
    assert row["errors"] == ["boom"] and row["timed_out"] == 1 and row["ok"] == 1


def test_table_bolds_best_non_oracle_per_column() -> None:
    cells = []
    # oracle is better than everyone on F1 and must not be bold; nn and bpda tie on dupl.
    for strat, f1, dup, ate in (
        ("oracle", 1.0, 0.0, 0.01),
        ("bpda-gmm", 0.95, 1.0, 0.03),
        ("nn", 0.90, 1.0, 0.02),
    ):
        for seed in (1, 2):
            r = _result("d", strat, seed, landmark_f1=f1, duplicate_landmarks=dup, ate_rmse=ate)
            cells.append(("d", strat, r))
    text = render_table(aggregate_cells(cells), caption="CAPTION")
    lines = [x for x in text.splitlines() if x.startswith("| ") and "strategy" not in x]
    rows = {x.split("|")[1].strip(): x.split("|")[2:-1] for x in lines}
    assert list(rows) == ["oracle", "bpda-gmm", "nn"]
    f1_col, dup_col, ate_col = 2, 3, 0
    assert rows["oracle"][f1_col].strip() == "1.000 ± 0.000"
    assert rows["bpda-gmm"][f1_col].strip() == "**0.950 ± 0.000**"
    assert rows["nn"][f1_col].strip() == "0.900 ± 0.000"
    assert rows["bpda-gmm"][dup_col].strip() == rows["nn"][dup_col].strip() == "**1.00 ± 0.00**"
    assert rows["nn"][ate_col].strip() == "**0.020 ± 0.000**"
    assert rows["oracle"][ate_col].strip() == "0.010 ± 0.000"
    assert "n/a" in rows["nn"][4]  # assoc. acc. missing
    assert "CAPTION" in text


def test_recommended_defaults_and_alpha_band_by_hand() -> None:
    def rows(f1s: list[float], ates: list[float]) -> list[dict]:
        return [
            {"value": v, "landmark_f1": f, "landmark_f1_std": 0.0, "ate_rmse": a}
            for v, f, a in zip((0.1, 1.0, 10.0, 100.0), f1s, ates, strict=True)
        ]

    sens = {
        "frontend.alpha": {
            "a": rows([0.90, 0.95, 0.96, 0.80], [0.1, 0.1, 0.2, 0.1]),
            "b": rows([0.92, 0.97, 0.96, 0.70], [0.1, 0.1, 0.2, 0.1]),
        }
    }
    grid = [("frontend.alpha", (0.1, 1.0, 10.0, 100.0))]
    (rec,) = analysis.recommended_defaults(sens, grid)
    # mean F1: 0.91, 0.96, 0.96, 0.75 -> 1 and 10 tie; ATE 0.1 < 0.2 -> 1
    assert rec["recommended"] == 1.0 and rec["tied_values"] == [1.0, 10.0]
    assert rec["mean_f1"] == pytest.approx(0.96) and rec["current_default"] == 1.0
    band = analysis.f1_band(sens["frontend.alpha"]["a"])
    assert (band["best_value"], band["low"], band["high"]) == (10.0, 1.0, 10.0)
    assert not band["open_low"] and not band["open_high"]
    band_b = analysis.f1_band(sens["frontend.alpha"]["b"])
    assert (band_b["best_value"], band_b["low"], band_b["high"]) == (1.0, 1.0, 10.0)


def test_binned_profile_covers_every_frame_with_bin_means() -> None:
    be = np.arange(1200, dtype=float)
    p = binned_profile(np.zeros(1200), be)
    edges = np.array([0, *p["frame"]], dtype=int)
    assert edges[-1] == 1200 and np.all(np.diff(edges) >= 5)
    assert np.diff(edges)[-1] > 10 * np.diff(edges)[0]  # log-spaced: late bins are wide
    for lo, hi, v in zip(edges[:-1], edges[1:], p["backend_ms"], strict=True):
        assert v == pytest.approx((lo + hi - 1) / 2)


# ---------------------------------------------------------------------------------- planning
def test_overrides_equal_to_defaults_are_dropped_and_unknown_keys_rejected() -> None:
    assert normalize_overrides({"frontend.alpha": 1.0}) == ()
    assert normalize_overrides({"frontend.alpha": 2.0, "tempering.enabled": False}) == (
        ("frontend.alpha", 2.0),
        ("tempering.enabled", False),
    )
    with pytest.raises(BenchError, match="no_such"):
        normalize_overrides({"frontend.no_such": 1})
    labels = [label for label, _ in ablation_variants()]
    assert labels[0].startswith("full") and "no tempering" in labels
    # full, no tempering, no CRP, the count rule, the two non-default backend modes
    assert len(labels) == 6
    variants = dict(ablation_variants())
    assert variants["soft-count rule (DESIGN §2.7)"] == (("landmarks.rule", "count"),)


def test_quick_suite_plan() -> None:
    s = quick_suite()
    specs = s.specs()
    assert len(specs) == len(set(specs))
    gt_sims = {i.name for i in list_datasets() if i.has_ground_truth and i.name.startswith("sim:")}
    assert {d.split("?")[0] for d in s.comparison} == gt_sims
    assert all("frames=200" in d for d in s.comparison)
    alphas = dict(s.grid)["frontend.alpha"]
    assert len(alphas) >= 9 and min(alphas) == 0.01 and max(alphas) == 100
    # the default alpha is the comparison's bpda-gmm run, not a second run
    default_runs = [c[-1] for c in s.sensitivity_cells() if c[0] == "frontend.alpha" and c[1] == 1]
    comp = {c[-1] for c in s.comparison_cells()}
    assert default_runs and all(r in comp for r in default_runs)
    assert sum(sp.kind is TaskKind.SCALING for sp in specs) == 1
    assert sum(sp.kind is TaskKind.LOG_OVERHEAD for sp in specs) == 1


# ------------------------------------------------------------------------- end to end, resume
def _tiny_suite() -> Suite:
    return Suite(
        name="tiny",
        seeds=(1,),
        comparison=(TINY,),
        strategies=("oracle", "bpda-gmm"),
        ablation=(TINY,),
        ablation_seeds=(1,),
        sensitivity=(TINY,),
        sensitivity_seeds=(1,),
        grid=(("frontend.alpha", (0.1, 1.0, 10.0)), ("tempering.ambiguity_ratio", (1.5, 3.0))),
        scaling_sizes=(100, 1000),
        scaling_frames=8,
        log_overhead=TINY,
        timebox_s=120.0,
    )


def test_tiny_suite_writes_report_results_and_plots(tmp_path: Path) -> None:
    suite = _tiny_suite()
    path = run_suite(suite, tmp_path, jobs=1, progress=False, command="bpda-slam bench tiny")
    text = path.read_text()
    for heading in (
        "## 1. Comparison",
        "## 2. Ablation",
        "## 3. Sensitivity",
        "### Recommended defaults",
        "within 0.02 of its best",
        "## 4. How the cost grows",
        "### Association time per detection",
        "### Back-end time per frame",
        "### Total time of bpda-gmm relative to the oracle",
        "### Logging overhead",
    ):
        assert heading in text, heading
    # every table is followed by its caption (command, seeds, machine, date)
    blocks = text.split("\n\n")
    tables = [b for b in blocks if b.lstrip().startswith("|")]
    captions = [b for b in blocks if b.startswith("_command: `bpda-slam bench tiny`")]
    assert tables and len(captions) == len(tables)
    assert all("seeds:" in c and "machine:" in c and "date:" in c for c in captions)
    for png in (
        "sensitivity_frontend_alpha.png",
        "sensitivity_tempering_ambiguity_ratio.png",
        "scaling_association.png",
        "scaling_backend.png",
    ):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["runs"]) == len(suite.specs())
    assert all(r["error"] is None for r in data["runs"]), [r["error"] for r in data["runs"]]
    assert set(data["comparison"][TINY]) == {"oracle", "bpda-gmm"}
    assert data["comparison"][TINY]["oracle"]["landmark_f1"] == pytest.approx(
        next(
            r["metrics"]["landmark_f1"]
            for r in data["runs"]
            if r["strategy"] == "oracle" and r["kind"] == "run"
        )
    )
    assert [r["key"] for r in data["recommended_defaults"]] == [
        "frontend.alpha",
        "tempering.ambiguity_ratio",
    ]
    assert data["log_overhead"]["same_metrics"] is True and data["log_overhead"]["ratio"] > 0

    # resuming from the journal runs nothing again
    lines = (tmp_path / "journal.jsonl").read_text().splitlines()
    run_suite(suite, tmp_path, jobs=1, progress=False, command="bpda-slam bench again")
    assert (tmp_path / "journal.jsonl").read_text().splitlines() == lines
    history = json.loads((tmp_path / "invocations.json").read_text())
    assert [h["executed"] for h in history] == [len(suite.specs()), 0]
    text = path.read_text()
    assert "2 invocations since" in text and "`bpda-slam bench tiny`" in text


def test_resume_runs_only_what_the_journal_lacks(tmp_path: Path) -> None:
    journal = tmp_path / "journal.jsonl"
    specs = [RunSpec(TINY, "oracle", 1), RunSpec(TINY, "nn", 1)]
    first = run_all(specs, journal=journal)
    lines = journal.read_text().splitlines()
    assert len(lines) == 2
    # keep the oracle's line, cut the other as a killed suite would leave it
    journal.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    again = run_all(specs, journal=journal)
    assert [r.spec for r in again] == specs
    assert again[0].wall_s == first[0].wall_s  # read back, not re-run
    assert [r.spec for r in read_journal(journal)] == specs  # exactly one new complete line
    assert again[1].metrics["association_accuracy"] == first[1].metrics["association_accuracy"]


def test_timeboxed_run_is_final_not_failed(tmp_path: Path) -> None:
    spec = RunSpec(TINY, "bpda-gmm", 1, timebox_s=0.0)
    r = execute(spec)
    assert r.timed_out and not r.ok and r.final and "timed out" in (r.error or "")
    journal = tmp_path / "j.jsonl"
    run_all([spec], journal=journal)
    run_all([spec], journal=journal)
    assert len(read_journal(journal)) == 1


def test_cli_custom_suite_and_flag_conflict(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(
        app,
        ["bench", "--suite", "quick", "--datasets", TINY, "--out", str(tmp_path / "x")],
    )
    assert res.exit_code == 2 and "custom suite" in res.output
    out = tmp_path / "custom"
    args = ["bench", "--datasets", TINY, "--strategies", "oracle,nn", "--seeds", "1"]
    res = runner.invoke(app, [*args, "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    text = (out / "report.md").read_text()
    assert "suite `custom`" in text and "## 1. Comparison" in text
    assert "## 3. Sensitivity" not in text
    res = runner.invoke(app, ["bench", "--datasets", TINY, "--strategies", "magic"])
    assert res.exit_code == 2 and "unknown strategy 'magic'" in res.output


# ------------------------------------------------------------------------------------- Dask
def test_dask_local_cluster_gives_the_same_results_as_local(tmp_path: Path) -> None:
    distributed = pytest.importorskip("dask.distributed")
    specs = [RunSpec(TINY, "bpda-gmm", 1), RunSpec(TINY, "nn", 2), RunSpec(TINY, "oracle", 1)]
    local = run_all(specs)
    pool = run_all(specs, jobs=2)  # local worker processes
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        remote = run_all(specs, scheduler=cluster.scheduler_address, journal=tmp_path / "j")
    assert [r.spec for r in remote] == specs
    for a, b in [*zip(local, remote, strict=True), *zip(local, pool, strict=True)]:
        assert a.ok and b.ok, (a.error, b.error)
        for m in (*ASSOCIATION, "num_landmarks", "detections"):
            assert a.metrics[m] == b.metrics[m], m
        assert a.metrics["ate_rmse"] == pytest.approx(b.metrics["ate_rmse"], rel=1e-9)
    assert len(read_journal(tmp_path / "j")) == 3


# ---------------------------------------------------------------------------------- scaling
def test_scaling_measurement_grows_the_world_not_the_gate() -> None:
    m = measure_association_scaling(sizes=(2000, 50, 500), frames=10, warmup=2)
    assert m["landmarks"] == [50, 500, 2000]  # sorted, as built
    assert np.all(np.diff(m["world_side_m"]) > 0)
    for state in ("steady", "pending"):
        for q in ("p50_ms", "p95_ms", "p50_cpu_ms", "p95_cpu_ms"):
            v = np.array(m[f"{state}_{q}"])
            assert np.all(np.isfinite(v)) and np.all(v >= 0) and v.shape == (3,)
        assert np.all(np.array(m[f"{state}_p50_ms"]) > 0)
        for clock in ("", "_cpu"):
            p50, p95 = m[f"{state}_p50{clock}_ms"], m[f"{state}_p95{clock}_ms"]
            assert np.all(np.array(p95) >= np.array(p50))
    cands = np.array(m["steady_candidates"])
    assert np.all(cands > 0.3) and cands.max() / cands.min() < 3  # constant density
    assert m["pending"] == [50, 128, 128]  # min_rebuild bounds the pending set here
    g = m["growth_1k_100k"]  # nearest sizes to 1k and 100k: 500 and 2000
    assert (g["from"], g["to"]) == (500, 2000)
    assert g["steady"] == pytest.approx(m["steady_p95_ms"][2] / m["steady_p95_ms"][1])


def test_associate_frame_decides_like_estimator_step() -> None:
    ds = open_dataset("sim:aliased?frames=40", seed=3)
    est = Estimator(Config(), ds.class_names, ds.sensor)
    T_prev = None
    compared = 0
    for frame in ds:
        odo = frame.odometry.T_prev_curr
        T_pred = odo if T_prev is None else T_prev @ odo
        hyps = associate_frame(est, frame, T_pred)
        step = est.step(frame)
        T_prev = step.T_world_body
        assert len(hyps) == len(step.associations)
        for h, rec in zip(hyps, step.associations, strict=True):
            assert h.det.index == rec.index
            if rec.decision is Decision.NEW:
                assert h.dominant is None
            elif rec.decision is Decision.EXISTING:
                assert h.dominant == rec.landmark
            np.testing.assert_allclose(
                h.weights, [c.tempered_posterior for c in rec.candidates], rtol=1e-12
            )
            compared += 1
    assert compared > 100
