# The two commands a newcomer runs: `make demo` and `make test`. Both install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PORT ?= 50051
EPISODES ?= 20

.PHONY: install libero peers demo libero-demo test test-deploy lint pytest proto bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[serve,train,sim,onnx,language,video,ray,dev]'
	touch $@

install: $(STAMP)

# The LIBERO environment: robosuite 1.4.0 (LIBERO's) cannot live beside the main venv's 1.5.2,
# so the LIBERO client runs in its own venv and talks to `xil serve` over gRPC. Every version
# is pinned in clients/libero/requirements.txt; the .pth puts this checkout (clients/, xil/) on
# its path without installing the project's server side there.
LIBERO_VENV ?= .venv-libero
LIBERO_STAMP := $(LIBERO_VENV)/.installed

$(LIBERO_STAMP): clients/libero/requirements.txt
	$(PYTHON) -m venv $(LIBERO_VENV)
	$(LIBERO_VENV)/bin/python -m pip install -q -r clients/libero/requirements.txt
	$(LIBERO_VENV)/bin/python -c "import site; print('$(CURDIR)', file=open(site.getsitepackages()[0] + '/xil-checkout.pth', 'w'))"
	touch $@

libero: $(LIBERO_STAMP)

# Other projects' real clients (openpi-client, tritonclient) in their own venv, with no code of
# this project on their path: the tests drive `xil serve` with them exactly as their users do.
PEERS_VENV ?= .venv-peers
PEERS_STAMP := $(PEERS_VENV)/.installed

$(PEERS_STAMP): clients/peers/requirements.txt
	$(PYTHON) -m venv $(PEERS_VENV)
	$(PEERS_VENV)/bin/python -m pip install -q -r clients/peers/requirements.txt
	touch $@

peers: $(PEERS_STAMP)

demo: install
	$(PY) scripts/demo.py --port $(PORT) --episodes $(EPISODES)

# The shipped LIBERO-Object model on the official init states (all 50 per task: about 27 min
# with 2 workers; INIT_STATES=0-4 for a 3-minute look). The LIBERO-Spatial one:
# MODEL=models/libero-spatial-state-beso SUITE=libero_spatial.
INIT_STATES ?= 0-49
MODEL ?= models/libero-object-state-beso
SUITE ?= libero_object
libero-demo: install libero
	$(PY) scripts/demo.py --port $(PORT) --model $(MODEL) \
		--suite $(SUITE) --init-states $(INIT_STATES) --workers 2

test: lint pytest

# The LIBERO tests need .venv-libero, the openpi-client and tritonclient ones .venv-peers. Where
# one cannot be built (no registry) its tests skip, with the reason in pytest's summary, and the
# rest still runs. Under CI=true (.ci/run) a failed build fails the run, and a test whose
# environment is missing fails instead of skipping (tests/conftest.py, require_env).
# $(call side_env,TARGET,TESTS): make TARGET, else say that TESTS skip (or, under CI, fail).
side_env = $(MAKE) $(1) || if [ "$(CI)" = true ]; then \
	echo "make $(1) failed, and CI=true: $(2) may not be skipped" >&2; exit 1; \
	else echo "make $(1) failed: $(2) will be skipped"; fi

pytest: install
	$(call side_env,libero,the LIBERO tests)
	$(call side_env,peers,the openpi-client and tritonclient tests)
	$(PY) -m pytest -q

# deploy/ played with podman (docs/scaling.md): builds the slim server and sim worker
# images (scripts/build_images.sh installs podman from Debian and debootstraps a base image:
# a few minutes the first time), then the tests marked `deploy` (kube play, compose).
test-deploy: install
	$(call side_env,peers,the tritonclient check of the played pods)
	TARGETS="slim sim" SKIP_TESTS=1 scripts/build_images.sh | tail -n 1
	$(PY) -m pytest -q -m deploy tests/test_deploy.py

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy xil xil_server xil_cli clients training scripts benchmarks

proto: install
	$(PY) scripts/gen_proto.py

# The benchmarks that alternate other projects' servers and clients with ours (benchmarks.doors,
# benchmarks.peers) need them in this venv: the bench extra.
BENCH_STAMP := $(VENV)/.bench-installed

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[bench]'
	touch $@

bench: $(BENCH_STAMP)
	$(PY) -m benchmarks.serve_overhead
	$(PY) -m benchmarks.runtimes
	$(PY) -m benchmarks.batching
	$(PY) -m benchmarks.load
	$(PY) -m benchmarks.steps
	$(PY) -m benchmarks.render
	$(PY) -m benchmarks.doors
	$(PY) -m benchmarks.rtc
	$(PY) -m benchmarks.peers
	$(PY) -m benchmarks.backbones
	$(PY) -m benchmarks.train_scaling
	$(PY) -m benchmarks.eval_scaling
	$(PY) -m benchmarks.fleet
	$(PY) -m benchmarks.images
	$(PY) -m benchmarks.deadline

clean:
	rm -rf $(VENV) $(LIBERO_VENV) $(PEERS_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
