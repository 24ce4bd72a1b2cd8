"""Episodes as Ray tasks (``xil eval --ray [ADDRESS]``, docs/scaling.md): a
``concurrent.futures.Executor`` whose processes are Ray's workers, so the runner
(``clients.sim.runner._executor``) hands it what it hands its process pool: an initializer,
run once per worker process (its client and environment), and one ``_worker_episode`` call per
episode, each a Ray task of one CPU with its own stream. Results come back as futures
(``ObjectRef.future()``), and the runner orders them by episode, as with processes.

Without an address (``"local"``) it starts a Ray on this machine for the evaluation and stops
it after: ``num_cpus`` (``--workers``) CPUs, so that many episodes at once, no dashboard, and
nothing listening beyond loopback. Ray binds its gRPC servers (GCS, raylet, every worker) to
the node's IP address, and on Linux it takes the address of the route out of the machine even
when given ``_node_ip_address="127.0.0.1"`` (it replaces a loopback address by that one). The
switch that makes the node's address 127.0.0.1 is ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``,
read when ``ray`` is imported; it is set for that import and for the processes ``ray.init``
starts, and the node's address is checked once Ray runs. Usage statistics are off.

With an address (``HOST:PORT``, ``ray://HOST:PORT``, ``auto``) it joins that cluster, whose
CPUs bound how many episodes run at once. Every node needs this project (``clients``) and the
simulator installed, and ``--server`` must name addresses the nodes reach (127.0.0.1 on a
node is that node). A Ray already initialized in this process is used as it is and left
running.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import sys
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from contextlib import contextmanager
from typing import Any, ParamSpec, TypeVar

LOCAL = "local"
# What makes a local Ray loopback-only and quiet (see the module docstring).
LOCAL_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
# The object store holds only episode rows and the initializer's arguments: Ray's minimum.
OBJECT_STORE_BYTES = 80 * 2**20

P = ParamSpec("P")
T = TypeVar("T")


@contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise ValueError(
            "xil eval --ray needs Ray: pip install -e '.[ray]' (in .venv-libero: "
            "pip install ray==2.61.0)"
        ) from e
    return ray


def start_local(num_cpus: int) -> None:
    """``ray.init`` of a Ray on this machine with ``num_cpus`` CPUs, every process bound to
    loopback; refused (and stopped) if this process imported ``ray`` before, without the
    switch."""
    with _environment(LOCAL_ENV):
        ray = _ray()
        ray.init(
            address=LOCAL,
            num_cpus=max(1, num_cpus),
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            object_store_memory=OBJECT_STORE_BYTES,
            logging_level=logging.WARNING,
        )
    node = ray.util.get_node_ip_address()
    if not ipaddress.ip_address(node).is_loopback:
        ray.shutdown()
        raise RuntimeError(
            f"the local Ray's node address is {node}, not loopback: ray was imported before "
            f"with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER unset; set it to 0 in the environment"
        )


# The initializer key this worker process ran last (one per RayExecutor).
_READY: str | None = None


def _run(
    key: str,
    init: tuple[Callable[..., None], tuple[Any, ...]],
    fn: Callable[..., T],
    args: tuple[Any, ...],
    kwargs: dict[str, Any],
) -> T:
    """One task in a Ray worker: the executor's initializer first, once per process."""
    global _READY
    if key != _READY:
        initializer, initargs = init
        initializer(*initargs)
        _READY = key
    return fn(*args, **kwargs)


class RayExecutor(Executor):
    """``submit(fn, *args)`` runs ``fn`` as a Ray task of one CPU in a worker process that has
    run ``initializer(*initargs)``, as ``ProcessPoolExecutor(initializer=...)`` does."""

    def __init__(
        self,
        address: str,
        *,
        num_cpus: int,
        initializer: Callable[..., None],
        initargs: tuple[Any, ...],
    ) -> None:
        imported = sys.modules.get("ray")  # not imported here yet: see start_local
        self._started = not (imported is not None and imported.is_initialized())
        if self._started and address == LOCAL:
            start_local(num_cpus)
        elif self._started:
            _ray().init(address=address, logging_level=logging.WARNING)
        ray = _ray()
        self._ray = ray
        self._key = uuid.uuid4().hex
        self._init = ray.put((initializer, initargs))
        self._task = ray.remote(num_cpus=1)(_run)
        self._refs: list[Any] = []

    def submit(self, fn: Callable[P, T], /, *args: P.args, **kwargs: P.kwargs) -> Future[T]:
        ref = self._task.remote(self._key, self._init, fn, args, kwargs)
        self._refs.append(ref)
        future: Future[T] = ref.future()
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Cancel the tasks not yet done (an episode failed, or the caller stopped), and stop
        the Ray this executor started."""
        ray = self._ray
        if self._refs:
            _, pending = ray.wait(self._refs, num_returns=len(self._refs), timeout=0)
            for ref in pending:
                ray.cancel(ref)
            self._refs = []
        if self._started:
            ray.shutdown()
            self._started = False
