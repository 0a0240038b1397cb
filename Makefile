# Two commands do all the set-up: `make demo` and `make test` (see README.md).
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.dvlo-installed
# Keep test runs reproducible on the 2-core reference machine.
export OMP_NUM_THREADS ?= 2

.PHONY: demo test test-slow install clean

$(PY):
	python3 -m venv $(VENV)

# Install torch first only when the venv has none, so a GPU user's CUDA build is never replaced.
# On the reference machine `pip install torch==2.13.0` takes the CPU wheel from local disk.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dvlo demo

test: $(STAMP)
	$(PY) -m pytest

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
