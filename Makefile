# Set-up and the two entry points of the README: `make demo` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

.PHONY: setup demo test clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first: the CPU build of 2.13.0 on this machine; the package's range then installs nothing more.
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[test]'
	touch $@

setup: $(VENV)/.installed

# Stage I of the toy model on 2 gloo ranks, through the same launcher as a GPU run.
demo: setup
	$(VENV)/bin/accelerate launch --config_file configs/accelerate/cpu_gloo.yaml \
		launch/stage1.py --config configs/stage1_toy.yaml run.dir=runs/demo run.resume=never

test: setup
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
