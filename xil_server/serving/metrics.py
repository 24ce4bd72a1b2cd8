"""Prometheus metrics of one server (its own registry, so several servers can live in one
process, e.g. in tests)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

# Latency buckets from 0.1 ms to 10 s.
_LATENCY_BUCKETS = (
    1e-4,
    2.5e-4,
    5e-4,
    1e-3,
    2.5e-3,
    5e-3,
    1e-2,
    2.5e-2,
    5e-2,
    0.1,
    0.25,
    0.5,
    1,
    2.5,
    10,
)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self._children: dict[tuple[int, tuple[str, ...]], Any] = {}
        self.latency = Histogram(
            "xil_request_phase_seconds",
            "Server-side time per request, split into queue wait, inference and codec",
            ["model", "phase"],
            buckets=_LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.calls = Histogram(
            "xil_call_phase_seconds",
            "Server-side time per answered unary call, by method: receive (from a thread "
            "taking the call until its request message is in hand) and handler (from a "
            "thread taking the call until its response is ready; serialization and sending "
            "come after)",
            ["method", "phase"],
            buckets=_LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "xil_batch_size", "Requests per model call", ["model"], buckets=_BATCH_BUCKETS,
            registry=self.registry,
        )  # fmt: skip
        self.active_sessions = Gauge(
            "xil_active_sessions", "Open StreamActions sessions", registry=self.registry
        )
        self.responses = Counter(
            "xil_responses_total", "Responses by method and gRPC status code", ["method", "code"],
            registry=self.registry,
        )  # fmt: skip

        self.nonfinite = Counter(
            "xil_nonfinite_actions_total",
            "Requests refused because the model produced non-finite actions",
            ["model"],
            registry=self.registry,
        )
        self.inline = Counter(
            "xil_inline_requests_total",
            "Requests run at once in their RPC thread (model idle, nothing queued)",
            ["model"],
            registry=self.registry,
        )
        self.deadline_misses = Counter(
            "xil_deadline_misses_total",
            "Requests with a latency budget (deadline_ms) answered after it had passed",
            ["model"],
            registry=self.registry,
        )
        self.worker_restarts = Counter(
            "xil_batcher_restarts_total", "Batching worker restarts after a failure", ["model"],
            registry=self.registry,
        )  # fmt: skip

    def child(self, metric: Any, *labels: str) -> Any:
        """``metric.labels(*labels)``, cached: ``labels`` takes a lock and validates its
        arguments on every call, a cost the per-request path need not pay."""
        key = (id(metric), labels)
        found = self._children.get(key)
        if found is None:  # a race creates the same child twice: labels() returns one
            found = self._children[key] = metric.labels(*labels)
        return found

    def serve_http(self, port: int, host: str = "127.0.0.1") -> int:
        """Expose /metrics; returns the bound port (0 picks a free one)."""
        server, _thread = start_http_server(port, host, registry=self.registry)
        return int(server.server_address[1])
