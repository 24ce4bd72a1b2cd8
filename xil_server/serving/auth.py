"""Bearer-token authentication as a server interceptor.

Clients send ``authorization: Bearer <token>`` metadata. Health checks stay open, so load
balancers and Kubernetes probes work without a token, and so do the methods the server names
in ``open_methods`` (the Open Inference Protocol's ServerLive and ServerReady); every other
method needs one, reflection included (it describes the whole API, and each stream holds a
thread: ``grpcurl -H 'authorization: Bearer <token>'``). The decision is made from the call's metadata, before the call is handed a thread or
its message is read (gRPC runs interceptors when the call arrives).
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Collection
from typing import Any

import grpc

OPEN_PREFIXES = ("/grpc.health.v1.",)


def _token(metadata: Any) -> str | None:
    for key, value in metadata or ():
        if key == "authorization" and isinstance(value, str) and value.startswith("Bearer "):
            return value[len("Bearer ") :]
    return None


def accepted(token: str | None, tokens: frozenset[str]) -> bool:
    """Whether ``token`` is one of ``tokens``: constant-time comparison against each (every
    door checks its credentials here)."""
    return token is not None and any(
        hmac.compare_digest(token.encode(), t.encode()) for t in tokens
    )


class TokenAuthInterceptor(grpc.ServerInterceptor):
    def __init__(
        self,
        tokens: frozenset[str],
        on_refusal: Callable[[str], None],
        open_methods: Collection[str] = (),
    ) -> None:
        self.tokens = tokens
        self.on_refusal = on_refusal
        self.open_methods = frozenset(open_methods)

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        handler = continuation(handler_call_details)
        if handler is None or method.startswith(OPEN_PREFIXES) or method in self.open_methods:
            return handler
        token = _token(handler_call_details.invocation_metadata)
        if accepted(token, self.tokens):
            return handler
        self.on_refusal(method)
        message = (
            "missing bearer token: send metadata 'authorization: Bearer <token>'"
            if token is None
            else "invalid bearer token"
        )

        return refusal(grpc.StatusCode.UNAUTHENTICATED, message)


def refusal(code: grpc.StatusCode, message: str) -> grpc.RpcMethodHandler:
    """A handler that refuses at once, whatever the method's shape. Stream-shaped and
    without a deserializer: gRPC hands it the call without waiting for (or parsing) the
    request message, so a refused client that never sends its message holds nothing."""

    def refuse(requests: Any, context: grpc.ServicerContext) -> Any:
        context.abort(code, message)

    return grpc.stream_stream_rpc_method_handler(refuse)
