# One policy server and K simulator workers that evaluate it (the Compose specification;
# `docker compose` or `podman-compose`). Images: scripts/build_images.sh with
# TARGETS="slim sim" (docs/containers.md). From the repository root:
#
#   podman-compose -f deploy/compose.yaml up --abort-on-container-exit --exit-code-from sim-1
#   docker compose -f deploy/compose.yaml up --abort-on-container-exit --exit-code-from sim-1
#
# Each worker runs its own seeds (--seed-start) and writes its report to $XIL_REPORTS
# (default deploy/reports/); more workers: copy a sim-N entry with the next seed range.
# The workers' clients wait for the server to answer (gRPC wait_for_ready), so they need
# no health condition; the server's image has a HEALTHCHECK of its own.
name: xil

x-sim-worker: &sim-worker
  image: localhost/xil-server:sim
  depends_on: [policy]
  volumes:
    - "${XIL_REPORTS:-./reports}:/reports"
  # $$ is a literal $ for the worker's shell (WORKER, SEED_START); ${XIL_EPISODES} is Compose's.
  command:
    - sh
    - -c
    - >-
      exec xil eval --server policy:50051 --task Lift --episodes ${XIL_EPISODES:-10}
      --seed-start "$$SEED_START" --report "/reports/$$WORKER.json" --quiet

services:
  policy:
    image: localhost/xil-server:slim
    # The image's own command: `xil serve --host 0.0.0.0 --port $XIL_PORT --model $XIL_MODEL`
    # (the baked-in ONNX export of the shipped Lift model). Another model: mount it and set
    # XIL_MODEL, e.g. volumes: ["../models-onnx/mine:/models/mine:ro"], XIL_MODEL=/models/mine.
    environment:
      XIL_PORT: "50051"
    ports:
      - "${XIL_PUBLISH:-127.0.0.1:50051}:50051"

  sim-0:
    <<: *sim-worker
    environment: {WORKER: sim-0, SEED_START: "100000"}

  sim-1:
    <<: *sim-worker
    environment: {WORKER: sim-1, SEED_START: "200000"}
