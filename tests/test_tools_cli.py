"""Tools and launch scripts import the installed project (no sys.path edits) and are console scripts."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_no_tool_or_launch_script_edits_sys_path():
    offenders = []
    for path in sorted([*(REPO / "tools").glob("*.py"), *(REPO / "launch").glob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", None) == "sys":
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert offenders == []


def test_console_scripts_name_the_user_facing_tools():
    for name in ("awam-build-metaworld", "awam-build-lerobot", "awam-export", "awam-serve", "awam-sample",
                 "awam-eval-metaworld", "awam-inspect-shard", "awam-memory-plan", "awam-verify-checkpoint"):
        module, function = SCRIPTS[name].split(":")
        assert callable(getattr(importlib.import_module(module), function)), name


@pytest.mark.parametrize("script", ["tools/build_lerobot.py", "tools/memory_plan.py", "launch/stage1.py"])
def test_scripts_run_by_path_from_elsewhere(script, tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / script), "--help"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage" in proc.stdout.lower()
