"""``xil eval --ray [ADDRESS]`` (docs/scaling.md, "Distributed evaluation"): episodes as Ray
tasks give the report of local worker processes (the same episodes, seeds, successes, lengths
and request counts); a local Ray listens on loopback only; and a driver given a running
cluster's address runs its episodes there.

Ray is imported only through ``clients.sim.ray_workers`` (never at this module's top), because
what makes a local Ray loopback-only is read when ``ray`` is first imported."""

from __future__ import annotations

import importlib.util
import ipaddress
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from clients.sim.evaluate import EvalConfig, evaluate
from clients.sim.ray_workers import LOCAL_ENV, start_local
from tests.conftest import ROOT, SHIPPED_MODEL
from xil_cli.main import build_parser, main
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="Ray is not installed (pip install -e '.[ray]')"
)

MODEL = "shipped"
SEED, EPISODES = 100_020, 3  # the shipped model solves these in about 40 steps each
SUMMARY = ("episodes", "successes", "success_rate", "success_ci95")
SUMMARY_MORE = ("mean_episode_length", "mean_success_length", "requests")


@pytest.fixture(scope="module")
def target() -> Iterator[str]:
    server = PolicyServer({MODEL: load_engine(SHIPPED_MODEL)}, ServerConfig(port=0)).start()
    yield server.target
    server.stop()


@pytest.fixture(scope="module")
def local_workers(target: str) -> dict[str, Any]:
    """The report of two local worker processes: what every Ray run must match."""
    cfg = EvalConfig(server=target, model=MODEL, episodes=EPISODES, seed_start=SEED, workers=2)
    report = evaluate(cfg, progress=False)
    assert [e["seed"] for e in report["per_episode"]] == list(range(SEED, SEED + EPISODES))
    assert report["successes"] >= 1  # so "the same successes" compares something
    return report


def _argv(target: str, report: Path, *more: str) -> list[str]:
    return [
        "eval",
        "--server",
        target,
        "--model-name",
        MODEL,
        "--episodes",
        str(EPISODES),
        "--seed-start",
        str(SEED),
        "--report",
        str(report),
        "--quiet",
        *more,
    ]


def _same_report(report: dict[str, Any], expected: dict[str, Any]) -> None:
    assert report["per_episode"] == expected["per_episode"]
    for key in SUMMARY + SUMMARY_MORE:
        assert report[key] == expected[key], key


def test_ray_flag_takes_an_optional_address() -> None:
    parse = build_parser().parse_args
    assert parse(["eval"]).ray is None
    assert parse(["eval", "--ray", "--workers", "2"]).ray == "local"
    assert parse(["eval", "--ray", "10.0.0.7:6379"]).ray == "10.0.0.7:6379"


def test_ray_tasks_give_the_report_of_local_workers(
    target: str, local_workers: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "ray.json"
    assert main(_argv(target, out, "--ray", "--workers", "2")) == 0
    report = json.loads(out.read_text())
    _same_report(report, local_workers)
    assert report["config"]["ray"] == "local" and report["config"]["workers"] == 2
    assert not sys.modules["ray"].is_initialized()  # the Ray it started is stopped


def _listening_inodes() -> dict[str, ipaddress.IPv4Address | ipaddress.IPv6Address]:
    """Every listening TCP socket of this network namespace: inode -> local address."""
    out: dict[str, ipaddress.IPv4Address | ipaddress.IPv6Address] = {}
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # TCP_LISTEN
                continue
            raw = bytes.fromhex(fields[1].split(":")[0])
            # the kernel prints each 32-bit word of the address in host (little-endian) order
            packed = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            out[fields[9]] = ipaddress.ip_address(packed)
    return out


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            pid, rest = stat.read_text().split(" (", 1)
        except OSError:
            continue
        children.setdefault(int(rest.rsplit(") ", 1)[1].split()[1]), []).append(int(pid))
    found, todo = {root}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _sockets_of(pids: set[int]) -> dict[str, int]:
    """socket inode -> the pid holding it, for ``pids``."""
    owned: dict[str, int] = {}
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    owned[link[8:-1]] = pid
        except OSError:  # a process that ended meanwhile
            continue
    return owned


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def test_local_ray_listens_on_loopback_only_and_takes_drivers(
    target: str, local_workers: dict[str, Any], tmp_path: Path
) -> None:
    before = set(_listening_inodes())
    start_local(2)
    ray = sys.modules["ray"]
    try:
        listening = _listening_inodes()
        owners = _sockets_of(_descendants(os.getpid()))
        ours = {i: a for i, a in listening.items() if i in owners and i not in before}
        names = {_comm(owners[i]) for i in ours}
        assert {"gcs_server", "raylet"} <= names, names  # the check sees Ray's servers
        for inode, address in ours.items():
            host = getattr(address, "ipv4_mapped", None) or address
            assert host.is_loopback, f"{_comm(owners[inode])} listens on {address}"

        # A second driver given this cluster's address runs its episodes on it. The node is
        # 127.0.0.1, so the driver must take loopback for its own node's address too, or it
        # waits for a raylet on the machine's other address.
        out = tmp_path / "cluster.json"
        gcs = ray.get_runtime_context().gcs_address
        done = subprocess.run(
            [sys.executable, "-m", "xil_cli", *_argv(target, out, "--ray", gcs)],
            cwd=ROOT,
            env={**os.environ, **LOCAL_ENV},
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        _same_report(json.loads(out.read_text()), local_workers)
        assert ray.is_initialized()  # a driver that joined a cluster leaves it running
    finally:
        ray.shutdown()
