"""openpi's websocket protocol (``openpi-client``'s ``WebsocketClientPolicy``) beside gRPC.

The protocol, as openpi-client 0.1.2 speaks it: a plain WebSocket, no compression. On connect
the server sends one binary msgpack frame of metadata (here: the model's PolicyInfo as a map,
the key map in use and the request keys). Then every binary frame from the client is one
observation map, and the reply is a msgpack map with ``"actions"`` (H, D) float32,
``"denoising_steps"``, ``"server_timing": {"infer_ms"}`` and ``"policy_timing": {"infer_ms"}``.
``ActionChunkBroker`` slices every ndarray in a reply along axis 0, so ``actions`` is the
only array in it. Arrays travel in openpi's msgpack layout (:mod:`xil.msgpack_arrays`). A
refusal is a text frame ``"CODE: message"`` (the gRPC status and message ``Predict`` would
give) followed by close code 1011, openpi's own way; other connections are unaffected.

Every request goes through :meth:`InferenceCore.infer` on a bounded thread pool, off the
event loop: the batchers, limits, drain and metrics are the ones gRPC uses.

Observations (``docs/wire.md``): the model's own keys, or openpi names through the configured
key map (each names one model key), each an array or, for a uint8 camera frame, a JPEG or
PNG file in an ``__image__`` map (:mod:`xil.msgpack_arrays`); ``prompt`` is the instruction,
``denoising_steps`` or ``deadline_ms`` (a latency budget, :mod:`xil_server.serving.budget`) and
``seed`` the options, ``reset`` clears the connection's history. With an observation history
T > 1 a message holds either whole windows (T, *frame), as ``Predict`` takes them, or one
frame per key, which joins the connection's last T frames (the first repeated until there
are T, as a StreamActions session does).

Hostile clients (docs/operations.md, "Security model"): the server's TLS certificate and
client-CA policy (``wss://``), tokens, and browser ``Origin`` headers refused unless listed
(cross-site websocket hijacking); a message larger than the gRPC request limit is never read
(websockets closes with 1009, naming both sizes); a cap on open connections (HTTP 503 at the
handshake) and on TCP connections still in their handshake (closed at once); the first
observation within the server's ``first_message_s``, later ones within the idle timeout, and
an optional maximum lifetime; text frames, undecodable msgpack and msgpack declaring more
objects than any served model's request holds refused.
"""

from __future__ import annotations

import asyncio
import http
import logging
import ssl
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent import futures
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response
from websockets.protocol import State
from websockets.typing import Origin

from xil import images, msgpack_arrays
from xil.tensors import TensorError, TensorTooLarge
from xil_server.serving.auth import accepted
from xil_server.serving.budget import Steps, either
from xil_server.serving.calls import RateLimitedLog
from xil_server.serving.config import OPENPI_REQUEST_KEYS, ConfigError, OpenpiConfig
from xil_server.serving.core import Caller, InferenceCore, ModelHandle
from xil_server.serving.sessions import Session
from xil_server.serving.validation import (
    MAX_ECHO_ITEMS,
    RequestError,
    decode_frame,
    echo,
    invalid,
)

log = logging.getLogger("xil.serve.openpi")
METHOD = "openpi"  # the method label of this door's requests in the metrics
HEALTH_PATH = "/healthz"
CLOSE_TIMEOUT_S = 2.0  # a client that never answers our close frame holds nothing longer
MAX_SEED = 2**64 - 1  # RequestOptions.seed is a uint64
ANNOUNCEMENT = "xil serve: openpi websocket door on "  # + the URL, before the ready file


def announced_url(lines: Iterable[str]) -> str:
    """The door's ``ws://`` URL from ``xil serve --openpi-port``'s standard output (e.g. a
    spawned server's pipe, read once the server is ready: the line is already there)."""
    for line in lines:
        if line.startswith(ANNOUNCEMENT):
            return line[len(ANNOUNCEMENT) :].strip()
    raise RuntimeError("xil serve announced no openpi door (was --openpi-port given?)")


@dataclass(frozen=True)
class OpenpiRequest:
    """One decoded observation message: model keys -> arrays as sent, and the options."""

    observations: dict[str, np.ndarray]
    instruction: str
    steps: Steps
    seed: int | None
    reset: bool


def _path(target: str) -> str:
    """The path of a request target (without its query): ``/`` or ``/<model>``."""
    return target.split("?", 1)[0]


def key_map_for(key_map: Mapping[str, str], names: tuple[str, ...]) -> dict[str, str]:
    """The entries of ``key_map`` that name one of the model's observation keys."""
    return {openpi: ours for openpi, ours in key_map.items() if ours in names}


def policy_metadata(handle: ModelHandle, key_map: Mapping[str, str]) -> dict[str, Any]:
    """The metadata frame: PolicyInfo as a map, plus how to name things in a request."""
    info = handle.info
    return {
        "model": info.model,
        "version": info.version,
        "observations": [
            {"name": o.name, "dtype": o.dtype, "shape": list(o.shape)} for o in info.observations
        ],
        "action_dim": info.action_dim,
        "chunk_length": info.chunk_length,
        "obs_history": info.obs_history,
        "control_rate_hz": info.control_rate_hz,
        "min_denoising_steps": info.min_denoising_steps,
        "max_denoising_steps": info.max_denoising_steps,
        "default_denoising_steps": info.default_denoising_steps,
        "components": dict(info.components),
        "runtime": info.runtime,
        "action_low": info.action_low,
        "action_high": info.action_high,
        "metadata": dict(info.metadata),
        "key_map": dict(key_map),
        "request_keys": list(OPENPI_REQUEST_KEYS),
    }


def _integer(value: Any, key: str, low: int, high: int) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise invalid(f"{key!r} is a {type(value).__name__}, expected an integer")
    if not low <= int(value) <= high:
        raise invalid(f"{key!r} = {int(value)} is outside {low}..{high}")
    return int(value)


def _options(message: dict[Any, Any]) -> tuple[str, Steps, int | None, bool]:
    """``prompt``, ``denoising_steps`` or ``deadline_ms``, ``seed`` and ``reset`` of one
    message (checked)."""
    prompt = message.get("prompt", "")
    if not isinstance(prompt, str):
        raise invalid(f"'prompt' is a {type(prompt).__name__}, expected a string (the instruction)")
    steps = message.get("denoising_steps")
    if steps is not None:  # its range is the model's: checked where Predict checks it
        steps = _integer(steps, "denoising_steps", -(2**63), 2**63 - 1)
    deadline_ms = message.get("deadline_ms")
    if deadline_ms is not None and (
        isinstance(deadline_ms, bool) or not isinstance(deadline_ms, int | float | np.number)
    ):
        raise invalid(
            f"'deadline_ms' is a {type(deadline_ms).__name__}, expected a number (milliseconds)"
        )
    asked = either(steps, None if deadline_ms is None else float(deadline_ms), "the message")
    seed = message.get("seed")
    if seed is not None:
        seed = _integer(seed, "seed", 0, MAX_SEED)
    reset = message.get("reset", False)
    if not isinstance(reset, bool | np.bool_):
        raise invalid(f"'reset' is a {type(reset).__name__}, expected a boolean")
    return prompt, asked, seed, bool(reset)


def _unknown_keys(
    unknown: list[str], count: int, names: tuple[str, ...], key_map: dict[str, str]
) -> str:
    shown = ", ".join(map(echo, unknown))
    more = f" and {count - MAX_ECHO_ITEMS} more" if count > MAX_ECHO_ITEMS else ""
    aliases = ", ".join(f"{k} -> {v}" for k, v in key_map.items())
    return (
        f"{count} unknown observation key(s) {shown}{more}; the policy takes: {', '.join(names)}"
        + (f" (or by openpi name: {aliases})" if aliases else "")
        + f"; other keys: {', '.join(OPENPI_REQUEST_KEYS)}"
    )


def parse_request(message: Any, names: tuple[str, ...], key_map: dict[str, str]) -> OpenpiRequest:
    """One decoded msgpack message -> the model's observations (keys translated through
    ``key_map``, the model's own ``names`` as they are) and the options. Refuses anything
    that is not a map of string keys to numpy arrays (numpy scalars: 0-d arrays; an encoded
    frame, ``xil.images``, is decoded here, so only those of the model's keys ever are)."""
    if not isinstance(message, dict):
        raise invalid(f"the message is a msgpack {type(message).__name__}, expected a map")
    instruction, steps, seed, reset = _options(message)
    observations: dict[str, np.ndarray] = {}
    sent_as: dict[str, str] = {}
    unknown: list[str] = []
    n_unknown = 0
    for key, value in message.items():
        if not isinstance(key, str):
            raise invalid(f"observation keys are strings; got a {type(key).__name__} key")
        if key in OPENPI_REQUEST_KEYS:
            continue
        ours = key if key in names else key_map.get(key)
        if ours is None:
            n_unknown += 1
            if len(unknown) < MAX_ECHO_ITEMS:
                unknown.append(key)
            continue
        if ours in observations:
            raise invalid(f"observation {ours!r} is sent twice: as {sent_as[ours]!r} and {key!r}")
        if isinstance(value, np.generic):
            value = np.asarray(value)
        elif isinstance(value, images.EncodedImage):  # checked by its header when unpacked
            try:
                value = value.decode(f"observation {ours!r}")
            except TensorError as err:
                raise invalid(str(err)) from None
        if not isinstance(value, np.ndarray):
            raise invalid(
                f"observation {echo(key)} is a {type(value).__name__}: send a numpy array "
                "(openpi_client's msgpack_numpy packs arrays and numpy scalars)"
            )
        observations[ours], sent_as[ours] = value, key
    if n_unknown:
        raise invalid(_unknown_keys(unknown, n_unknown, names, key_map))
    return OpenpiRequest(observations, instruction, steps, seed, reset)


class _Connection:
    """One client's state: its model, key map and observation history. :meth:`answer` runs
    on the door's thread pool, one message at a time per connection."""

    def __init__(self, core: InferenceCore, handle: ModelHandle, key_map: dict[str, str]) -> None:
        self.core = core
        self.handle = handle
        self.key_map = key_map
        self.spec = handle.engine.spec
        self.names = tuple(o.name for o in self.spec.observations)
        self.history = Session(handle.engine.config.obs_history, handle.name)
        # What a message may declare before msgpack builds anything: this model's keys (by
        # either name) and the request keys, within the request byte limit.
        self.limits = msgpack_arrays.Limits.for_message(
            max_keys=len(self.names) + len(key_map) + len(OPENPI_REQUEST_KEYS),
            max_bytes=core.request_limit,
        )

    def _is_frame(self, observations: dict[str, np.ndarray]) -> bool:
        """With a history T > 1: whether every observation is one frame (else: windows)."""
        return self.history.history > 1 and all(
            o.name in observations and observations[o.name].shape == o.shape
            for o in self.spec.observations
        )

    def _window(self, frame: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The connection's last frames and ``frame``, (T, *frame) per key. The frame is
        checked first: stacked with earlier ones, a wrong dtype could be cast away."""
        engine = self.handle.engine
        checked = decode_frame(
            frame,
            engine.spec,
            self.core.config.max_tensor_elements,
            engine.normalizer.observations,
        )
        return {k: v[0] for k, v in self.history.window(checked).items()}

    def answer(self, raw: bytes | str, alive: Callable[[], bool]) -> bytes:
        """One observation message -> the reply message; raises RequestError."""
        start = time.perf_counter()
        with self.core.call(METHOD):
            if isinstance(raw, str):
                raise invalid("text frame: send observations as binary msgpack frames")
            try:
                message = msgpack_arrays.unpackb(
                    raw, self.core.config.max_tensor_elements, limits=self.limits
                )
            except TensorTooLarge as err:
                raise RequestError(grpc.StatusCode.RESOURCE_EXHAUSTED, str(err)) from None
            except TensorError as err:
                raise invalid(str(err)) from None
            request = parse_request(message, self.names, self.key_map)
            if request.reset:
                self.history.frames.clear()
            frame = self._is_frame(request.observations)
            observations = request.observations
            if frame:  # (T, *frame) per key from the connection's history and this frame
                observations = self._window(observations)
            answer = self.core.infer(
                self.handle.name,
                observations,
                Caller(None, alive),
                request.steps,
                request.seed,
                request.instruction,
            )
            if frame:  # only once answered (a refusal closes the connection anyway)
                self.history.append(request.observations)
        infer_ms = (time.perf_counter() - start) * 1e3
        return msgpack_arrays.packb(
            {
                "actions": answer.actions,  # (chunk_length, action_dim) float32
                "denoising_steps": answer.denoising_steps,
                "server_timing": {"infer_ms": infer_ms},
                "policy_timing": {"infer_ms": answer.inference_ms},
            }
        )


class _Handshakes:
    """TCP connections in their opening handshake, at most ``cap``: each holds a file
    descriptor, and a thousand half-sent handshakes would take a process with the common
    1024-descriptor limit to where it cannot accept even a health check. A connection that
    finds the cap reached takes the place of the one that has been in its handshake longest,
    which is closed: an honest client finishes its handshake in milliseconds, so half-sent
    ones only ever push each other out, never a real client. Kept on the event loop's thread
    alone (no lock)."""

    def __init__(self, cap: int, refusals: RateLimitedLog) -> None:
        self.cap = cap
        self.pending: dict[int, ServerConnection] = {}  # insertion order: oldest first
        self.refusals = refusals

    def _make_room(self) -> None:
        while len(self.pending) >= self.cap:
            oldest = self.pending.pop(next(iter(self.pending)))
            self.refusals.warning(
                "openpi door: %d connections in their handshake (the cap): closed the oldest, "
                "from %s",
                self.cap,
                oldest.remote_address,
            )
            oldest.transport.abort()

    def connection_type(self) -> type[ServerConnection]:
        handshakes = self

        class Counted(ServerConnection):
            async def handshake(self, *args: Any, **kwargs: Any) -> None:
                handshakes._make_room()
                handshakes.pending[id(self)] = self
                try:
                    await super().handshake(*args, **kwargs)
                finally:
                    handshakes.pending.pop(id(self), None)

        return Counted


class OpenpiDoor:
    """The websocket server: its own thread and event loop; requests on a thread pool of
    ``max_connections`` threads (a connection has at most one request in flight).
    ``tls``: the gRPC port's certificate and client-CA policy, served as ``wss://``."""

    def __init__(
        self,
        core: InferenceCore,
        config: OpenpiConfig,
        host: str,
        tokens: frozenset[str],
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.core = core
        self.config = config
        self.host = (config.host or host).strip("[]")  # asyncio takes "::", not "[::]"
        self.tokens = tokens
        self.tls = tls
        self.refusals = RateLimitedLog()
        self.handshakes = _Handshakes(config.max_handshakes, self.refusals)
        # The first observation comes as soon as gRPC's first message must (one bound for
        # every door), unless the operator gives this door its own.
        self.first_observation_s = config.first_observation_s or core.config.first_message_s
        self.ready = False  # set once every model has warmed up
        self.port: int | None = None
        self._pool = futures.ThreadPoolExecutor(config.max_connections, thread_name_prefix="openpi")
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="openpi-door", daemon=True
        )
        self._server: Server | None = None
        self._connections: set[ServerConnection] = set()
        self._busy = 0  # requests between their message and their reply, for the drain

    @property
    def url(self) -> str:
        host = self.host if self.host not in ("0.0.0.0", "::") else "127.0.0.1"
        scheme = "wss" if self.tls is not None else "ws"
        return (
            f"{scheme}://[{host}]:{self.port}" if ":" in host else f"{scheme}://{host}:{self.port}"
        )

    def start(self) -> int:
        """Listen; returns the bound port. A taken port is a ConfigError naming it."""
        self._thread.start()
        future = asyncio.run_coroutine_threadsafe(self._serve(), self._loop)
        try:
            self._server = future.result(timeout=30)
        except OSError as err:
            self.close()
            raise ConfigError(
                f"openpi door: cannot listen on {self.host}:{self.config.port} ({err.strerror}); "
                "choose another --openpi-port"
            ) from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self.port

    async def _serve(self) -> Server:
        return await serve(
            self._handler,
            self.host,
            self.config.port,
            compression=None,
            process_request=self._process_request,
            # Nothing larger than the largest request any served model takes is read;
            # websockets closes such a connection with 1009 (message too big).
            max_size=self.core.request_limit,
            max_queue=2,  # a client has one request in flight: two frames bound its memory
            open_timeout=self.core.config.first_message_s,  # TLS and HTTP handshakes
            close_timeout=CLOSE_TIMEOUT_S,
            # Browsers always send Origin, robots and openpi-client never do: a web page the
            # operator did not list cannot drive the policy (HTTP 403 at the handshake).
            origins=[None, *map(Origin, self.config.origins)],
            ssl=self.tls,
            create_connection=self.handshakes.connection_type(),
            # asyncio accepts up to a backlog of connections in one go before any of them
            # runs: no more than may be in their handshake, so a burst stays near the cap.
            backlog=self.config.max_handshakes,
            logger=log,
        )

    # ------------------------------------------------------------------ handshake

    def _status(self) -> str | None:
        """Why no new work is taken now, or None."""
        if self.core.draining:
            return "the server is draining: retry elsewhere"
        if not self.ready:
            return "the server is starting: its models are warming up"
        return None

    def _refuse(self, connection: ServerConnection, code: http.HTTPStatus, text: str) -> Response:
        grpc_code = {
            http.HTTPStatus.UNAUTHORIZED: "UNAUTHENTICATED",
            http.HTTPStatus.BAD_REQUEST: "INVALID_ARGUMENT",
        }.get(code, "UNAVAILABLE")
        self.core.count(METHOD, grpc_code)
        return connection.respond(code, text + "\n")

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """Health, readiness, the API key, the model of the path, the connection limit:
        answered with an HTTP status before any WebSocket frame."""
        path = _path(request.path)
        status = self._status()
        if path == HEALTH_PATH:
            if status is None:
                return connection.respond(http.HTTPStatus.OK, "OK\n")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, status + "\n")
        if status is not None:
            return self._refuse(connection, http.HTTPStatus.SERVICE_UNAVAILABLE, status)
        if self.tokens:
            headers = request.headers.get_all("Authorization")
            if len(headers) > 1:
                self.refusals.warning(
                    "openpi door: %d Authorization headers from %s: refused",
                    len(headers),
                    connection.remote_address,
                )
                return self._refuse(
                    connection,
                    http.HTTPStatus.BAD_REQUEST,
                    f"{len(headers)} Authorization headers: send exactly one",
                )
            header = headers[0] if headers else None
            if header is None:
                return self._refuse(
                    connection,
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing API key: send the header 'Authorization: Api-Key <key>'",
                )
            scheme, _, key = header.partition(" ")
            if scheme not in ("Api-Key", "Bearer") or not accepted(key, self.tokens):
                return self._refuse(connection, http.HTTPStatus.UNAUTHORIZED, "invalid API key")
        name = path.strip("/")
        if name and name not in self.core.models:
            served = ", ".join(sorted(self.core.models))
            return connection.respond(
                http.HTTPStatus.NOT_FOUND,
                f"model {echo(name)} is not served; connect to / or to one of: {served}\n",
            )
        if len(self._connections) >= self.config.max_connections:
            return self._refuse(
                connection,
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"too many connections (at most {self.config.max_connections}): retry later",
            )
        return None

    # ------------------------------------------------------------------ connections

    async def _handler(self, ws: ServerConnection) -> None:
        self._connections.add(ws)
        try:
            # Handshakes in flight together can all pass the check in _process_request.
            if len(self._connections) > self.config.max_connections:
                limit = self.config.max_connections
                await ws.close(CloseCode.TRY_AGAIN_LATER, f"too many connections (at most {limit})")
                return
            path = _path(ws.request.path if ws.request is not None else "/")
            handle = self.core.model(path.strip("/"))  # _process_request checked the name
            names = tuple(o.name for o in handle.engine.spec.observations)
            key_map = key_map_for(self.config.key_map, names)
            await ws.send(msgpack_arrays.packb(policy_metadata(handle, key_map)))
            await self._serve_connection(ws, _Connection(self.core, handle, key_map))
        except ConnectionClosed:
            pass
        finally:
            self._connections.discard(ws)

    def _next_wait(self, first: bool, end: float | None) -> tuple[float, str]:
        """How long to wait for the next observation, and the close reason if none comes."""
        if first:
            wait, why = self.first_observation_s, "no observation within {:g} s of connecting"
        else:
            wait, why = self.config.idle_timeout_s, "no observation for {:g} s"
        why = why.format(wait)
        if end is not None and end - time.monotonic() < wait:
            wait = max(0.0, end - time.monotonic())
            why = f"the connection's lifetime of {self.config.max_lifetime_s:g} s is over"
        return wait, why

    async def _serve_connection(self, ws: ServerConnection, connection: _Connection) -> None:
        lifetime = self.config.max_lifetime_s
        end = time.monotonic() + lifetime if lifetime is not None else None
        alive = lambda: ws.state is State.OPEN  # noqa: E731 (read from the pool's thread)
        first = True
        while True:
            wait, why = self._next_wait(first, end)
            first = False
            try:
                raw = await asyncio.wait_for(ws.recv(), wait)
            except asyncio.TimeoutError:
                await ws.close(CloseCode.GOING_AWAY, why)
                return
            if self.core.draining:
                await ws.close(CloseCode.GOING_AWAY, "the server is draining: reconnect elsewhere")
                return
            self._busy += 1
            try:
                loop = asyncio.get_running_loop()
                reply = await loop.run_in_executor(self._pool, connection.answer, raw, alive)
                await ws.send(reply)
            except RequestError as err:
                await self._fail(ws, err)
                return
            finally:
                self._busy -= 1

    async def _fail(self, ws: ServerConnection, err: RequestError) -> None:
        """openpi's error: the message as a text frame, then close 1011."""
        await ws.send(f"{err.code.name}: {err.message}")
        await ws.close(CloseCode.INTERNAL_ERROR, f"{err.code.name}: see the previous text frame")

    # ------------------------------------------------------------------ drain and close

    def drain(self, grace_s: float) -> None:
        """After the core stopped taking work: let replies on their way go out (within
        ``grace_s``), then close every connection with 1001 (going away)."""
        if self._server is None:
            return
        future = asyncio.run_coroutine_threadsafe(self._drain(grace_s), self._loop)
        try:
            future.result(timeout=grace_s + CLOSE_TIMEOUT_S + 1.0)
        except futures.TimeoutError:
            log.warning("openpi door: connections still open after the drain")

    async def _drain(self, grace_s: float) -> None:
        deadline = time.monotonic() + grace_s
        while self._busy and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert self._server is not None
        self._server.close(code=CloseCode.GOING_AWAY, reason="the server is draining")
        await self._server.wait_closed()

    def close(self) -> None:
        """Stop at once (idempotent): connections closed, loop and pool ended."""
        if self._server is not None and self._loop.is_running():
            self.drain(0.0)
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=1.0)
        if not self._thread.is_alive() and not self._loop.is_closed():
            self._loop.close()
        self._pool.shutdown(wait=False, cancel_futures=True)
