"""The layering of docs/architecture.md, enforced: the import-linter contracts in pyproject.toml.

device ← estimation ← classification ← teleop, and inside each package the
layers its contract names (teleop: cli on top, control and transport at the
bottom).  The second test shows the check is live: the same contracts run on
a copy of the tree with one upward import added, and must fail naming it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("device", "estimation", "classification", "teleop")


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    """Run import-linter with the project's contracts on the packages found in ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    return subprocess.run([sys.executable, "-c", code, "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
                          cwd=tree, env=env, capture_output=True, text=True, timeout=120)


def test_the_layering_contracts_hold():
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout, result.stdout


def test_an_upward_import_breaks_the_contracts(tmp_path):
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("data", "__pycache__", "*.json"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / "device" / "models" / "kinematics.py"
    target.write_text(target.read_text() + "\nimport teleop.nodes.slave  # an upward import\n")
    inner = tmp_path / "teleop" / "control" / "watchdog.py"
    inner.write_text(inner.read_text() + "\nimport teleop.nodes.master  # control must not reach up into the processes\n")
    result = lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    assert "device.models.kinematics -> teleop.nodes.slave" in result.stdout, result.stdout
    assert "teleop.control.watchdog -> teleop.nodes.master" in result.stdout, result.stdout
