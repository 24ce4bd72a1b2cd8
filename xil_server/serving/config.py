"""The server's configuration: one validated file (JSON) plus command-line overrides.

An invalid value is refused at start-up with the field name and the reason. Model paths come
from here only: no request can make the server load a file.
"""

from __future__ import annotations

import json
import ssl
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from xil_server.config import Strict, set_override
from xil_server.language import DEFAULT_INSTRUCTION_CACHE
from xil_server.runtime.onnx_runtime import DEFAULT_OPSET, DEFAULT_TOLERANCE


class TLSConfig(Strict):
    cert: Path = Field(description="PEM server certificate (chain)")
    key: Path = Field(description="PEM private key of the certificate")
    client_ca: Path | None = Field(None, description="PEM CA: require client certificates (mTLS)")

    @model_validator(mode="after")
    def _files_exist(self) -> TLSConfig:
        for name in ("cert", "key", "client_ca"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"tls.{name}: {path} is not a file")
        self.server_context()  # a bad file is named at start-up, not as a failed bind
        return self

    def server_context(self) -> ssl.SSLContext:
        """The same certificate, key and client-CA policy for doors outside gRPC (the
        websocket door): TLS 1.2 or later, client certificates required when ``client_ca``
        is set. Raises ValueError naming the file that does not load."""
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            context.load_cert_chain(self.cert, self.key)
        except (ssl.SSLError, OSError) as err:
            raise ValueError(
                f"tls.cert {self.cert} / tls.key {self.key}: not a PEM certificate chain and "
                f"its private key ({err})"
            ) from None
        if self.client_ca is not None:
            try:
                context.load_verify_locations(cafile=self.client_ca)
            except (ssl.SSLError, OSError) as err:
                raise ValueError(
                    f"tls.client_ca {self.client_ca}: not a PEM CA certificate ({err})"
                ) from None
            context.verify_mode = ssl.CERT_REQUIRED
        return context


class BatchingConfig(Strict):
    """Concurrent requests for the same model and step count run as one batch."""

    max_batch_size: int = Field(16, ge=1, description="1 turns batching off")
    max_wait_ms: float = Field(
        0.0, ge=0, description="how long a batch waits to fill up; 0: greedy (see batcher)"
    )
    max_queue: int = Field(
        1024, ge=1, description="queued requests per model; beyond: RESOURCE_EXHAUSTED"
    )
    mode: Literal["request", "step"] = Field(
        "step",
        description="request: a batch is requests of one step count, run start to end; "
        "step: requests join and leave a running batch between denoising steps "
        "(step-level batching, docs/operations.md)",
    )


class ReflectionConfig(Strict):
    """gRPC server reflection (grpcurl): it needs the token when authentication is on, and
    each stream holds an RPC thread while open, so streams are bounded."""

    enabled: bool = Field(True, description="serve grpc.reflection; false: not registered")
    max_streams: int = Field(4, ge=1, description="reflection streams open at once")
    idle_s: float = Field(10.0, gt=0, description="a stream silent this long is closed")
    lifetime_s: float = Field(60.0, gt=0, description="a stream is closed after this long")


class SessionLimits(Strict):
    max_sessions: int = Field(256, ge=1, description="concurrent StreamActions sessions")
    idle_timeout_s: float = Field(300.0, gt=0, description="a silent session is closed after")


# openpi's example clients name their observations like this (its LIBERO example sends
# observation/image, observation/wrist_image, observation/state and prompt); each maps to one
# observation key of ours (robosuite's names). robot0_proprio-state is robosuite's own
# concatenated proprioception, the closest to openpi's state vector.
DEFAULT_OPENPI_KEYS: dict[str, str] = {
    "observation/image": "agentview_image",
    "observation/wrist_image": "robot0_eye_in_hand_image",
    "observation/state": "robot0_proprio-state",
}
# Keys of an openpi observation message that are not observations (docs/wire.md).
OPENPI_REQUEST_KEYS = ("prompt", "denoising_steps", "deadline_ms", "seed", "reset")


class OpenpiConfig(Strict):
    """openpi's websocket protocol beside gRPC (docs/wire.md, "openpi websocket door")."""

    port: int | None = Field(
        None, ge=0, le=65535, description="serve it on this port (0: a free one); None: off"
    )
    host: str | None = Field(None, description="default: the gRPC server's host")
    key_map: dict[str, str] = Field(
        default_factory=lambda: dict(DEFAULT_OPENPI_KEYS),
        description="openpi observation name -> the model's observation key (one each); a "
        "model's own keys are always accepted too; entries naming a key the model lacks are "
        "unused for it",
    )
    max_connections: int = Field(64, ge=1, description="open websocket connections")
    max_handshakes: int = Field(
        64,
        ge=1,
        description="TCP connections still in their opening handshake; beyond, a new one is "
        "closed at once (each holds a file descriptor)",
    )
    idle_timeout_s: float = Field(
        300.0,
        gt=0,
        description="a connection with no observation for this long is closed (the first "
        "observation must come within the server's first_message_s)",
    )
    first_observation_s: float | None = Field(
        None,
        gt=0,
        description="the first observation must arrive this soon after connecting; None: the "
        "server's first_message_s",
    )
    max_lifetime_s: float | None = Field(
        None, gt=0, description="a connection is closed after this long; None: no limit"
    )
    origins: tuple[str, ...] = Field(
        (),
        description="browser origins allowed to connect (e.g. https://lab.example.org); "
        "requests without an Origin header (robots, openpi-client) are always accepted, "
        "and by default only those",
    )

    @model_validator(mode="after")
    def _check_keys(self) -> OpenpiConfig:
        reserved = sorted(set(self.key_map) & set(OPENPI_REQUEST_KEYS))
        if reserved:
            raise ValueError(f"key_map: {', '.join(reserved)} are request keys, not observations")
        targets = list(self.key_map.values())
        twice = sorted({t for t in targets if targets.count(t) > 1})
        if twice:
            raise ValueError(f"key_map: {', '.join(twice)} named by more than one openpi name")
        if any(not k or not v for k, v in self.key_map.items()):
            raise ValueError("key_map: names must not be empty")
        bad = [o for o in self.origins if not o or o == "*" or "://" not in o]
        if bad:
            raise ValueError(
                f"origins: {', '.join(map(repr, bad))}: give whole origins such as "
                "https://lab.example.org (no wildcard: a wildcard is every web page)"
            )
        return self


class ServerConfig(Strict):
    host: str = "127.0.0.1"
    port: int = Field(50051, ge=0, le=65535)
    model: Path | None = Field(None, description="one model directory (default: shipped model)")
    models: Path | None = Field(None, description="a repository: one model per subdirectory")
    model_name: str | None = Field(None, description="name of `model` (default: its config name)")
    default_model: str | None = Field(None, description="model of requests that name none")
    threads: int | None = Field(
        1,
        ge=1,
        description="runtime intra-op threads: each ONNX model's own; torch's are one "
        "process-wide pool shared by the torch models",
    )
    instruction_cache: int = Field(
        DEFAULT_INSTRUCTION_CACHE,
        ge=1,
        description="distinct instructions whose embeddings each model keeps",
    )
    device: str = Field(
        "cpu",
        pattern=r"^(cpu|cuda(:[0-9]+)?)$",
        description="cpu, cuda or cuda:N: torch models run there, ONNX models on "
        "onnxruntime's CUDA provider (docs/gpu.md)",
    )
    compile: Literal["off", "default", "reduce-overhead", "max-autotune"] = Field(
        "off",
        description="torch.compile mode of the torch denoiser; reduce-overhead: CUDA graphs "
        "on a GPU (docs/gpu.md)",
    )
    runtime: Literal["auto", "torch", "onnx"] = Field(
        "auto",
        description="auto: what each model directory holds; onnx: a torch checkpoint is "
        "served through an ONNX export made and parity-checked at load (needs export_cache)",
    )
    export_cache: Path | None = Field(
        None, description="where runtime onnx writes (and reuses) exports of torch checkpoints"
    )
    export_opset: int = Field(
        DEFAULT_OPSET, ge=7, description="ONNX opset of runtime onnx's exports"
    )
    export_tolerance: float = Field(
        DEFAULT_TOLERANCE,
        gt=0,
        description="max abs torch/onnxruntime difference runtime onnx accepts at load",
    )
    max_message_bytes: int = Field(64 << 20, ge=1024, description="both directions")
    max_tensor_elements: int = Field(1 << 24, ge=1)
    max_concurrent_rpcs: int = Field(
        512,
        ge=1,
        description="requests in progress (counted once their message arrived; health and "
        "info never); beyond: RESOURCE_EXHAUSTED",
    )
    max_workers: int = Field(
        600,
        ge=4,
        description="RPC threads (one per call in progress or open stream); a share is "
        "kept for health checks",
    )
    first_message_s: float = Field(
        10.0, gt=0, description="a call whose request message has not arrived by then is dropped"
    )
    batching: BatchingConfig = BatchingConfig()
    sessions: SessionLimits = SessionLimits()
    reflection: ReflectionConfig = ReflectionConfig()
    auth_tokens: tuple[str, ...] = Field((), description="accepted bearer tokens; empty: no auth")
    auth_token_file: Path | None = Field(None, description="one accepted token per line")
    tls: TLSConfig | None = None
    metrics_port: int | None = Field(None, ge=0, le=65535, description="Prometheus /metrics")
    metrics_host: str = "127.0.0.1"
    drain_s: float = Field(10.0, ge=0, description="grace period for in-flight work on SIGTERM")
    deadline_margin: float = Field(
        0.8,
        gt=0,
        le=1,
        description="a request with deadline_ms is planned to take at most this share of its "
        "budget (the rest absorbs the model calls' spread); docs/wire.md, latency budgets",
    )
    max_connection_age_s: float | None = Field(
        300.0,
        gt=0,
        description="a client connection is sent a GOAWAY after about this long (gRPC adds "
        "up to 10 % jitter), so clients reconnect and re-resolve a dns:/// name and new replicas "
        "get traffic; calls still open then get drain_s to finish; None: no maximum",
    )
    openpi: OpenpiConfig = Field(
        default_factory=OpenpiConfig, description="openpi's websocket protocol (off by default)"
    )

    @model_validator(mode="after")
    def _check(self) -> ServerConfig:
        if self.model is not None and self.models is not None:
            raise ValueError("give either model (one directory) or models (a repository), not both")
        if self.models is not None and not Path(self.models).is_dir():
            raise ValueError(f"models: {self.models} is not a directory")
        if self.auth_token_file is not None and not Path(self.auth_token_file).is_file():
            raise ValueError(f"auth_token_file: {self.auth_token_file} is not a file")
        if any(not t.strip() for t in self.auth_tokens):
            raise ValueError("auth_tokens: an empty token would accept an empty bearer token")
        if self.auth_token_file is not None and not self._file_tokens():
            # A configured token source that yields no token must not silently turn
            # authentication off.
            raise ValueError(
                f"auth_token_file: {self.auth_token_file} holds no token (only blank lines): "
                "refusing to start without authentication"
            )
        if self.export_cache is not None and self.runtime != "onnx":
            raise ValueError("export_cache is only used with runtime onnx")
        if self.compile != "off" and self.runtime == "onnx":
            raise ValueError("compile applies to the torch runtime, not runtime onnx")
        if self.openpi.port and self.openpi.port == self.port:
            raise ValueError(f"openpi.port {self.port} is the gRPC port: choose another")
        if self.max_concurrent_rpcs > self.max_workers:
            raise ValueError(
                f"max_concurrent_rpcs ({self.max_concurrent_rpcs}) exceeds max_workers "
                f"({self.max_workers}): streams beyond the worker count would hang"
            )
        return self

    def _file_tokens(self) -> set[str]:
        if self.auth_token_file is None:
            return set()
        lines = Path(self.auth_token_file).read_text().splitlines()
        return {line.strip() for line in lines if line.strip()}

    def tokens(self) -> frozenset[str]:
        """Accepted tokens; empty means authentication is off (no token source configured)."""
        return frozenset(set(self.auth_tokens) | self._file_tokens())

    def auth_configured(self) -> bool:
        return bool(self.auth_tokens) or self.auth_token_file is not None

    @property
    def health_reserve(self) -> int:
        """RPC threads PolicyService calls never take, so health checks always find one."""
        return min(16, self.max_workers // 4)


class ConfigError(ValueError):
    pass


def load_server_config(file: Path | None, overrides: dict[str, Any]) -> ServerConfig:
    """``file`` (JSON) then ``overrides`` (dotted keys, e.g. ``batching.max_batch_size``)."""
    raw: dict[str, Any] = {}
    if file is not None:
        try:
            raw = json.loads(Path(file).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"{file}: cannot read the server config ({err})") from None
    for key, value in overrides.items():
        if value is not None:
            set_override(raw, key, value)
    try:
        return ServerConfig.model_validate(raw)
    except ValidationError as err:
        where = f"{file}: " if file else ""
        lines = [f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in err.errors()]
        raise ConfigError(f"{where}invalid server config: " + "; ".join(lines)) from None
