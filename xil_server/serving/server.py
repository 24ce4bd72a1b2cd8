"""The gRPC server: the inference core and its three doors wired into one ``grpc.server``
(xil.v1 and the Open Inference Protocol on one port, openpi's websocket door on another), with
health, reflection, authentication, TLS, limits and drain.

Build with :class:`PolicyServer` for already-loaded engines; ``xil serve`` (:mod:`.run`) loads
them from the configuration and runs the server until SIGTERM.
"""

from __future__ import annotations

from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.auth import TokenAuthInterceptor
from xil_server.serving.batcher import Batcher
from xil_server.serving.calls import BoundedStream, BoundedUnary
from xil_server.serving.config import ConfigError, ServerConfig
from xil_server.serving.core import SERVICE_NAME, InferenceCore, ModelHandle, model_health_name
from xil_server.serving.doors import oip, xil_v1
from xil_server.serving.doors.openpi import OpenpiDoor
from xil_server.serving.metrics import Metrics
from xil_server.serving.sessions import SessionRegistry

REFLECTION_PREFIX = "/grpc.reflection."  # v1alpha, and v1 where grpcio-reflection serves it


class AddressInUse(ConfigError):
    """The configured address is taken: the server binds exclusively (no SO_REUSEPORT), so
    a second server never silently shares a port and its traffic with the first."""


class PolicyServer:
    """Build, start and drain the service for already-loaded engines."""

    def __init__(
        self, engines: dict[str, PolicyEngine], config: ServerConfig | None = None
    ) -> None:
        if not engines:
            raise ValueError("no models to serve")
        self.config = config = config or ServerConfig()
        self.metrics = Metrics()
        self.health = health.HealthServicer()
        self.sessions = SessionRegistry(
            config.sessions.max_sessions,
            config.sessions.idle_timeout_s,
            self.metrics.active_sessions.set,
        )
        self.models = {name: self._handle(name, engine) for name, engine in engines.items()}
        default = config.default_model or next(iter(sorted(self.models)))
        if default not in self.models:
            raise ValueError(f"default_model {default!r} is not among {sorted(self.models)}")
        self.core = InferenceCore(self.models, default, config, self.metrics, self.sessions)
        # The three doors, peers over the core: xil.v1 and the Open Inference Protocol
        # (KServe v2 / Triton) on the gRPC port, openpi's websocket protocol on its own.
        self.xil_v1 = xil_v1.PolicyDoor(self.core)
        self.oip = oip.OpenInferenceDoor(self.core, self.health)
        self.receive_limit = min(
            config.max_message_bytes, max(self.core.request_limit, self.oip.infer_limit)
        )
        # No maximum_concurrent_rpcs: grpcio would count calls from their arrival, before
        # authentication and before their message (calls.py); the core limits instead.
        self.executor = futures.ThreadPoolExecutor(
            max_workers=config.max_workers, thread_name_prefix="rpc"
        )
        self.server = grpc.server(
            self.executor,
            interceptors=self._interceptors(),
            options=[
                # No request larger than the largest any door takes is buffered: grpc-core
                # refuses it (RESOURCE_EXHAUSTED) before it holds the bytes.
                ("grpc.max_receive_message_length", self.receive_limit),
                ("grpc.max_send_message_length", config.max_message_bytes),
                ("grpc.so_reuseport", 0),
                # A TCP connection that has not finished its TLS/HTTP2 handshake in time is
                # closed (grpc-core's default is 120 s: one file descriptor each meanwhile).
                ("grpc.server_handshake_timeout_ms", int(config.first_message_s * 1000)),
                *self._connection_age(config),
            ],
        )
        self.server.add_generic_rpc_handlers((self.xil_v1.handlers(), *self.oip.handlers()))
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        if config.reflection.enabled:
            reflection.enable_server_reflection(
                (SERVICE_NAME, oip.SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME),
                self.server,
            )
        self.openpi = self._openpi_door()  # before _bind: a failed bind closes it
        self.port = self._bind(f"{config.host}:{config.port}")
        self.metrics_port: int | None = None

    @staticmethod
    def _connection_age(config: ServerConfig) -> list[tuple[str, int]]:
        """A connection older than ``max_connection_age_s`` gets a GOAWAY: its client opens a
        new one (re-resolving a dns:/// name), so replicas added behind a name get traffic.
        gRPC balances per connection, and without this a client keeps its first connections
        for ever. Calls still open get ``drain_s``, then are cancelled (a session
        reconnects)."""
        if config.max_connection_age_s is None:
            return []
        return [
            ("grpc.max_connection_age_ms", max(1, round(config.max_connection_age_s * 1000))),
            ("grpc.max_connection_age_grace_ms", round(config.drain_s * 1000)),
        ]

    def _openpi_door(self) -> OpenpiDoor | None:
        """openpi's websocket protocol over the core (``openpi.port``), or None."""
        if self.config.openpi.port is None:
            return None
        tls = self.config.tls.server_context() if self.config.tls is not None else None
        return OpenpiDoor(
            self.core, self.config.openpi, self.config.host, self.config.tokens(), tls
        )

    def _handle(self, name: str, engine: PolicyEngine) -> ModelHandle:
        def on_health(serving: bool) -> None:
            # A failed batching worker turns the model NOT_SERVING until it has restarted.
            status = health_pb2.HealthCheckResponse
            self.health.set(
                model_health_name(name), status.SERVING if serving else status.NOT_SERVING
            )
            if not serving:
                self.metrics.worker_restarts.labels(name).inc()

        batching = self.config.batching
        batcher = Batcher(
            name,
            engine,
            self.metrics,
            batching.max_batch_size,
            batching.max_wait_ms,
            batching.max_queue,
            on_health,
            batching.mode,
        )
        return ModelHandle(name, engine, batcher, self.config.deadline_margin)

    def _interceptors(self) -> list[grpc.ServerInterceptor]:
        # Health checks need no token: stalled ones are bounded like PolicyService calls,
        # on the threads kept for them. The Open Inference Protocol's probes are answered
        # from the health service, and bounded the same way.
        health_check = BoundedUnary(
            ("/grpc.health.v1.Health/Check", *oip.PROBES),
            self.core.watchdog,
            min(1.0, self.config.first_message_s),
            self.config.health_reserve,
        )
        reflection: list[grpc.ServerInterceptor] = []
        if self.config.reflection.enabled:
            limits = self.config.reflection
            reflection.append(
                BoundedStream(
                    REFLECTION_PREFIX,
                    self.core.watchdog,
                    self.core.threads,
                    limits.max_streams,
                    limits.idle_s,
                    limits.lifetime_s,
                )
            )
        tokens = self.config.tokens()
        if not tokens:
            if self.config.auth_configured():  # the config validator refuses this first
                raise ConfigError("authentication is configured but no token was found")
            return [health_check, *reflection]
        auth = TokenAuthInterceptor(
            tokens, lambda m: self.core.count(m, "UNAUTHENTICATED"), oip.OPEN_METHODS
        )
        # Authentication before the reflection bound: a refused call holds no reflection slot.
        return [health_check, auth, *reflection]

    def _bind(self, address: str) -> int:
        tls = self.config.tls
        try:
            if tls is None:
                port = self.server.add_insecure_port(address)
            else:
                creds = grpc.ssl_server_credentials(
                    [(tls.key.read_bytes(), tls.cert.read_bytes())],
                    root_certificates=tls.client_ca.read_bytes() if tls.client_ca else None,
                    require_client_auth=tls.client_ca is not None,
                )
                port = self.server.add_secure_port(address, creds)
        except RuntimeError:  # grpcio: "Failed to bind to address ..."
            port = 0
        if port == 0:
            self.close()
            raise AddressInUse(
                f"cannot bind {address}: address in use (or not an address of this host); "
                "choose another --port or stop the server that holds it"
            )
        return port

    @property
    def target(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "[::]") else "127.0.0.1"
        return f"{host}:{self.port}"

    def start(self) -> PolicyServer:
        """Start, warm every model up, then report SERVING (per model, then overall)."""
        for service in ("", SERVICE_NAME, *map(model_health_name, self.models)):
            self.health.set(service, health_pb2.HealthCheckResponse.NOT_SERVING)
        self.server.start()
        try:
            if self.openpi is not None:
                self.openpi.start()
            for name, handle in self.models.items():
                handle.warm_up()
                self.health.set(model_health_name(name), health_pb2.HealthCheckResponse.SERVING)
        except BaseException:
            self.stop()
            raise
        self.health.set("", health_pb2.HealthCheckResponse.SERVING)
        self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
        if self.openpi is not None:
            self.openpi.ready = True
        if self.config.metrics_port is not None:
            self.metrics_port = self.metrics.serve_http(
                self.config.metrics_port, self.config.metrics_host
            )
        return self

    def drain(self, grace_s: float | None = None) -> bool:
        """NOT_SERVING, refuse new work (UNAVAILABLE), let in-flight requests and open
        sessions finish within the grace period, then cancel whatever is still open and
        stop: the drain ends within the grace period plus about a second, whatever clients
        do. Health checks are answered all along, so a load balancer sees NOT_SERVING.
        Returns whether everything finished."""
        self.core.drain()
        self.health.enter_graceful_shutdown()  # every service reports NOT_SERVING
        grace = self.config.drain_s if grace_s is None else grace_s
        finished = self.core.wait_idle(grace)
        if not finished:
            self.sessions.cancel_all()
            self.core.watchdog.cancel_all()
        if self.openpi is not None:  # replies on their way go out, then every connection closes
            self.openpi.drain(min(grace, 1.0))
        # Handlers have returned (or were cancelled), but gRPC may still be sending their
        # responses: a short grace lets those complete; then every call is cancelled.
        self.server.stop(0.5).wait(timeout=1.0)
        self.close()
        return finished

    def stop(self) -> None:
        self.server.stop(0).wait(timeout=1.0)
        self.close()

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)  # idle RPC threads end
        if self.openpi is not None:
            self.openpi.close()
        self.sessions.shutdown()
        self.oip.close()
        for handle in self.models.values():
            handle.batcher.close()
