# Set-up and the entry points of the README: `make demo`, `make data` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL := osmesa

.PHONY: setup osmesa data demo test clean bench-policy

# MetaWorld renders offline through OSMesa (Debian package libosmesa6).
osmesa:
	@dpkg -s libosmesa6 >/dev/null 2>&1 || { \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		$$SUDO apt-get install -y -q libosmesa6 || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q libosmesa6; }; }

# The installer is uv (astral-sh/uv, from the registry): the same pins as pip in about 25 s instead of 3.5 min, most
# of CI's set-up. It does not read pip's configuration, so pip's find-links (the folder holding this machine's CPU
# build of torch) are handed on; if uv cannot install, pip does the same two steps.
FIND_LINKS = $(sort $(PIP_FIND_LINKS) $(shell python3 -m pip config get global.find-links 2>/dev/null))
UV_INSTALL = $(VENV)/bin/uv pip install --quiet --python $(PY) $(addprefix --find-links ,$(FIND_LINKS))
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	# torch first: the CPU build of 2.13.0 on this machine; the package's range then installs nothing more.
	{ $(PIP) install --quiet uv && $(UV_INSTALL) torch==2.13.0 && $(UV_INSTALL) -e '.[test]'; } || \
		{ $(PIP) install --quiet torch==2.13.0 && $(PIP) install --quiet -e '.[test]'; }
	touch $@

setup: osmesa $(VENV)/.installed

# The embedded toy data set (MetaWorld, tiny random encoders) that configs/stage1_toy.yaml reads.
data/toy/report.json: | setup
	$(PY) tools/build_metaworld.py --toy

data: data/toy/report.json

# The end-to-end demo on 2 gloo ranks, through the same launcher as a GPU run: Stage I (codec calibration,
# World-only warmup, Action pre-training), then Stage II from Stage I's newest checkpoint, then the curves.
# A finished demo is not redone (each stage resumes: rm -rf runs/demo to run it again from scratch).
DEMO := runs/demo
LAUNCH := $(VENV)/bin/accelerate launch --config_file configs/accelerate/cpu_gloo.yaml
demo: setup data
	$(LAUNCH) launch/stage1.py --config configs/stage1_toy.yaml run.dir=$(DEMO)/stage1
	$(LAUNCH) launch/stage2.py --config configs/stage2_toy.yaml run.dir=$(DEMO)/stage2 run.init_from=$(DEMO)/stage1
	$(PY) tools/plot_metrics.py $(DEMO)/stage1 $(DEMO)/stage2 --out $(DEMO)/curves.png

# The policy benchmark (issue 13; about 50 minutes on 2 cores): MetaWorld data set, Stage I + II of the CPU-scale
# model (configs/stage*_small.yaml) and of its no_affordance ablation, open- and closed-loop evaluation beside
# baselines; BENCH_OUT/report.json, BENCH_OUT/bench.png and a table. Rerunning resumes (rm -rf BENCH_OUT to redo).
# BENCH_ARGS passes options, e.g. BENCH_ARGS="--seed 1" for the second training seed.
BENCH_OUT ?= runs/bench-policy
BENCH_ARGS ?=
bench-policy: setup
	$(PY) tools/bench_policy.py --out $(BENCH_OUT) $(BENCH_ARGS)

# One pytest-xdist worker per core, each test file on one worker (its module fixtures, such as a reference run, are
# computed once); the suite's gloo ranks are single-threaded and leave a core partly idle while they start up.
test: setup
	$(PY) -m pytest -q -n auto --dist loadfile --durations=15

clean:
	rm -rf $(VENV) .pytest_cache
