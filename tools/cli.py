"""Console-script entry points (``[project.scripts]`` in pyproject.toml) for the user-facing tools.

``tools`` is installed as a package beside ``awam_dist`` (``pip install -e .``), so every tool
imports the project and its sibling tools without ``sys.path`` edits, runs as
``python tools/<name>.py`` from a checkout, and as ``awam-<name>`` from anywhere. Each entry
here calls the tool's ``main()``; tools return their report (a dict) for tests and notebooks,
which a console script would take for an exit status, so only an int status is passed on.
"""

from __future__ import annotations

import importlib
import sys


def _run(module: str) -> int:
    result = importlib.import_module(f"tools.{module}").main()
    return result if isinstance(result, int) else 0


def _build(module: str, *errors: type[Exception]) -> int:
    """A builder, whose user errors (awam_dist.data.build.USER_ERRORS and ``errors``: settings that changed, a
    data set that does not fit) print as one line each, without a traceback; exit status 2."""
    from awam_dist.data.build import USER_ERRORS

    try:
        return _run(module)
    except (*USER_ERRORS, *errors) as exc:
        for line in str(exc).splitlines():
            print(f"error: {line}", file=sys.stderr)
        return 2


def build_metaworld() -> int:
    return _build("build_metaworld")


def build_lerobot() -> int:
    from awam_dist.data.sources.lerobot import LeRobotFormatError

    return _build("build_lerobot", LeRobotFormatError)


def build_human() -> int:
    from awam_dist.data.sources.human import AnnotationFormatError

    return _build("build_human", AnnotationFormatError)


def inspect_shard() -> int:
    return _run("inspect_shard")


def export() -> int:
    return _run("export")


def serve() -> int:
    return _run("serve_policy")


def sample() -> int:
    return _run("sample")


def eval_metaworld() -> int:
    return _run("eval_metaworld")


def memory_plan() -> int:
    return _run("memory_plan")


def plot_metrics() -> int:
    return _run("plot_metrics")


def bench_loader() -> int:
    return _run("bench_loader")


def bench_startup() -> int:
    return _run("bench_startup")


def verify_checkpoint() -> int:
    return _run("verify_checkpoint")
