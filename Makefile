# The two commands a newcomer runs: `make demo` and `make test`. Both install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PORT ?= 50051
EPISODES ?= 20

.PHONY: install demo test lint pytest proto bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[serve,train,sim,onnx,language,dev]'
	touch $@

install: $(STAMP)

demo: install
	$(PY) scripts/demo.py --port $(PORT) --episodes $(EPISODES)

test: lint pytest

pytest: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy xil xil_server xil_cli clients training scripts benchmarks

proto: install
	$(PY) scripts/gen_proto.py

bench: install
	$(PY) -m benchmarks.serve_overhead
	$(PY) -m benchmarks.runtimes
	$(PY) -m benchmarks.batching
	$(PY) -m benchmarks.load
	$(PY) -m benchmarks.steps
	$(PY) -m benchmarks.render

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
