"""One training step for everyone: the trainer, tools/bench_train.py and tools/gpu_check.py all run
awam_dist.train.step.TrainStep, no tool reaches into the training package's private names, and the
benchmark's step computes the trainer's loss."""

from __future__ import annotations

import ast
import argparse
import importlib

import pytest

from tests.launch import REPO, TOY, launch, metrics


def train_imports(path) -> list[tuple[int, str, str]]:
    """(line, module, name) of every ``from awam_dist.train... import name`` in a file, inside functions too."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("awam_dist.train"):
            found += [(node.lineno, node.module, alias.name) for alias in node.names]
    return found


def test_tools_use_only_the_public_names_of_the_training_package():
    private = []
    for tool in sorted((REPO / "tools").glob("*.py")):
        for line, module, name in train_imports(tool):
            public = getattr(importlib.import_module(module), "__all__", None)
            if name.startswith("_") or (public is not None and name not in public):
                private.append(f"tools/{tool.name}:{line} imports {name} from {module}")
    assert private == []


def test_the_check_sees_a_private_name(tmp_path):
    tool = tmp_path / "tool.py"
    tool.write_text("def f():\n    from awam_dist.train.step import micro_inputs, TrainStep\n")
    (line, module, name), _ = train_imports(tool)
    assert name not in importlib.import_module(module).__all__  # what the test above would report


@pytest.mark.parametrize("tool", ["bench_train.py", "gpu_check.py"])
def test_the_benchmarks_run_the_trainers_step(tool):
    names = {(module, name) for _, module, name in train_imports(REPO / "tools" / tool)}
    assert ("awam_dist.train.step", "TrainStep") in names


@pytest.mark.slow
def test_the_benchmark_step_computes_the_trainers_loss(tmp_path):
    from tools import bench_train

    run = ("train.steps=1", "dist.param_dtype=fp32")
    launch(1, tmp_path / "run", *run)  # the trainer on one gloo rank: its step 1
    trained = metrics(tmp_path / "run")[0]
    assert sorted(trained["path"]) == ["joint", "world"]  # a robot and a human micro-batch: both experts run
    args = argparse.Namespace(config=str(TOY), steps=1, warmup=0, step=0,
                              overrides=["dist.device=cpu", "data.source=synthetic", *run])
    timed = bench_train.launch(args, 1, 1)
    assert timed["paths"] == trained["path"]
    assert timed["loss"] == trained["loss"]
