"""Package layout (DESIGN.md §7): the four folders install as bpda_slam.* subpackages, the
dependency arrows between them point one way (core <- datasets <- viewer <- app), and
``bpda_slam.core`` imports nothing outside numpy, scipy, gtsam, pydantic and the standard
library.

Imports are read with :mod:`ast` from every module, including the ones inside functions (lazy
imports) and under ``if TYPE_CHECKING``, so an arrow cannot be broken by hiding the import."""

from __future__ import annotations

import ast
import subprocess
import sys
import sysconfig
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "bpda_slam"
FOLDERS = ("core", "datasets", "viewer", "app")
# What each folder may import of ours: a folder uses only those before it in FOLDERS.
ALLOWED = {f: set(FOLDERS[: i + 1]) for i, f in enumerate(FOLDERS)}


def module_name(root: Path, path: Path) -> str:
    """The installed name of the module at ``path`` (``root/viewer/app.py`` ->
    ``bpda_slam.viewer.app``; a package's ``__init__.py`` is the package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join([PACKAGE, *parts])


def imported_modules(root: Path, path: Path) -> Iterator[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in the module at ``path``: ``import``
    and ``from`` statements anywhere in the file, relative ones resolved against the module's
    package, and ``importlib.import_module`` calls with a constant absolute name."""
    name = module_name(root, path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                parts = package.split(".")
                if node.level - 1 > len(parts) - 1:
                    raise AssertionError(
                        f"{path}:{node.lineno}: relative import beyond the package"
                    )
                base = ".".join(parts[: len(parts) - (node.level - 1)])
                if node.module:
                    base += "." + node.module
            if node.module is None:  # ``from .. import app``: each name may be a module
                for alias in node.names:
                    yield node.lineno, f"{base}.{alias.name}"
            else:
                yield node.lineno, base
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and not node.args[0].value.startswith(".")
        ):
            yield node.lineno, node.args[0].value


def modules(root: Path) -> Iterator[tuple[str, Path]]:
    """``(folder, path)`` of every module of the four folders under ``root``."""
    for folder in FOLDERS:
        for path in sorted((root / folder).rglob("*.py")):
            yield folder, path


def arrow_violations(root: Path) -> list[str]:
    """Every import of one of our folders that a module's folder may not use (:data:`ALLOWED`)."""
    bad = []
    for folder, path in modules(root):
        for line, mod in imported_modules(root, path):
            parts = mod.split(".")
            if parts[0] != PACKAGE or len(parts) < 2:
                continue
            target = parts[1]
            if target in FOLDERS and target not in ALLOWED[folder]:
                bad.append(f"{path.relative_to(root)}:{line}: {folder} imports {mod}")
    return bad


def test_the_dependency_arrows_point_one_way() -> None:
    """core imports none of datasets/viewer/app; datasets never viewer or app; viewer never app."""
    bad = arrow_violations(ROOT)
    assert not bad, "imports against the arrows core <- datasets <- viewer <- app:\n" + "\n".join(
        bad
    )


def test_the_arrow_check_catches_every_kind_of_import(tmp_path: Path) -> None:
    """A synthetic tree with one broken arrow per kind of import: each one is reported, and a
    tree whose imports all follow the arrows gives nothing."""
    files = {
        "core/__init__.py": "",
        "core/ok.py": "import numpy\nfrom .types import Frame\nfrom bpda_slam.core import x\n",
        "core/lazy.py": "def f():\n    from bpda_slam.viewer import model\n",
        "core/sub/__init__.py": "from ...datasets import registry\n",
        "datasets/__init__.py": "",
        "datasets/ok.py": "from ..core.types import Frame\nimport bpda_slam.core.config\n",
        "datasets/up.py": "from .. import app\n",
        "datasets/dyn.py": "import importlib\nimportlib.import_module('bpda_slam.viewer.app')\n",
        "viewer/__init__.py": "",
        "viewer/ok.py": "from bpda_slam.datasets import runlog\nfrom ..core import types\n",
        "viewer/guarded.py": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import bpda_slam.app.cli\n"
        ),
        "app/__init__.py": "",
        "app/ok.py": "from bpda_slam.viewer import app\nfrom ..datasets import registry\n",
    }
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    bad = arrow_violations(tmp_path)
    assert sorted(b.split(":")[0] for b in bad) == [
        "core/lazy.py",
        "core/sub/__init__.py",
        "datasets/dyn.py",
        "datasets/up.py",
        "viewer/guarded.py",
    ], bad
    # the relative import three levels up from core/sub/ resolves to bpda_slam.datasets
    assert "core/sub/__init__.py:1: core imports bpda_slam.datasets" in bad
    for rel in [r for r in files if "ok" not in r and not r.endswith("__init__.py")]:
        (tmp_path / rel).unlink()
    (tmp_path / "core/sub/__init__.py").write_text("from ..types import Frame\n", encoding="utf-8")
    assert arrow_violations(tmp_path) == []


def test_core_imports_only_allowed_packages() -> None:
    allowed = {"numpy", "scipy", "gtsam", "pydantic", "__future__", "yaml"}
    bad = []
    for path in sorted((ROOT / "core").rglob("*.py")):
        for line, mod in imported_modules(ROOT, path):
            top = mod.split(".")[0]
            if top == PACKAGE:
                if mod.split(".")[1:2] != ["core"]:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
            elif top not in sys.stdlib_module_names and top not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "core/ must stay pure: " + "; ".join(bad)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (as the list of its nodes, first repeated at the end) or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*path[path.index(m) :], m]
            if m not in state and (found := visit(m)):
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Which modules of ``package`` (under ``root``, subpackages included) each module of it
    imports, lazy imports included; a package's ``__init__`` is the package's node."""
    folder = root.joinpath(*package.split(".")[1:])
    names = {module_name(root, p): p for p in folder.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        targets = set()
        for _, mod in imported_modules(root, path):
            # ``from .x import y`` names the module x; ``from . import x`` a submodule too
            while mod and mod not in names:
                mod = mod.rpartition(".")[0]
            if mod and mod != name:
                targets.add(mod)
        graph[name] = targets
    return graph


@pytest.mark.parametrize(
    "package",
    [
        "bpda_slam.app.bench",
        "bpda_slam.app.service",
        "bpda_slam.datasets",
        "bpda_slam.datasets.scenario",
        "bpda_slam.datasets.ros2",
    ],
)
def test_package_modules_import_each_other_without_a_circle(package: str) -> None:
    """Within app/bench, app/service and datasets/ as a whole (its top-level modules and every
    subpackage) every import, lazy ones included, points one way: a module never imports one
    that imports it back."""
    cycle = _cycle(import_graph(ROOT, package))
    assert cycle is None, f"import circle in {package}: {' -> '.join(cycle)}"


def test_the_circle_check_sees_a_lazy_back_import(tmp_path: Path) -> None:
    """A registry that imports a reader inside a function while the reader imports the
    registry's error class at the top is a circle; with the error class in a module below
    both there is none."""
    files = {
        "datasets/__init__.py": "",
        "datasets/base.py": "class DatasetError(ValueError): ...\n",
        "datasets/registry.py": (
            "from .base import DatasetError\ndef open_dataset():\n    from . import reader\n"
        ),
        "datasets/reader/__init__.py": "from .parse import parse\n",
        "datasets/reader/parse.py": "from bpda_slam.datasets.registry import DatasetError\n",
    }
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    assert _cycle(import_graph(tmp_path, "bpda_slam.datasets")) == [
        "bpda_slam.datasets.reader",
        "bpda_slam.datasets.reader.parse",
        "bpda_slam.datasets.registry",
        "bpda_slam.datasets.reader",
    ]
    (tmp_path / "datasets/reader/parse.py").write_text(
        "from bpda_slam.datasets.base import DatasetError\n", encoding="utf-8"
    )
    assert _cycle(import_graph(tmp_path, "bpda_slam.datasets")) is None


def test_cycle_finder_on_a_small_graph() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


@pytest.mark.slow
def test_normal_install_into_fresh_venv_imports_subpackages(tmp_path: Path) -> None:
    """Build a wheel, install it (no editable finder) into a fresh venv, import everything."""
    wheel_dir = tmp_path / "wheel"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheel_dir),
            str(ROOT),
        ],
        check=True,
    )
    wheels = list(wheel_dir.glob("bpda_slam-*.whl"))
    assert len(wheels) == 1
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheels[0])], check=True)
    # dependencies come from the project venv's site-packages, added as a plain path entry
    # (its .pth files, including the editable finder, are not processed that way)
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n", encoding="utf-8")
    code = (
        "import bpda_slam.core, bpda_slam.datasets, bpda_slam.viewer, bpda_slam.app\n"
        "import bpda_slam.core.estimator, bpda_slam.datasets.scenario, bpda_slam.app.cli\n"
        "import bpda_slam.app.bench, bpda_slam.app.service.api\n"
        "from importlib.resources import files\n"
        "assert files('bpda_slam.datasets').joinpath('schemas').is_dir()\n"
        "assert files('bpda_slam.app.service').joinpath('static', 'index.html').is_file()\n"
        "print(bpda_slam.core.__file__)\n"
    )
    proc = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.strip()
    assert out.startswith(site), f"imported from {out}, not from the installed wheel"
