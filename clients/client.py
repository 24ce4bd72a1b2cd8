"""A small client for ``xil.v1.PolicyService``: check the policy's contract once, then
``predict`` (unary, stateless) or run a :class:`Session` over ``StreamActions``.

Resilience: unary calls carry a default deadline, wait for the channel to be ready (so they
ride out a server restart within that deadline) and are retried on UNAVAILABLE with
exponential backoff by gRPC's own retry policy. A :class:`Session` waits at most the
client's timeout for each response of its stream (then the stream is cancelled and the call
fails with DEADLINE_EXCEEDED; the next call opens a new stream). A session that loses its
stream reconnects, tells the server where the episode stands (``start_frame_index``),
replays its last ``obs_history`` frames and continues the episode: a seeded episode draws the
same noise as if the stream had never broken.

Replicas (docs/scaling.md): given several servers (``host1:50051,host2:50051`` or a list) or
a target naming a gRPC resolver (``dns:///name:50051``, ``ipv4:10.0.0.1:50051,...``), the
client's one channel balances with gRPC's ``round_robin`` policy: each call, and each new
stream, goes to the next replica that is connected. A stream stays on its replica, so a
session does; when that replica goes away, the session's reconnect lands on another one and
replays its history there, and a unary call's retry (the same request, the same seed) is
picked onto another one too: a seeded episode gets the chunks the lost replica would have
sent.

Camera frames (uint8 (H, W, 3) or (H, W, 1) observations) can travel as JPEG or PNG files
(``image_encoding="jpeg:90"``, ``"png"``: :class:`xil.images.ImageEncoding`) instead of raw bytes; the
server decodes them (docs/wire.md, "Encoded images"). A Predict window of several frames
(obs_history > 1) stays raw: an encoded tensor holds one image.

Needs grpcio + numpy only (+ simplejpeg or Pillow to send JPEG or PNG frames).
"""

from __future__ import annotations

import json
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from xil import images, tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc

MAX_MESSAGE_BYTES = 64 << 20

# gRPC's retry policy for every PolicyService method: UNAVAILABLE only (the request was not
# processed), 5 attempts, 0.1 s .. 2 s exponential backoff with jitter. Each attempt is picked
# anew, so with replicas a retry goes to another connected one.
METHOD_CONFIG: list[dict[str, Any]] = [
    {
        "name": [{"service": "xil.v1.PolicyService"}],
        "retryPolicy": {
            "maxAttempts": 5,
            "initialBackoff": "0.1s",
            "maxBackoff": "2s",
            "backoffMultiplier": 2,
            "retryableStatusCodes": ["UNAVAILABLE"],
        },
    }
]

# Targets that name one of gRPC's resolvers: given to gRPC as they are. (A target without
# one, such as host:port, gRPC resolves through DNS.)
RESOLVER_SCHEMES = ("dns:", "ipv4:", "ipv6:", "unix:", "unix-abstract:", "vsock:", "xds:")


def service_config(balanced: bool) -> str:
    """The channel's service config: the retry policy, and with ``balanced`` gRPC's
    ``round_robin`` over every address of the target (the default, ``pick_first``, sends
    everything to the first address that connects)."""
    config: dict[str, Any] = {"methodConfig": METHOD_CONFIG}
    if balanced:
        config["loadBalancingConfig"] = [{"round_robin": {}}]
    return json.dumps(config)


@dataclass(frozen=True)
class Target:
    """What a :class:`PolicyClient`'s channel connects to: gRPC's ``target``, whether its
    addresses are balanced round-robin, and the authority (the name TLS checks) of a list."""

    target: str
    balanced: bool
    authority: str | None = None


def resolve_target(server: str | Sequence[str]) -> Target:
    """``server``: one ``host:port`` (gRPC resolves it, as for one server: no balancing); a
    target naming a resolver (``dns:///name:port``, ``ipv4:a:port,b:port``): balanced over
    every address the resolver returns, re-resolved when connections end; several
    ``host:port`` (comma-separated, or a sequence): each resolved here, once, and balanced over
    all their addresses (gRPC's ``ipv4:``/``ipv6:`` targets list addresses, not names). A
    name whose addresses change (a Kubernetes headless Service) belongs in ``dns:///``."""
    parts = [server] if isinstance(server, str) else list(server)
    if len(parts) == 1 and parts[0].strip().startswith(RESOLVER_SCHEMES):
        return Target(parts[0].strip(), balanced=True)
    entries = [e.strip() for part in parts for e in part.split(",") if e.strip()]
    if not entries:
        raise ValueError(f"no server given ({server!r}): expected HOST:PORT[,HOST:PORT...]")
    schemed = [e for e in entries if e.startswith(RESOLVER_SCHEMES)]
    if len(entries) == 1 or schemed:
        if schemed:
            raise ValueError(
                f"server {schemed[0]!r} in a list: a list takes HOST:PORT entries; a "
                "dns:/// or ipv4: target is balanced by itself, give it alone"
            )
        return Target(entries[0], balanced=False)
    resolved = [_addresses(entry) for entry in entries]
    for family, index in (("ipv4", 0), ("ipv6", 1)):
        if all(addresses[index] for addresses in resolved):
            unique = dict.fromkeys(a for addresses in resolved for a in addresses[index])
            return Target(f"{family}:{','.join(unique)}", balanced=True, authority=entries[0])
    found = "; ".join(
        f"{entry}: {', '.join(v4 + v6)}" for entry, (v4, v6) in zip(entries, resolved, strict=True)
    )
    raise ValueError(
        f"servers {','.join(entries)}: no address family all of them resolve to ({found}); "
        "give addresses of one family (IPv4 or IPv6)"
    )


def _addresses(entry: str) -> tuple[list[str], list[str]]:
    """The IPv4 and the IPv6 addresses (with the port, as gRPC's targets write them) that
    ``entry`` (HOST:PORT, [IPV6]:PORT) resolves to."""
    host, sep, port = entry.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"server {entry!r}: expected HOST:PORT (e.g. 10.0.0.7:50051)")
    try:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise ValueError(f"server {entry!r}: {host!r} does not resolve ({err.strerror})") from None
    v4 = [f"{info[4][0]}:{port}" for info in infos if info[0] == socket.AF_INET]
    v6 = [f"[{info[4][0]}]:{port}" for info in infos if info[0] == socket.AF_INET6]
    return v4, v6


class PolicyError(RuntimeError):
    """A refusal from the server, with its gRPC status code."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


_CODES = {c.value[0]: c for c in grpc.StatusCode}

# How a session's stream ends when its server goes and the episode can go on elsewhere: the
# connection is lost (UNAVAILABLE: killed, restarted, a connection past the server's maximum
# age), or the server cancels the call (CANCELLED: a drain whose grace period ran out, a
# stop). The client's own cancel (a response past its timeout) is DEADLINE_EXCEEDED.
STREAM_LOST = frozenset({grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED})


@dataclass
class Chunk:
    actions: np.ndarray  # (chunk_length, action_dim) float32
    denoising_steps: int
    inference_ms: float


@dataclass(frozen=True)
class RtcPrefix:
    """Real-time chunking (docs/rtc.md): the new chunk continues the previous one.

    ``actions``: (n, action_dim) float32, the previous chunk's actions that will still
    execute, shifted so row 0 is the new chunk's index 0; None: the server uses the
    session's previous chunk (a :class:`Session` only). ``executed``: with actions None, how
    many actions of the previous chunk were executed since it was returned. ``delay`` d: the
    first d actions of the new chunk execute from the old chunk anyway (frozen). ``horizon``
    s: execution horizon, 0 = chunk length. ``method``: "guided" or "hard" (GetPolicyInfo
    metadata ``rtc.methods`` lists what the model serves).
    """

    actions: np.ndarray | None
    executed: int = 0
    delay: int = 0
    horizon: int = 0
    method: str = "guided"

    def message(self) -> pb.RtcPrefix:
        msg = pb.RtcPrefix(
            executed=self.executed, delay=self.delay, horizon=self.horizon, method=self.method
        )
        if self.actions is not None:
            msg.actions.CopyFrom(tensors.encode(np.asarray(self.actions, np.float32)))
        return msg


def decode_chunk(msg: pb.ActionChunk) -> Chunk:
    return Chunk(tensors.decode(msg.actions, "actions"), msg.denoising_steps, msg.inference_ms)


def request_options(
    steps: int | None, seed: int | None, model: str, deadline_ms: float | None = None
) -> pb.RequestOptions:
    """A request's options: ``steps``, ``deadline_ms`` (a latency budget instead of a step
    count: the server picks the steps, docs/wire.md) and ``seed`` set only when given (None:
    the model's default step count; fresh noise)."""
    opts = pb.RequestOptions(model=model)
    if steps is not None:
        opts.denoising_steps = steps
    if deadline_ms is not None:
        opts.deadline_ms = deadline_ms
    if seed is not None:
        opts.seed = seed
    return opts


def _error(err: grpc.RpcError) -> PolicyError:
    return PolicyError(err.code(), err.details() or "")


class PolicyClient:
    """``target``: ``host:port``; several replicas as ``host1:port,host2:port`` or a sequence;
    or a gRPC target such as ``dns:///name:port`` (:func:`resolve_target`; replicas are
    balanced round-robin, docs/scaling.md). ``tls_ca``: PEM CA that signed the server's
    certificate (enables TLS); ``tls_cert``/``tls_key``: client certificate for mutual TLS;
    ``tls_server_name``: the name the certificate must carry (default: the target's host, a
    list's first); ``token``: bearer token. ``image_encoding``: how camera frames are sent (``""``
    raw, ``"png"``, ``"jpeg:Q"``)."""

    def __init__(
        self,
        target: str | Sequence[str],
        model: str = "",
        timeout_s: float = 30.0,
        token: str | None = None,
        tls_ca: Path | None = None,
        tls_cert: Path | None = None,
        tls_key: Path | None = None,
        tls_server_name: str | None = None,
        image_encoding: str | images.ImageEncoding = "",
    ) -> None:
        self.image_encoding = images.ImageEncoding.of(image_encoding)
        self.target = target if isinstance(target, str) else ",".join(target)
        self.resolved = resolved = resolve_target(target)
        self.model = model
        self.timeout_s = timeout_s
        self.metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        options: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.enable_retries", 1),
            ("grpc.service_config", service_config(resolved.balanced)),
        ]
        if resolved.authority is not None:
            options.append(("grpc.default_authority", resolved.authority))
        if tls_ca is None:
            self.channel = grpc.insecure_channel(resolved.target, options=options)
        else:
            if tls_server_name:
                options.append(("grpc.ssl_target_name_override", tls_server_name))
            creds = grpc.ssl_channel_credentials(
                root_certificates=Path(tls_ca).read_bytes(),
                private_key=Path(tls_key).read_bytes() if tls_key else None,
                certificate_chain=Path(tls_cert).read_bytes() if tls_cert else None,
            )
            self.channel = grpc.secure_channel(resolved.target, creds, options=options)
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self._info: pb.PolicyInfo | None = None
        self._declared: tuple[tuple[str, np.dtype, tuple[int, ...]], ...] | None = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    @property
    def info(self) -> pb.PolicyInfo:
        if self._info is None:
            self._info = self._call(
                self.stub.GetPolicyInfo, pb.GetPolicyInfoRequest(model=self.model)
            )
        return self._info

    def list_policies(self) -> pb.ListPoliciesResponse:
        return self._call(self.stub.ListPolicies, pb.ListPoliciesRequest())

    def _call(self, method, request):
        try:
            return method(
                request, timeout=self.timeout_s, metadata=self.metadata, wait_for_ready=True
            )
        except grpc.RpcError as err:
            raise _error(err) from None

    @property
    def declared(self) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
        """(key, dtype, frame shape) of every observation the policy declares, read from
        its info once (each read of a message field builds a new Python object)."""
        if self._declared is None:
            self._declared = tuple(
                (o.name, np.dtype(o.dtype), tuple(o.shape)) for o in self.info.observations
            )
        return self._declared

    def with_images(self, encoding: str | images.ImageEncoding) -> PolicyClient:
        """This client, sending camera frames as ``encoding`` from now on (``""`` raw,
        ``"png"``, ``"jpeg:Q"``); returns it."""
        self.image_encoding = images.ImageEncoding.of(encoding)
        return self

    def prepare(
        self,
        obs: Mapping[str, np.ndarray | images.EncodedImage],
        into: MutableMapping[str, pb.Tensor] | None = None,
    ) -> MutableMapping[str, pb.Tensor]:
        """Select the keys the policy declares and cast to its dtypes; a missing key or a
        wrong frame shape is reported here, before anything is sent. ``into``: a message's
        observation map to fill in place (a request's ``observations``), else a new dict.
        A camera frame of exactly its declared shape is encoded as :attr:`image_encoding` says; an
        :class:`~xil.images.EncodedImage` (as a recording holds it) is sent as it is."""
        out: MutableMapping[str, pb.Tensor] = {} if into is None else into
        for name, dtype, frame in self.declared:
            if name not in obs:
                raise KeyError(f"observation {name!r} needed by the policy is missing")
            msg = pb.Tensor() if into is None else out[name]  # a map entry: created empty
            value = obs[name]
            if isinstance(value, images.EncodedImage):
                if value.shape != frame or np.dtype(value.dtype) != dtype:
                    raise ValueError(
                        f"observation {name!r}: an encoded {value.dtype} {list(value.shape)} "
                        f"image, frame {dtype.name} {list(frame)} expected"
                    )
                tensors.fill_image(msg, value)
            else:
                array = np.asarray(value, dtype=dtype)
                if frame and array.shape[-len(frame) :] != frame:
                    raise ValueError(
                        f"observation {name!r}: shape {array.shape}, frame {frame} expected"
                    )
                encoding = self.image_encoding
                if encoding and array.shape == frame and images.encodable(dtype, frame):
                    tensors.fill_image(msg, encoding.encode(array))
                else:
                    tensors.fill(msg, array)
            if into is None:
                out[name] = msg
        return out

    def predict(
        self,
        obs: Mapping[str, np.ndarray],
        steps: int | None = None,
        seed: int | None = None,
        instruction: str = "",
        prefix: RtcPrefix | None = None,
        deadline_ms: float | None = None,
    ) -> Chunk:
        """Stateless: ``obs[key]`` is (obs_history, *frame), or *frame when the history is 1.
        ``prefix``: real-time chunking; stateless, so its ``actions`` must be set.
        ``deadline_ms``: a latency budget instead of ``steps`` (the chunk says what ran)."""
        options = request_options(steps, seed, self.model, deadline_ms)
        return self.send(self.request(obs, options, instruction, prefix))

    def send(self, request: pb.PredictRequest) -> Chunk:
        """One Predict call with a ready request (:meth:`request`), its chunk decoded."""
        return decode_chunk(self._call(self.stub.Predict, request).chunk)

    def request(
        self,
        obs: Mapping[str, np.ndarray],
        options: pb.RequestOptions,
        instruction: str = "",
        prefix: RtcPrefix | None = None,
    ) -> pb.PredictRequest:
        """The PredictRequest :meth:`predict` sends (see there); ``options`` from
        :func:`request_options`."""
        request = pb.PredictRequest(instruction=instruction, options=options)
        self.prepare(obs, request.observations)
        if prefix is not None:
            request.prefix.CopyFrom(prefix.message())
        return request

    def session(
        self,
        instruction: str = "",
        steps: int | None = None,
        seed: int | None = None,
        deadline_ms: float | None = None,
    ) -> Session:
        return Session(self, instruction, steps=steps, seed=seed, deadline_ms=deadline_ms)


class Session:
    """One robot session over ``StreamActions``: the server keeps the observation history.

    If the stream breaks (server restarted or drained, replica gone, connection lost or past
    the server's maximum age: :data:`STREAM_LOST`), the next call reconnects (up to
    ``reconnects`` times, each waiting for a server up to the client's timeout; with replicas,
    on whichever the channel picks), sends the reset again and replays the last
    ``obs_history`` frames, then continues the episode.
    """

    def __init__(
        self,
        client: PolicyClient,
        instruction: str = "",
        steps: int | None = None,
        seed: int | None = None,
        reconnects: int = 3,
        deadline_ms: float | None = None,
    ) -> None:
        self.client = client
        self.reconnects = reconnects
        self.reconnected = 0
        self._reset = pb.Reset(
            instruction=instruction,
            options=request_options(steps, seed, client.model, deadline_ms),
        )
        self._history: deque[pb.Frame] = deque(maxlen=max(1, client.info.obs_history))
        self._next_index = 0  # the episode's index of the next frame
        self._broken = False  # a response did not arrive in time: reopen before the next call
        self._lock = threading.Lock()
        # The last chunk returned, and whether this stream's server session holds it too (a
        # new stream does not: a prefix of `executed` only is then sent with its actions).
        self._last: np.ndarray | None = None
        self._server_has_last = False
        self._open()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open(self) -> None:
        self._requests: queue.Queue[pb.StreamRequest | None] = queue.Queue()
        self._responses: Any = self.client.stub.StreamActions(
            iter(self._requests.get, None), metadata=self.client.metadata, wait_for_ready=True
        )
        self._broken = False
        self._server_has_last = False
        reset = pb.Reset()
        reset.CopyFrom(self._reset)
        reset.start_frame_index = self._next_index - len(self._history)  # replayed next
        self._send(pb.StreamRequest(reset=reset))

    def _next_response(self) -> pb.StreamResponse:
        """The stream's next response, within the client's timeout: a stream has no gRPC
        deadline (it lives as long as the episode), so each wait is bounded here."""
        timed_out = threading.Event()

        def expire() -> None:
            timed_out.set()
            self._responses.cancel()

        timer = threading.Timer(self.client.timeout_s, expire)
        timer.daemon = True
        timer.start()
        try:
            return next(self._responses)
        except grpc.RpcError:
            if timed_out.is_set():
                self._broken = True
                raise PolicyError(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no response on the session's stream within {self.client.timeout_s:g} s",
                ) from None
            raise
        finally:
            timer.cancel()

    def _send(self, request: pb.StreamRequest) -> pb.StreamResponse:
        self._requests.put(request)
        response = self._next_response()
        if response.HasField("error"):
            code = _CODES.get(response.error.code, grpc.StatusCode.UNKNOWN)
            raise PolicyError(code, response.error.message)
        return response

    def _exchange(
        self, request: pb.StreamRequest, before_send: Callable[[], None] = lambda: None
    ) -> pb.StreamResponse:
        """``before_send`` runs before each attempt (after any reconnect)."""
        with self._lock:  # one request, one response: keep them paired
            if self._broken:
                self._reconnect()
            for attempt in range(self.reconnects + 1):
                try:
                    before_send()
                    return self._send(request)
                except grpc.RpcError as err:
                    if err.code() not in STREAM_LOST or attempt == self.reconnects:
                        raise _error(err) from None
                self._reconnect()
        raise AssertionError("unreachable")

    def _reconnect(self) -> None:
        """A new stream with the episode's reset and its last frames (no chunks computed)."""
        self.close()
        deadline = time.monotonic() + self.client.timeout_s
        while True:
            try:
                self._open()
                for frame in self._history:
                    replay = pb.Frame(observations=frame.observations, predict=False)
                    self._send(pb.StreamRequest(frame=replay))
                self.reconnected += 1
                return
            except PolicyError:
                self.close()
                raise
            except grpc.RpcError as err:
                if err.code() not in STREAM_LOST or time.monotonic() > deadline:
                    raise _error(err) from None
                time.sleep(0.2)

    def reset(
        self,
        instruction: str = "",
        steps: int | None = None,
        seed: int | None = None,
        deadline_ms: float | None = None,
    ) -> None:
        """Start a new episode on the same stream."""
        self._reset = pb.Reset(
            instruction=instruction,
            options=request_options(steps, seed, self.client.model, deadline_ms),
        )
        self._history.clear()
        self._next_index = 0
        self._last = None
        self._exchange(pb.StreamRequest(reset=self._reset))

    def step(
        self,
        frame: Mapping[str, np.ndarray],
        predict: bool = True,
        steps: int | None = None,
        prefix: RtcPrefix | None = None,
        deadline_ms: float | None = None,
    ) -> Chunk | None:
        """Send one frame (*frame per key); returns the chunk, or None when ``predict`` is False.
        ``prefix``: real-time chunking; with ``actions`` None the server continues the last
        chunk this session returned (after ``executed`` of its actions). ``steps`` or
        ``deadline_ms`` override the episode's for this frame."""
        msg = pb.Frame(predict=predict)
        self.client.prepare(frame, msg.observations)
        if steps is not None:
            msg.options.denoising_steps = steps
        if deadline_ms is not None:
            msg.options.deadline_ms = deadline_ms
        if prefix is not None:
            msg.prefix.CopyFrom(prefix.message())
        response = self._exchange_prefixed(msg, prefix)
        self._history.append(msg)
        self._next_index = response.frame_index + 1
        if not response.HasField("chunk"):
            return None
        chunk = decode_chunk(response.chunk)
        self._last, self._server_has_last = chunk.actions, True
        return chunk

    def _exchange_prefixed(self, msg: pb.Frame, prefix: RtcPrefix | None) -> pb.StreamResponse:
        """Exchange ``msg``; where the stream was reopened since the last chunk, a prefix of
        `executed` only carries the client's copy of that chunk instead (the new server
        session has none)."""

        request = pb.StreamRequest(frame=msg)  # (a copy of msg)

        def fill() -> None:
            if prefix is None or prefix.actions is not None or self._last is None:
                return
            if not self._server_has_last:
                actions = tensors.encode(self._last[prefix.executed :])
                request.frame.prefix.actions.CopyFrom(actions)

        return self._exchange(request, before_send=fill)

    def close(self) -> None:
        self._requests.put(None)
