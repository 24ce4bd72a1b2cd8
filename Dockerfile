# X-IL policy server images. Three targets:
#   slim   onnxruntime, no torch: serves an exported ONNX model directory (`xil export`)
#   torch  torch 2.13.0 (CPU): serves checkpoints (model.safetensors) directly
#   sim    a simulator worker: robosuite 1.5.2 + MuJoCo, no torch, runs `xil eval` against a
#          server (deploy/compose.yaml)
#
#   xil export --model models/lift-state-beso --out models/lift-state-beso-onnx   # slim only
#   docker build --build-arg BASE=python:3.11-slim --target slim  -t xil-server:slim  .
#   docker build --build-arg BASE=python:3.11-slim --target torch -t xil-server:torch .
#   docker run --rm -p 50051:50051 xil-server:slim
#
# BASE is any image with python3.11 and its venv module (python:3.11-slim, or the Debian
# image scripts/build_images.sh makes with debootstrap where registries cannot be reached).
# Build and runtime stages share BASE, so the venv built in one runs in the other.
ARG BASE=python:3.11-slim

# ---------------------------------------------------------------- build stages (discarded)
# The project's own sources (models are copied per target), copied last in each build stage
# so that a source change reinstalls only the project, not its dependencies.
FROM scratch AS sources
LABEL xil-server.stage=build
COPY pyproject.toml README.md /src/
COPY xil /src/xil
COPY xil_server /src/xil_server
COPY xil_cli /src/xil_cli
COPY clients /src/clients
COPY training /src/training

FROM ${BASE} AS build-base
LABEL xil-server.stage=build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CONFIG_FILE=/tmp/pip/pip.conf \
    PYTHONDONTWRITEBYTECODE=1
# Build-only pip settings (empty by default; see scripts/container/pip/pip.conf).
COPY scripts/container/pip/ /tmp/pip/
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# The build requirements, the base dependencies and one extra's, read from pyproject.toml:
# /tmp/requirements-<extra>.txt for the `serve-onnx` (slim), `serve` (torch) and `sim` extras.
COPY pyproject.toml /tmp/pyproject.toml
RUN for extra in serve-onnx serve sim; do python -c "import sys, tomllib; \
p = tomllib.load(open('/tmp/pyproject.toml', 'rb')); \
print('\n'.join(p['build-system']['requires'] + p['project']['dependencies'] \
+ p['project']['optional-dependencies'][sys.argv[1]]))" "$extra" \
    > "/tmp/requirements-$extra.txt"; done

FROM build-base AS slim-build
LABEL xil-server.stage=slim-build
# The `serve-onnx` extra: onnxruntime only (the `onnx` package is needed to export, not to serve).
RUN pip install -r /tmp/requirements-serve-onnx.txt
COPY --from=sources /src /src
RUN pip install --no-deps --no-build-isolation /src \
 && pip uninstall -y pip setuptools \
 && rm -rf /opt/venv/share

FROM build-base AS torch-build
LABEL xil-server.stage=torch-build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# A wheel in scripts/container/wheels/ wins (scripts/build_images.sh puts the host's CPU
# wheel there); otherwise the CPU build from TORCH_INDEX_URL, never PyPI's CUDA build.
COPY scripts/container/wheels/ /tmp/wheels/
RUN set -e; \
    whl="$(ls /tmp/wheels/torch-"${TORCH_VERSION}"*.whl 2>/dev/null | head -n 1)"; \
    if [ -n "$whl" ]; then pip install "$whl"; \
    else pip install --extra-index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}+cpu"; fi
# Serving needs none of torch's C++ headers, C++ unit-test binaries or CMake files
# (C++ extensions and torch.compile would). --build-arg TORCH_TRIM=0 keeps them.
ARG TORCH_TRIM=1
RUN if [ "${TORCH_TRIM}" = 1 ]; then \
        t="$(python -c 'import pathlib, torch; print(pathlib.Path(torch.__file__).parent)')" \
     && rm -rf "$t/include" "$t/test" "$t/share/cmake" "$t"/bin/*Test "$t"/bin/test_*; fi
RUN pip install -r /tmp/requirements-serve.txt
COPY --from=sources /src /src
RUN pip install --no-deps --no-build-isolation /src \
 && rm -rf /opt/venv/share

FROM build-base AS sim-build
LABEL xil-server.stage=sim-build
# robosuite's keyboard device needs pynput, whose evdev has no wheel: a compiler in this
# discarded stage only.
RUN apt-get update -q \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
        gcc libc6-dev linux-libc-dev python3.11-dev \
 && rm -rf /var/lib/apt/lists/*
RUN pip install -r /tmp/requirements-sim.txt
COPY --from=sources /src /src
RUN pip install --no-deps --no-build-isolation /src \
 && pip uninstall -y pip setuptools \
 && rm -rf /opt/venv/share

# ---------------------------------------------------------------- runtime stages
FROM ${BASE} AS runtime-base
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /models \
        --shell /usr/sbin/nologin xil \
 && mkdir -p /models /opt/xil
COPY scripts/container/healthcheck.py /opt/xil/healthcheck.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    XIL_PORT=50051
EXPOSE 50051
# The standard gRPC health service (grpc.health.v1.Health/Check) must answer SERVING.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/opt/xil/healthcheck.py", "--quiet"]
# Serves XIL_MODEL (the baked-in model unless overridden) on 0.0.0.0:XIL_PORT. A model
# mounted over /models/<name> (-v DIR:/models/<name>:ro) replaces the baked-in one; one
# mounted elsewhere is chosen with -e XIL_MODEL=/models/other. Files must be readable by
# uid 10001 (or run with --user).
CMD ["sh", "-c", "exec xil serve --host 0.0.0.0 --port \"$XIL_PORT\" --model \"$XIL_MODEL\""]

FROM runtime-base AS slim
ARG MODEL=models/lift-state-beso-onnx
ARG MODEL_NAME=lift-state-beso-onnx
COPY --from=slim-build /opt/venv /opt/venv
# The build fails if torch sneaks in through a dependency.
RUN if python -c "import torch" 2>/dev/null; then \
        echo "error: torch is importable in the slim image" >&2; exit 1; fi
COPY --chown=xil:xil ${MODEL} /models/${MODEL_NAME}
ENV XIL_MODEL=/models/${MODEL_NAME}
# Load the baked-in model once (no torch) so a broken export fails the build, not the pod.
RUN python -c "import os, pathlib; from xil_server.runtime.engine import load_engine; \
e = load_engine(pathlib.Path(os.environ['XIL_MODEL'])); print('loaded', e.meta.name)"
USER xil

FROM runtime-base AS torch
ARG MODEL=models/lift-state-beso
ARG MODEL_NAME=lift-state-beso
COPY --from=torch-build /opt/venv /opt/venv
COPY --chown=xil:xil ${MODEL} /models/${MODEL_NAME}
ENV XIL_MODEL=/models/${MODEL_NAME}
RUN python -c "import os, pathlib; from xil_server.runtime.engine import load_engine; \
e = load_engine(pathlib.Path(os.environ['XIL_MODEL'])); print('loaded', e.meta.name)"
USER xil

FROM runtime-base AS sim
# robosuite renders offscreen with EGL (it sets MUJOCO_GL=egl itself): Mesa's software
# rasteriser, as on the CI machines (.ci/run); its opencv-python needs GLib's libgthread.
RUN apt-get update -q \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libopengl0 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=sim-build /opt/venv /opt/venv
# The build fails if torch sneaks in through a dependency: a worker only talks to a server.
RUN if python -c "import torch" 2>/dev/null; then \
        echo "error: torch is importable in the sim image" >&2; exit 1; fi \
 && python -c "import robosuite, clients.sim.env; print('robosuite', robosuite.__version__)"
HEALTHCHECK NONE
# robosuite's numba functions cache their compilations, which the xil user cannot write
# beside the package.
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
USER xil
WORKDIR /tmp
# A worker is told what to evaluate: `xil eval --server HOST:PORT ...` (deploy/compose.yaml).
CMD ["xil", "eval", "--help"]
