"""The benchmark suites (docs/benchmarks.md): which runs make up ``quick``, ``full`` and a
``custom`` comparison, and how each section's table cells map to runs.

A :class:`Suite` is declarative: data sets, strategies, seeds, the ablation variants, the
sensitivity grid and the scaling measurements. :meth:`Suite.specs` lists every run once: a run
needed by several sections (``bpda-gmm`` with the defaults is the comparison's row, the
ablation's "full" and the sensitivity study's default value) is the same :class:`RunSpec`,
because overrides equal to the default configuration are dropped (:func:`normalize_overrides`).

Data sets come from the registry (``bpda-slam datasets``): every entry flagged as having ground
truth. Recorded data sets do not depend on the seed (their name, a spec that reopens the same
data, does not change with it), so they run with the first seed only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np

from bpda_slam.core.config import Config, ConfigError, Strategy, apply_overrides

from .runner import ALL_STRATEGIES, BenchError, RunSpec, TaskKind
from .speed import ALTERNATIONS as SPEED_ALTERNATIONS
from .speed import SPEED_DATASETS

SUITES = ("quick", "full", "speed", "custom")

#: Frames of every simulated sequence in the quick suite (the worlds are those of the presets;
#: a shorter run is a prefix of the full one: docs/simulation.md).
QUICK_FRAMES = 200
#: sim:large is 20,000 frames by default; the full suite runs its first 5,000.
FULL_LARGE_FRAMES = 5000

ABLATION_PRESETS = ("sim:aliased", "sim:noisy-classifier", "sim:clutter", "sim:loop")
TEMPERING_OFF = {"tempering.enabled": False}
CRP_OFF = {"frontend.use_crp": False}
COUNT_RULE = {"landmarks.rule": "count"}
"""The soft-count confirmation rule (DESIGN.md §2.7: the soft count reaching
``landmarks.min_observations`` within ``tentative_timeout`` visible frames), the alternative to
the default existence probability (docs/design-existence.md) in the ablation."""


def _logspace(n: int) -> tuple[float, ...]:
    """``n`` log-spaced values from 0.01 to 100 (rounded to 4 significant digits)."""
    return tuple(float(f"{v:.4g}") for v in np.logspace(-2, 2, n))


QUICK_GRID: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("frontend.alpha", _logspace(9)),
    ("frontend.gate_probability", (0.9, 0.99, 0.999)),
    ("tempering.ambiguity_entropy", (0.3, 0.6, 0.9)),
    ("tempering.ambiguity_ratio", (1.5, 3.0, 10.0)),
)
FULL_GRID: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("frontend.alpha", _logspace(13)),
    ("frontend.gate_probability", (0.9, 0.95, 0.99, 0.995, 0.999)),
    ("tempering.ambiguity_entropy", (0.3, 0.45, 0.6, 0.75, 0.9)),
    ("tempering.ambiguity_ratio", (1.5, 2.0, 3.0, 5.0, 10.0)),
    ("frontend.semantic_gate", (0.01, 0.02, 0.05, 0.1, 0.2)),
)


def default_value(key: str) -> Any:
    """The default configuration's value at dotted ``key`` (JSON form: enums as strings)."""
    node: Any = Config().model_dump(mode="json")
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise BenchError(f"unknown configuration key {key!r}")
        node = node[part]
    return node


def normalize_overrides(overrides: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    """Validated overrides, sorted by key, without those equal to the default configuration
    (so that the same run is recognised whichever section asks for it)."""
    try:
        apply_overrides(Config(), dict(overrides))
    except ConfigError as exc:
        raise BenchError(str(exc)) from exc
    out = []
    for key, value in sorted(overrides.items()):
        v = value.value if hasattr(value, "value") else value
        if v != default_value(key):
            out.append((key, v))
    return tuple(out)


def ablation_variants() -> list[tuple[str, tuple[tuple[str, Any], ...]]]:
    """(label, overrides) of the ablation of DESIGN.md §4: the full method, without tempering,
    without the CRP (``frontend.use_crp=false``: the fixed null weight
    ``frontend.fixed_null_weight`` instead), the soft-count confirmation rule
    (``landmarks.rule=count``, DESIGN.md §2.7, against docs/design-existence.md's existence
    probability), and each
    ``backend.mode``. The mode that is the default is the full method itself and gets no row of
    its own; so does the count rule if it were the default."""
    mode = default_value("backend.mode")
    out = [(f"full (backend.mode={mode})", ())]
    out.append(("no tempering", normalize_overrides(TEMPERING_OFF)))
    null_w = default_value("frontend.fixed_null_weight")
    out.append((f"no CRP (fixed null weight {null_w:g})", normalize_overrides(CRP_OFF)))
    count = normalize_overrides(COUNT_RULE)
    if count:
        out.append(("count rule (DESIGN §2.7 old)", count))
    from bpda_slam.core.types import BackendMode

    for m in BackendMode:
        ov = normalize_overrides({"backend.mode": m.value})
        if ov:
            out.append((f"backend.mode={m.value}", ov))
    return out


@cache
def depends_on_seed(spec: str) -> bool:
    """Whether data set ``spec`` changes with the seed: simulated worlds do; for the others the
    data set's name (a spec that reopens the same data) is compared for two seeds."""
    from bpda_slam.datasets.registry import open_dataset

    if spec.startswith("sim:") or spec == "sim":
        return True
    for probe in (with_param(spec, "frames", 2), spec):  # two frames are cheap to make
        try:
            return open_dataset(probe, seed=1).name != open_dataset(probe, seed=2).name
        except Exception:  # no frames parameter: try the spec as it is
            continue
    return True  # unopenable here: let the run itself report the error


def with_param(spec: str, key: str, value: Any) -> str:
    """``spec`` with query parameter ``key=value`` added (``sim:office`` -> ``sim:office?k=v``)."""
    return f"{spec}{'&' if '?' in spec else '?'}{key}={value}"


@dataclass(frozen=True)
class Suite:
    """Everything one ``bpda-slam bench --suite NAME`` runs (module docstring)."""

    name: str
    seeds: tuple[int, ...]
    comparison: tuple[str, ...]
    strategies: tuple[str, ...] = ALL_STRATEGIES
    ablation: tuple[str, ...] = ()
    ablation_seeds: tuple[int, ...] = ()
    sensitivity: tuple[str, ...] = ()
    sensitivity_seeds: tuple[int, ...] = ()
    grid: tuple[tuple[str, tuple[float, ...]], ...] = ()
    scaling_sizes: tuple[int, ...] = ()
    scaling_frames: int = 0
    log_overhead: str | None = None
    log_repeats: int = 1
    speed: tuple[tuple[str, int], ...] = ()
    """(data set, alternations) timed against the floor (:mod:`.speed`)."""
    timebox_s: float | None = None
    timeboxes: tuple[tuple[str, str, float], ...] = ()
    """(data set prefix, strategy, seconds): a tighter time limit for those runs."""
    notes: tuple[str, ...] = field(default_factory=tuple)

    # ----------------------------------------------------------------- runs of each section
    def _timebox(self, dataset: str, strategy: str) -> float | None:
        for prefix, strat, seconds in self.timeboxes:
            if dataset.startswith(prefix) and strategy == strat:
                return seconds
        return self.timebox_s

    def run_spec(
        self, dataset: str, strategy: str, seed: int, overrides: tuple[tuple[str, Any], ...] = ()
    ) -> RunSpec:
        return RunSpec(
            dataset, strategy, seed, overrides, timebox_s=self._timebox(dataset, strategy)
        )

    def seeds_for(self, dataset: str, seeds: Sequence[int]) -> tuple[int, ...]:
        return tuple(seeds) if depends_on_seed(dataset) else tuple(seeds[:1])

    def comparison_cells(self) -> list[tuple[str, str, RunSpec]]:
        """(data set, strategy, spec) of the comparison table."""
        return [
            (d, s, self.run_spec(d, s, seed))
            for d in self.comparison
            for s in self.strategies
            for seed in self.seeds_for(d, self.seeds)
        ]

    def ablation_cells(self) -> list[tuple[str, str, RunSpec]]:
        """(data set, variant label, spec) of the ablation of ``bpda-gmm``."""
        bpda = Strategy.BPDA_GMM.value
        return [
            (d, label, self.run_spec(d, bpda, seed, ov))
            for d in self.ablation
            for label, ov in ablation_variants()
            for seed in self.seeds_for(d, self.ablation_seeds)
        ]

    def sensitivity_cells(self) -> list[tuple[str, float, str, RunSpec]]:
        """(configuration key, value, data set, spec) of the one-at-a-time sensitivity study
        (every other key at its default)."""
        bpda = Strategy.BPDA_GMM.value
        return [
            (key, v, d, self.run_spec(d, bpda, seed, normalize_overrides({key: v})))
            for key, values in self.grid
            for v in values
            for d in self.sensitivity
            for seed in self.seeds_for(d, self.sensitivity_seeds)
        ]

    def scaling_spec(self) -> RunSpec | None:
        if not self.scaling_sizes:
            return None
        return RunSpec(
            "synthetic",
            Strategy.BPDA_GMM.value,
            1,
            kind=TaskKind.SCALING,
            params=(("frames", self.scaling_frames), ("sizes", self.scaling_sizes)),
        )

    def log_spec(self) -> RunSpec | None:
        if self.log_overhead is None:
            return None
        return RunSpec(
            self.log_overhead,
            Strategy.BPDA_GMM.value,
            self.seeds[0],
            kind=TaskKind.LOG_OVERHEAD,
            params=(("repeats", self.log_repeats),),
        )

    def speed_specs(self) -> list[RunSpec]:
        """One measurement per data set of :attr:`speed`: ``bpda-gmm``, the first seed."""
        return [
            RunSpec(
                d,
                Strategy.BPDA_GMM.value,
                self.seeds[0],
                kind=TaskKind.SPEED,
                params=(("alternations", n),),
            )
            for d, n in self.speed
        ]

    def specs(self) -> list[RunSpec]:
        """Every run of the suite once, in section order (measurement tasks first: they time
        the machine, so they run while it is least disturbed by the suite's other workers)."""
        out: list[RunSpec] = [s for s in (self.scaling_spec(), self.log_spec()) if s]
        out += self.speed_specs()
        out += [c[-1] for c in self.comparison_cells()]
        out += [c[-1] for c in self.ablation_cells()]
        out += [c[-1] for c in self.sensitivity_cells()]
        return list(dict.fromkeys(out))

    def frames_estimate(self) -> int | None:
        """Frames the suite's runs process in total, when every data set reports its length
        cheaply (simulated worlds: their ``frames`` parameter or preset default)."""
        total = 0
        for s in self.specs():
            if s.kind is not TaskKind.RUN:
                continue
            n = _sim_frames(s.dataset)
            if n is None:
                return None
            total += n
        return total


def _sim_frames(spec: str) -> int | None:
    if not spec.startswith("sim:"):
        return None
    from bpda_slam.datasets.registry import parse_spec
    from bpda_slam.datasets.sim.presets import parse_params

    _, name, params = parse_spec(spec)
    try:
        return int(parse_params(name, params).frames)
    except Exception:
        return None


# ---------------------------------------------------------------------------------- suites
def ground_truth_datasets() -> list[str]:
    """Names of the registered data sets that have ground truth (``bpda-slam datasets``)."""
    from bpda_slam.datasets.registry import list_datasets

    return [i.name for i in list_datasets() if i.has_ground_truth]


def _present(names: Sequence[str], available: Sequence[str]) -> tuple[str, ...]:
    return tuple(n for n in names if n in available)


def quick_suite() -> Suite:
    """Seeds 1-2, every ``sim:`` data set (the vectorised simulator: seconds per sequence)
    shortened to ``QUICK_FRAMES`` frames; ablation on seed 1; sensitivity on two data sets,
    seed 1; scaling with 100 frames per map size; logging overhead once. Rendered (``rgbd:``,
    about half a second per frame to render once) and recorded data sets are in the full
    suite only."""
    gt = ground_truth_datasets()
    sims = [d for d in gt if d.startswith("sim:")]
    short = {d: with_param(d, "frames", QUICK_FRAMES) for d in sims}
    ablation = [short[d] for d in _present(ABLATION_PRESETS, sims)]
    sens = [short[d] for d in _present(("sim:aliased", "sim:clutter"), sims)]
    office = short.get("sim:office", next(iter(short.values()), None))
    return Suite(
        name="quick",
        seeds=(1, 2),
        comparison=tuple(short[d] for d in sims),
        ablation=tuple(ablation),
        ablation_seeds=(1,),
        sensitivity=tuple(sens),
        sensitivity_seeds=(1,),
        grid=QUICK_GRID,
        scaling_sizes=(100, 1000, 10_000, 100_000),
        scaling_frames=100,
        log_overhead=office,
        log_repeats=1,
        timebox_s=300.0,
        notes=(
            f"Every simulated sequence is shortened to its first {QUICK_FRAMES} frames "
            "(`?frames=` of the spec; the world is the preset's, a shorter run is a prefix of "
            "the full one). The routes do not come back to their start within that many frames, "
            "so the quick suite has no loop closure: it checks the pipeline and the relative "
            "standing of the strategies on local association (aliasing, clutter, confusion), "
            "not loop-closure behaviour. Rendered (`rgbd:`) and recorded data sets "
            "(victoria-park, kitti00-stereo) are in the full suite only.",
            "Ablation: seed 1 only; sensitivity: seed 1 on two data sets (full suite: seeds 1-5 "
            "and 1-2 on five data sets).",
        ),
    )


def full_suite() -> Suite:
    """Seeds 1-5 on every data set with ground truth at full length (``sim:large``: its first
    ``FULL_LARGE_FRAMES`` frames); ablation on seeds 1-5; sensitivity on five simulated data
    sets, seeds 1-2; jcbb on kitti00-stereo timeboxed to 10 minutes."""
    gt = ground_truth_datasets()
    comparison = [with_param(d, "frames", FULL_LARGE_FRAMES) if d == "sim:large" else d for d in gt]
    sims = [d for d in gt if d.startswith("sim:")]
    return Suite(
        name="full",
        seeds=(1, 2, 3, 4, 5),
        comparison=tuple(comparison),
        ablation=_present(ABLATION_PRESETS, sims),
        ablation_seeds=(1, 2, 3, 4, 5),
        sensitivity=_present((*ABLATION_PRESETS, "sim:office"), sims),
        sensitivity_seeds=(1, 2),
        grid=FULL_GRID,
        scaling_sizes=(100, 1000, 10_000, 100_000),
        scaling_frames=300,
        log_overhead="sim:office" if "sim:office" in sims else (sims[0] if sims else None),
        log_repeats=3,
        timebox_s=1800.0,
        timeboxes=(("kitti00-stereo", Strategy.JCBB.value, 600.0),),
        notes=(
            f"`sim:large` runs its first {FULL_LARGE_FRAMES} of 20,000 frames (six strategies "
            "times five seeds of the whole sequence would take most of a day here).",
            "Recorded data sets (victoria-park, kitti00-stereo) do not depend on the seed and "
            "run once; their 'ground truth' is each data set's reference (docs/datasets.md).",
            "Every run is timeboxed to 30 minutes; jcbb on kitti00-stereo (about 500 "
            "detections per frame) to 10 minutes. A timed-out run is reported as such.",
        ),
    )


def custom_suite(datasets: Sequence[str], strategies: Sequence[str], seeds: Sequence[int]) -> Suite:
    """The comparison only, on the given data sets, strategies and seeds (the ``bench``
    command's ``--datasets/--strategies/--seeds``)."""
    for s in strategies:
        try:
            Strategy(s)
        except ValueError as exc:
            names = ", ".join(ALL_STRATEGIES)
            raise BenchError(f"unknown strategy {s!r} (one of: {names})") from exc
    if not datasets or not strategies or not seeds:
        raise BenchError("the custom suite needs at least one data set, strategy and seed")
    return Suite(
        name="custom",
        seeds=tuple(seeds),
        comparison=tuple(datasets),
        strategies=tuple(strategies),
    )


def speed_suite(
    datasets: Sequence[str] | None = None,
    alternations: int = SPEED_ALTERNATIONS,
    per_dataset: dict[str, int] | None = None,
) -> Suite:
    """Each of ``datasets`` (default :data:`SPEED_DATASETS`, those registered here) timed
    against its floor, ``bpda-gmm`` seed 1, run and floor alternated ``alternations`` times
    (``per_dataset``: other counts for some data sets) (:mod:`.speed`)."""
    names = SPEED_DATASETS if datasets is None else tuple(datasets)
    if datasets is None:
        known = {i.name for i in _registered()}
        missing = [d for d in names if d not in known]
        names = tuple(d for d in names if d in known)
    else:
        missing = []
    counts = {d: int((per_dataset or {}).get(d, alternations)) for d in names}
    notes = [
        "Speed: a plain run, an instrumented (recorded) run and the floor (the recording "
        "replayed) alternate per data set in one process ("
        + ", ".join(f"{d}: {n}x" for d, n in counts.items())
        + "); medians.",
    ]
    if missing:
        notes.append(f"Not registered here, left out: {', '.join(missing)}.")
    return Suite(
        name="speed",
        seeds=(1,),
        comparison=(),
        speed=tuple(counts.items()),
        notes=tuple(notes),
    )


def _registered() -> list[Any]:
    from bpda_slam.datasets.registry import list_datasets

    return list(list_datasets())


def make_suite(name: str) -> Suite:
    if name == "quick":
        return quick_suite()
    if name == "full":
        return full_suite()
    if name == "speed":
        return speed_suite()
    raise BenchError(
        f"unknown suite {name!r} (quick, full, speed, or custom through --datasets ...)"
    )


def total_runs(suite: Suite) -> int:
    return len(suite.specs())


def log_range(values: Sequence[float]) -> bool:
    """Whether a grid is log-spaced (plotted on a log axis)."""
    v = [x for x in values if x > 0]
    if len(v) < 3 or len(v) != len(values):
        return False
    r = [math.log(b / a) for a, b in itertools.pairwise(v)]
    return max(r) / min(r) < 1.5 and v[-1] / v[0] >= 100
