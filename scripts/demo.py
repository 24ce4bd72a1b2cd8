"""`make demo` / `make libero-demo`: serve a shipped model, evaluate it, print the result.

Starts ``xil serve`` as a subprocess on loopback, evaluates against it, stops the server.
``make demo``: the shipped Lift model (no --model: the server's default) in robosuite, on
seeds disjoint from the training demonstrations. ``make libero-demo``: the shipped
LIBERO-Object model on the suite's official init states, through ``xil eval --suite``, which
runs the LIBERO client in ``.venv-libero`` (robosuite 1.4.0 cannot share this venv).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

from xil_server.serving.process import spawn_server


def lift(target: str, episodes: int, seed_start: int) -> int:
    from clients.sim.evaluate import EvalConfig, evaluate, print_summary

    print(
        f"demo: evaluating the shipped model on {episodes} Lift episodes "
        f"(seeds from {seed_start}, disjoint from the training demos 0-299)"
    )
    report = evaluate(EvalConfig(server=target, episodes=episodes, seed_start=seed_start))
    print_summary(report)
    print(f"demo: success rate {100 * report['success_rate']:.1f} %")
    return 0


def libero(target: str, suite: str, init_states: str, workers: int) -> int:
    print(f"demo: evaluating the served model on {suite}, official init states {init_states}")
    command = [sys.executable, "-m", "xil_cli", "eval", "--suite", suite, "--server", target]
    command += ["--init-states", init_states, "--workers", str(workers)]
    return subprocess.run(command, check=False).returncode


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, default=50051)
    parser.add_argument("--model", default=None, help="model directory (default: the shipped)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed-start", type=int, default=100_000)
    parser.add_argument("--suite", default=None, help="a LIBERO suite instead of Lift")
    parser.add_argument("--init-states", default="0-49")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    flags = ["--port", str(args.port)] + (["--model", args.model] if args.model else [])
    try:
        server, target = spawn_server(flags, timeout_s=60)
    except RuntimeError as err:
        print(f"demo: {err}", file=sys.stderr)
        return 1
    try:
        if args.suite:
            return libero(target, args.suite, args.init_states, args.workers)
        return lift(target, args.episodes, args.seed_start)
    finally:
        server.terminate()
        server.wait(timeout=30)


if __name__ == "__main__":
    raise SystemExit(main())
