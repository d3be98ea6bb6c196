"""The import contracts of pyproject.toml (``lint-imports``) hold for the tree, and a wrong-way import
breaks them: a copy of the packages where the controller imports the MuJoCo plant fails the check,
naming the contract it breaks."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cli", "bench", "services", "shared")
LINT = Path(sys.executable).with_name("lint-imports")
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def copy_tree(dest: Path) -> Path:
    for name in PACKAGES:
        shutil.copytree(ROOT / name, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def lint(tree: Path) -> subprocess.CompletedProcess:
    """lint-imports with the repository's contracts, the packages imported from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([str(LINT), "--config", str(ROOT / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_tree_keeps_every_contract(tmp_path):
    result = lint(copy_tree(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_a_wrong_way_import_breaks_the_layers(tmp_path):
    tree = copy_tree(tmp_path)
    gains = tree / "shared" / "control" / "gains.py"
    gains.write_text(gains.read_text() + "\nimport shared.sim.plant  # the wrong way: control -> sim\n")
    result = lint(tree)
    assert result.returncode != 0
    out = " ".join(result.stdout.split())  # a long contract name is wrapped over lines
    layers = next(c["name"] for c in CONTRACTS if c.get("containers") == ["shared"])
    assert f"{layers} BROKEN" in out, result.stdout
    assert "shared.control.gains -> shared.sim.plant" in out
