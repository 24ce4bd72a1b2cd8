"""Container health check: exit 0 when the standard gRPC health service says SERVING.

Used by the Dockerfile's HEALTHCHECK (inside the container, needs only grpcio and
grpcio-health-checking) and by scripts/build_images.sh from the host (``--wait``).

    python healthcheck.py                          # 127.0.0.1:$XIL_PORT (default 50051)
    python healthcheck.py --address host:port --wait 120
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(address: str, service: str, timeout_s: float) -> str:
    """The serving status name, or the gRPC error code name when the call fails."""
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
        except grpc.RpcError as err:
            return err.code().name
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    port = os.environ.get("XIL_PORT", "50051")
    parser.add_argument("--address", default=f"127.0.0.1:{port}")
    parser.add_argument("--service", default="", help="health service name ('' = the server)")
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds per check")
    parser.add_argument("--wait", type=float, default=0.0, help="retry for this many seconds")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)

    deadline = time.monotonic() + args.wait
    while True:
        status = check(args.address, args.service, args.timeout)
        if status == "SERVING" or time.monotonic() >= deadline:
            break
        time.sleep(1.0)
    if not args.quiet:
        print(f"health {args.address}: {status}", file=sys.stderr)
    return 0 if status == "SERVING" else 1


if __name__ == "__main__":
    sys.exit(main())
