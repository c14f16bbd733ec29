"""Benchmarks (docs/benchmarks.md): suites of independent runs, executed locally or on a Dask
cluster, aggregated into tables and written as a report.

The modules, each importing only those listed before it:

- :mod:`.scaling`: the measurements of how the cost grows (association against map size, the
  run log's overhead);
- :mod:`.runner`: one unit of work (:class:`RunSpec`, :class:`RunResult`), its execution, the
  journal and the executors;
- :mod:`.tables`: aggregation and the Markdown tables;
- :mod:`.provenance`: the machine, revision, date and command of a suite;
- :mod:`.suites`: which runs make up ``quick``, ``full`` and ``custom``;
- :mod:`.analysis`: what the aggregates say, and the recommended defaults;
- :mod:`.plots`: the report's PNG plots;
- :mod:`.report`: ``report.md`` and ``results.json``, and :func:`run_suite`, the entry point;
- :mod:`.viewer`: ``bpda-slam bench-viewer``, the viewer's start-up, scrub and re-run times
  (independent of the others).

The names below are the package's public interface, re-exported from those modules.
"""

from .report import main_comparison, run_suite
from .runner import (
    ALL_STRATEGIES,
    DEFAULT_DATASETS,
    BenchError,
    RunResult,
    RunSpec,
    TaskKind,
    binned_profile,
    execute,
    read_journal,
    run_all,
)
from .suites import Suite, custom_suite, full_suite, make_suite, quick_suite
from .tables import aggregate_cells, render_table

__all__ = [
    "ALL_STRATEGIES",
    "DEFAULT_DATASETS",
    "BenchError",
    "RunResult",
    "RunSpec",
    "Suite",
    "TaskKind",
    "aggregate_cells",
    "binned_profile",
    "custom_suite",
    "execute",
    "full_suite",
    "main_comparison",
    "make_suite",
    "quick_suite",
    "read_journal",
    "render_table",
    "run_all",
    "run_suite",
]
