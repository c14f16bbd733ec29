"""The ``bpda-slam`` command line: a thin layer that parses, imports lazily and calls the
library functions in ``bpda_slam.app.run`` (STYLE.md). One module per group of commands;
``common`` states the convention they all follow."""

from __future__ import annotations

# Importing a module registers its commands; this order is the order of `bpda-slam --help`.
from . import data  # isort: skip  # noqa: F401
from . import runs  # isort: skip  # noqa: F401
from . import inspection  # isort: skip  # noqa: F401
from . import benchmarks  # isort: skip  # noqa: F401
from . import viewing  # isort: skip  # noqa: F401
from .common import METRIC_ROWS, app, print_metrics

__all__ = ["METRIC_ROWS", "app", "main", "print_metrics"]


def main() -> None:
    import warnings

    from bpda_slam.datasets.status import TruncatedWarning

    # The commands report a cut-short input once, from its FileStatus.
    warnings.simplefilter("ignore", TruncatedWarning)
    app()
