# Set-up and the entry points of the README: `make demo`, `make data`, `make test` and `make test-fast`.
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL := osmesa

.PHONY: setup osmesa data demo test test-fast clean bench-policy

# MetaWorld renders offline through OSMesa (Debian package libosmesa6).
osmesa:
	@dpkg -s libosmesa6 >/dev/null 2>&1 || { \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		$$SUDO apt-get install -y -q libosmesa6 || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q libosmesa6; }; }

# The installer is uv (astral-sh/uv, from the registry): the same pins as pip in about 25 s, where pip's set-up took
# 3.5 min. It does not read pip's configuration, so pip's find-links (the folder holding this machine's CPU build
# of torch) are handed on; if uv cannot install, pip does the same two steps.
FIND_LINKS = $(sort $(PIP_FIND_LINKS) $(shell python3 -m pip config get global.find-links 2>/dev/null))
UV_INSTALL = $(VENV)/bin/uv pip install --quiet --python $(PY) $(addprefix --find-links ,$(FIND_LINKS))
# uv does not compile bytecode (pip compiles every file: most of its 3.5 min here), and this machine sets
# PYTHONDONTWRITEBYTECODE, so every process would compile its imports again (import torch: 17 s of CPU instead of
# 6). One import of what the project uses, with writing allowed, leaves their bytecode in .venv for every later
# process (about 25 s; compiling everything, uv's --compile-bytecode, made the set-up 4 min again).
WARM_IMPORTS := torch torch.distributed.checkpoint torch.distributed.fsdp torch._dynamo torch._inductor.compile_fx \
	diffusers.models.autoencoders.autoencoder_kl_wan diffusers.models.transformers.transformer_wan \
	transformers.models.umt5.modeling_umt5 metaworld mujoco deepspeed webdataset wandb accelerate safetensors.torch \
	omegaconf msgpack websockets pyarrow av matplotlib.pyplot PIL.Image fsspec braceexpand tqdm pytest xdist
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	# torch first: the CPU build of 2.13.0 on this machine; the package's range then installs nothing more.
	{ $(PIP) install --quiet uv && $(UV_INSTALL) torch==2.13.0 && $(UV_INSTALL) -e '.[test]'; } || \
		{ $(PIP) install --quiet torch==2.13.0 && $(PIP) install --quiet -e '.[test]'; }
	env -u PYTHONDONTWRITEBYTECODE $(PY) -c 'import importlib, sys; [importlib.import_module(m) for m in sys.argv[1:]]' \
		$(WARM_IMPORTS)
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

# The policy benchmark (issue 29; docs/benchmarks.md, "Policy benchmark"): MetaWorld data set, Stage I + II of the
# CPU-scale model (configs/stage*_small.yaml) and of its three ablations of the paper's human x affordance table,
# open- and closed-loop evaluation on dev beside baselines; BENCH_OUT/report.json, BENCH_OUT/bench.png and a table.
# Rerunning resumes (rm -rf BENCH_OUT to redo).
# BENCH_ARGS passes options, e.g. BENCH_ARGS="--seed 1" for the second training seed.
BENCH_OUT ?= runs/bench-policy
BENCH_ARGS ?=
bench-policy: setup
	$(PY) tools/bench_policy.py --out $(BENCH_OUT) $(BENCH_ARGS)

# One pytest-xdist worker per core, each test file on one worker (its module fixtures, such as a reference run, are
# computed once); the suite's gloo ranks are single-threaded and leave a core partly idle while they start up.
# `make test` is every test, the slow ones included (CI runs it: .ci/run); `make test-fast` leaves out the tests
# marked slow (the runs on real gloo ranks and the end-to-end benchmark, listed in docs/tests.md).
# --no-loadscope-reorder: the files go out heaviest first (tests/conftest.py HEAVY_FIRST), not most tests first.
PYTEST := $(PY) -m pytest -q -n auto --dist loadfile --no-loadscope-reorder --durations=15
test: setup
	$(PYTEST)

test-fast: setup
	$(PYTEST) -m "not slow"

clean:
	rm -rf $(VENV) .pytest_cache
