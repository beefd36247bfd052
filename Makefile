# Set-up and the entry points of the README: `make demo`, `make data` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL := osmesa

.PHONY: setup osmesa data demo test clean

# MetaWorld renders offline through OSMesa (Debian package libosmesa6).
osmesa:
	@dpkg -s libosmesa6 >/dev/null 2>&1 || { \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		$$SUDO apt-get install -y -q libosmesa6 || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q libosmesa6; }; }

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first: the CPU build of 2.13.0 on this machine; the package's range then installs nothing more.
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[test]'
	touch $@

setup: osmesa $(VENV)/.installed

# The embedded toy data set (MetaWorld, tiny random encoders) that configs/stage1_toy.yaml reads.
data/toy/report.json: | setup
	$(PY) tools/build_metaworld.py --toy

data: data/toy/report.json

# Stage I of the toy model on 2 gloo ranks, through the same launcher as a GPU run.
demo: setup data
	$(VENV)/bin/accelerate launch --config_file configs/accelerate/cpu_gloo.yaml \
		launch/stage1.py --config configs/stage1_toy.yaml run.dir=runs/demo run.resume=never

test: setup
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
