"""tests/launch.py's rank spawner: a forked rank of the preloaded interpreter gets what a new interpreter gets (the
script as ``__main__``, the launch's environment, its own session, stdout and stderr, the script's exit status),
and a failing rank stops the others, with or without the fork."""

from __future__ import annotations

import os
import sys

import pytest

from tests.launch import IMPORT_ENV, REPO, spawn_ranks

SCRIPT = """
import os, signal, sys, time
preloaded = "torch" in sys.modules
print(f"rank {os.environ['RANK']} of {os.environ['WORLD_SIZE']} {os.environ.get('EXTRA')} {sys.argv[1:]}")
print(f"main {__name__} cwd {os.getcwd()} path0 {sys.path[0]} session {os.getsid(0) == os.getpid()}")
print(f"preloaded {preloaded}")
print(f"stderr of {os.environ['RANK']}", file=sys.stderr)
how = sys.argv[1]
if os.environ["RANK"] == "1" and how == "exit":
    sys.exit(3)
if os.environ["RANK"] == "1" and how == "raise":
    raise ValueError("a rank's error")
if os.environ["RANK"] == "1" and how == "kill":
    os.kill(os.getpid(), signal.SIGKILL)
if os.environ["RANK"] == "1" and how == "exit_now":
    sys.stdout.flush()
    os._exit(4)
if how != "ok" and os.environ["RANK"] == "0":
    time.sleep(60)  # stopped by the spawner when rank 1 fails
"""


@pytest.fixture
def script(tmp_path):
    path = tmp_path / "rank.py"
    path.write_text(SCRIPT)
    return path


@pytest.mark.parametrize("fresh", [False, True])
def test_ranks_run_the_script_as_main_with_the_launch_environment(script, fresh):
    env = {**os.environ, **IMPORT_ENV, "EXTRA": "given"}
    proc = spawn_ranks(2, [str(script), "ok", "--flag"], env, timeout=60, fresh=fresh)
    assert proc.returncode == 0
    lines = proc.stdout.splitlines()
    assert lines[0] == "rank 0 of 2 given ['ok', '--flag']" and lines[3] == "rank 1 of 2 given ['ok', '--flag']"
    assert lines[1] == lines[4] == f"main __main__ cwd {REPO} path0 {script.parent} session True"
    assert lines[2] == lines[5] == f"preloaded {not fresh}"  # forks skip the imports: the point of them
    assert proc.stderr.splitlines() == ["stderr of 0", "stderr of 1"]


def test_an_environment_that_torch_reads_at_import_gets_new_interpreters(script):
    proc = spawn_ranks(2, [str(script), "ok"], {**os.environ, **IMPORT_ENV, "OMP_NUM_THREADS": "2"}, timeout=60)
    assert proc.returncode == 0 and proc.stdout.splitlines()[2] == "preloaded False"
    assert proc.args[0] == "spawn_ranks(2, fresh)"


@pytest.mark.parametrize("fresh", [False, True])
@pytest.mark.parametrize("how, status", [("exit", 3), ("raise", 1), ("kill", -9), ("exit_now", 4)])
def test_a_failing_rank_gives_its_status_and_stops_the_others(script, fresh, how, status):
    proc = spawn_ranks(2, [str(script), how], {**os.environ, **IMPORT_ENV}, timeout=50, fresh=fresh)
    assert proc.returncode == status
    assert proc.stderr.startswith("stderr of 0\nstderr of 1\n")  # rank 0 stopped; what each wrote is kept
    if how == "raise":
        assert "ValueError: a rank's error" in proc.stderr
    assert proc.args[1] == sys.executable
