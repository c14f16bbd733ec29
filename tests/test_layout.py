"""Package layout (DESIGN.md §7): the four folders install as bpda_slam.* subpackages, and
``bpda_slam.core`` imports none of the other three (nor viser, fastapi, open3d)."""

from __future__ import annotations

import ast
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"viewer", "app", "datasets", "viser", "fastapi", "open3d", "uvicorn", "mcap", "evo"}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level >= 2 and mod.split(".")[0] in FORBIDDEN:
                out.append((node.lineno, "bpda_slam." + mod))
            elif node.level == 0:
                out.append((node.lineno, mod))
    return out


def test_core_imports_only_allowed_packages() -> None:
    allowed = {"numpy", "scipy", "gtsam", "pydantic", "__future__", "yaml"}
    bad = []
    for path in sorted((ROOT / "core").rglob("*.py")):
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top == "bpda_slam":
                sub = mod.split(".")[1] if "." in mod else ""
                if sub != "core":
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
            elif top in sys.stdlib_module_names or top in allowed:
                continue
            else:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "core/ must stay pure: " + "; ".join(bad)


def test_layout_check_catches_a_forbidden_import(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("from ..viewer import app\nimport viser\n", encoding="utf-8")
    mods = [m for _, m in _imports(f)]
    assert "bpda_slam.viewer" in mods and "viser" in mods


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
        "from importlib.resources import files\n"
        "assert files('bpda_slam.datasets').joinpath('schemas').is_dir()\n"
        "print(bpda_slam.core.__file__)\n"
    )
    proc = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.strip()
    assert out.startswith(site), f"imported from {out}, not from the installed wheel"
