"""The benchmark report's PNG plots (matplotlib, imported when a plot is drawn, with the Agg
backend: the report is written headless)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .analysis import BPDA, SENS_METRICS
from .runner import ORACLE
from .suites import default_value, log_range


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sensitivity(key: str, per: dict[str, list[dict]], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, len(SENS_METRICS), figsize=(4.2 * len(SENS_METRICS), 3.4))
    values = sorted({r["value"] for rows in per.values() for r in rows})
    logx = log_range(values)
    current = default_value(key)
    for ax, (m, head) in zip(axes, SENS_METRICS, strict=True):
        for d, rows in per.items():
            xs = [r["value"] for r in rows if r.get(m) is not None]
            ys = [r[m] for r in rows if r.get(m) is not None]
            es = [r[m + "_std"] for r in rows if r.get(m) is not None]
            if xs:
                ax.errorbar(xs, ys, yerr=es, marker="o", ms=3, capsize=2, label=d)
        if logx:
            ax.set_xscale("log")
        ax.axvline(current, color="0.6", ls=":", lw=1)
        ax.set_xlabel(key)
        ax.set_title(head)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"sensitivity to {key} (dotted: current default; mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_association_scaling(sc: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    n = sc["landmarks"]
    for state, style in (("steady", "-"), ("pending", "--")):
        for q, marker in (("p50", "o"), ("p95", "s"), ("p95_cpu", "^")):
            label = f"{q.replace('_cpu', ' CPU')}, index {state}"
            ax.plot(n, sc[f"{state}_{q}_ms"], style, marker=marker, label=label)
    ax.axhline(1.0, color="r", lw=0.8, ls=":", label="1 ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("landmarks in the map")
    ax.set_ylabel("association time per detection (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_backend(profiles: dict[str, dict[str, dict[str, list[float]]]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for d, by in profiles.items():
        line = None
        for s, style in ((BPDA, "-"), (ORACLE, ":")):
            p = by.get(s)
            if not p:
                continue
            kw = {"color": line.get_color()} if line is not None else {}
            (h,) = ax.plot(p["frame"], p["backend_ms"], style, label=f"{d} {s}", **kw)
            line = line or h
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trajectory length (frames)")
    ax.set_ylabel("back-end time per frame (ms, bin mean)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
