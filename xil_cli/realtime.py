"""``xil eval --realtime`` and ``xil realtime-study`` flags (docs/realtime.md): a simulated clock on which latency costs
control periods, and the execution strategy (``clients.realtime``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from clients.realtime.base import AGGREGATORS, LATENCY_MODES, STRATEGIES, RealtimeOptions

# The study's latencies (ms): 200 ms is 4 control periods at 20 Hz.
LATENCIES_MS = (0, 50, 100, 200, 300, 400)


def add_realtime_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("real-time execution (docs/realtime.md)")
    g.add_argument(
        "--realtime",
        action="store_true",
        help="simulated clock: the environment advances one control period per action and "
        "does not wait for the server; the robot holds its pose while its queue is dry",
    )
    g.add_argument("--strategy", choices=STRATEGIES, default="sync", help="default sync")
    g.add_argument(
        "--inject-latency-ms",
        default="0",
        metavar="MS|uniform:LOW:HIGH|normal:MEAN:STD",
        help="latency added to each request (seeded by --latency-seed and the episode)",
    )
    g.add_argument(
        "--latency",
        choices=LATENCY_MODES,
        default="measured",
        help="measured: measured round trip + injected (default); injected: injected alone",
    )
    g.add_argument("--latency-seed", type=int, default=0)
    g.add_argument(
        "--async-threshold",
        type=float,
        default=0.5,
        help="async, bid: request when the queue <= this fraction of the chunk (default 0.5)",
    )
    g.add_argument(
        "--aggregator",
        choices=tuple(AGGREGATORS),
        default="weighted",
        help="async: how queued and new actions merge (weighted: 0.3 old + 0.7 new)",
    )
    g.add_argument(
        "--ensemble-m",
        type=float,
        default=0.01,
        help="ensemble: the i-th oldest prediction weighs exp(-m i) (default 0.01, as ACT)",
    )
    add_bid_rtc_flags(g)


def add_bid_rtc_flags(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The settings of ``bid`` and ``rtc`` (``xil eval --realtime`` and the study)."""
    g.add_argument("--bid-samples", type=int, default=4, help="bid: chunks sampled per request")
    g.add_argument(
        "--rtc-horizon",
        type=int,
        default=0,
        help="rtc: least actions executed per chunk (s; default half the chunk)",
    )
    g.add_argument("--rtc-method", choices=("guided", "hard"), default="guided")


def realtime_options(args: argparse.Namespace) -> RealtimeOptions | None:
    """The options of ``--realtime``; None without it (a strategy flag then is an error)."""
    if not args.realtime:
        if args.strategy != "sync" or args.inject_latency_ms != "0":
            raise ValueError("--strategy and --inject-latency-ms need --realtime")
        return None
    return RealtimeOptions(
        strategy=args.strategy,
        inject_latency_ms=args.inject_latency_ms,
        latency=args.latency,
        latency_seed=args.latency_seed,
        async_threshold=args.async_threshold,
        aggregator=args.aggregator,
        ensemble_m=args.ensemble_m,
        bid_samples=args.bid_samples,
        rtc_horizon=args.rtc_horizon,
        rtc_method=args.rtc_method,
    )


def add_study_flags(p: argparse.ArgumentParser) -> None:
    """`xil realtime-study`: where, which cells, how many episodes, which server."""
    p.add_argument("--out", type=Path, default=Path("results/realtime"), help="OUT.md, OUT/cells/")
    p.add_argument(
        "--strategies", default="", help="comma-separated (default: all the client supports)"
    )
    p.add_argument(
        "--latencies", default=",".join(map(str, LATENCIES_MS)), help="ms, comma-separated"
    )
    p.add_argument("--episodes", type=int, default=10, help="per cell (a rerun tops cells up)")
    p.add_argument("--seed-start", type=int, default=100_000)
    p.add_argument("--task", default="Lift", help="robosuite task (docs/tasks.md)")
    p.add_argument("--horizon", type=int, default=None, help="default: the task's horizon")
    p.add_argument("--server", default="", help="evaluate this server (default: spawn xil serve)")
    p.add_argument("--model", type=Path, default=Path("models/lift-state-beso"))
    p.add_argument("--model-name", default="", help="model to ask --server for")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument(
        "--deadline-ms",
        type=float,
        default=None,
        help="every cell's chunks with this latency budget instead of the default step count",
    )
    add_bid_rtc_flags(p)
    p.add_argument("--quiet", action="store_true")
