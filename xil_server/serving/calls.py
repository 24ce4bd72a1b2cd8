"""How a PolicyService call holds the server's resources, and for how long.

grpcio's own ``maximum_concurrent_rpcs`` counts a call from its arrival, and its unary
handlers wait in a pool thread for the request message: clients that send headers but never
a message (authenticated or not) could hold every slot and every thread. So the server:

* decides authentication in an interceptor, from the metadata, before anything is held;
* registers its methods with a request stream of raw bytes (:func:`raw_handlers`), so a handler
  starts without waiting for the message and parses it itself (an undecodable message is one
  INVALID_ARGUMENT, not grpcio's traceback);
* caps the PolicyService calls holding an RPC thread below ``max_workers`` (:class:`Limit`),
  keeping a share of the threads for health checks;
* cancels a call whose message has not arrived within ``first_message_s`` (:class:`Watchdog`),
  with a status that names the bound;
* admits work (``max_concurrent_rpcs``) only once its message arrived;
* answers health probes (open to anyone) from a small waiting room where a silent probe gives
  way to a newer one (:class:`BoundedUnary`), so message-less probes cannot starve real ones;
* bounds reflection streams (:class:`BoundedStream`): a cap, an idle and a total lifetime.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import grpc

from xil_server.serving.validation import RequestError

log = logging.getLogger("xil.serve")


class Limit:
    """A count with a cap; over the cap, RESOURCE_EXHAUSTED naming ``what``."""

    def __init__(self, cap: int, what: str) -> None:
        self.cap = cap
        self.what = what
        self._count = 0
        self._lock = threading.Lock()

    @contextmanager
    def hold(self) -> Iterator[None]:
        release = self.acquire()
        try:
            yield
        finally:
            release()

    def acquire(self) -> Callable[[], None]:
        """Take one; returns its release, which only the first call performs (a stream's
        slot is released by its handler and by gRPC's termination callback, whichever
        comes first: grpcio may drop a cancelled stream's generator without closing it)."""
        with self._lock:
            if self._count >= self.cap:
                raise RequestError(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"the server's limit of {self.cap} {self.what} is reached: retry later",
                )
            self._count += 1
        released = False

        def release() -> None:
            nonlocal released
            with self._lock:
                if not released:
                    released = True
                    self._count -= 1

        return release

    def __len__(self) -> int:
        with self._lock:
            return self._count


Status = tuple[grpc.StatusCode, str]


def cancel(context: grpc.ServicerContext, status: Status | None = None) -> None:
    """End ``context``'s call now, from any thread. With ``status``, the client gets that
    code and message instead of a bare CANCELLED: grpcio's public ``cancel`` takes neither,
    so this reaches the call object it wraps (``grpc_call_cancel_with_status``), and falls
    back to the public ``cancel`` where a grpcio release lacks it."""
    call = getattr(getattr(context, "_rpc_event", None), "call", None)
    if status is not None and call is not None:
        try:
            call.cancel(status[0].value[0], status[1])
            return
        except (TypeError, AttributeError):
            pass
    context.cancel()


class Watchdog:
    """One thread that cancels calls whose time is up (a heap of deadlines, not a timer
    thread per call)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int]] = []
        self._contexts: dict[int, tuple[grpc.ServicerContext, Status | None]] = {}
        self._ids = itertools.count()
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="first-message", daemon=True)
        self._thread.start()

    @contextmanager
    def bound(
        self, context: grpc.ServicerContext, seconds: float, status: Status | None = None
    ) -> Iterator[None]:
        """Cancel ``context`` (with ``status``, see :func:`cancel`) if the block has not
        finished within ``seconds``."""
        key = next(self._ids)
        with self._cond:
            self._contexts[key] = (context, status)
            entry = (time.monotonic() + seconds, key)
            heapq.heappush(self._heap, entry)
            if self._heap[0] is entry:  # only an earlier deadline needs the thread awake
                self._cond.notify()
        try:
            yield
        finally:
            with self._cond:
                self._contexts.pop(key, None)  # its heap entry is dropped when it comes up

    def cancel_all(self) -> None:
        with self._cond:
            contexts = [context for context, _ in self._contexts.values()]
        for context in contexts:
            context.cancel()

    def __len__(self) -> int:
        with self._cond:
            return len(self._contexts)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._heap or self._heap[0][0] > time.monotonic():
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cond.wait(timeout=timeout)
                _, key = heapq.heappop(self._heap)
                entry = self._contexts.pop(key, None)
            if entry is not None:
                cancel(*entry)


class RateLimitedLog:
    """At most one line per ``period_s``, with the number of lines suppressed since: any
    client can make the server refuse calls, and must not be able to flood its log."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._next = 0.0
        self._suppressed = 0
        self._lock = threading.Lock()

    def warning(self, message: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            if now < self._next:
                self._suppressed += 1
                return
            suppressed, self._suppressed, self._next = self._suppressed, 0, now + self.period_s
        more = f" ({suppressed} similar lines suppressed)" if suppressed else ""
        log.warning(message + more, *args)


def late(bound_s: float, what: str = "the request message") -> Status:
    """The status of a call whose message did not arrive in time: it names the bound."""
    return (
        grpc.StatusCode.DEADLINE_EXCEEDED,
        f"{what} did not arrive within {bound_s:g} s; the call was dropped",
    )


def first_message(
    requests: Iterator[bytes],
    context: grpc.ServicerContext,
    watchdog: Watchdog,
    bound_s: float,
    what: str = "the request message",
) -> bytes | None:
    """The call's first request message, or None if the client ended the call without one.
    Cancelled (DEADLINE_EXCEEDED to the caller, the message naming ``bound_s``) when it
    does not arrive within ``bound_s``."""
    status = late(bound_s, what)
    with watchdog.bound(context, bound_s, status):
        try:
            return next(requests)
        except StopIteration:
            pass
        except grpc.RpcError:  # the call was cancelled while waiting
            pass
    if context.is_active():
        return None  # half-closed without a message
    raise RequestError(*status)


def parse(message_type: Any, raw: bytes | None, method: str, limit: int) -> Any:
    """``message_type.FromString(raw)``, or INVALID_ARGUMENT naming the method. A message
    over ``limit`` bytes (more than any served model takes) is refused before it is parsed:
    parsing holds the interpreter lock, and a 16 MB message of a million map entries would
    stall every other client for a quarter of a second."""
    if raw is None:
        raise RequestError(
            grpc.StatusCode.INVALID_ARGUMENT, f"{method}: the call ended without a request message"
        )
    if len(raw) > limit:
        raise RequestError(
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            f"{method}: a request of {len(raw)} bytes is larger than any served model takes "
            f"(at most {limit} bytes)",
        )
    try:
        return message_type.FromString(raw)
    except Exception:  # protobuf's DecodeError, whatever the backend
        raise RequestError(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{method}: the request is not a valid {message_type.DESCRIPTOR.full_name} message "
            f"({len(raw)} bytes)",
        ) from None


Methods = dict[str, tuple[Callable[..., Any], Callable[[Any], bytes]]]


def raw_handlers(service: str, unary: Methods, streams: Methods) -> grpc.GenericRpcHandler:
    """Raw-bytes handlers with a request stream: ``methods[name] = (behavior, serializer)``,
    where ``behavior(requests: Iterator[bytes], context)`` returns the one response
    (``unary``) or an iterator of responses (``streams``). A unary method's response goes
    out with its status in one operation; a streamed response would make the handler
    thread wait for each message's send to complete (one more thread hand-off per call)."""
    handlers = {
        name: grpc.stream_unary_rpc_method_handler(
            behavior, request_deserializer=None, response_serializer=serializer
        )
        for name, (behavior, serializer) in unary.items()
    }
    handlers.update(
        (name, grpc.stream_stream_rpc_method_handler(
            behavior, request_deserializer=None, response_serializer=serializer
        ))
        for name, (behavior, serializer) in streams.items()
    )  # fmt: skip
    return grpc.method_handlers_generic_handler(service, handlers)


class WaitingRoom:
    """At most ``cap`` calls waiting for their message; a call that finds the room full
    takes the place of the one that has waited longest, which is cancelled. For calls open to
    anyone (health probes): an honest probe sends its empty message with its headers and
    waits microseconds, so silent probes, however many, only ever push each other out; a
    fixed cap would let 16 of them refuse every real probe for as long as they wait."""

    EVICTED: Status = (
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        "a newer call took this call's place while it had not sent its request message",
    )

    def __init__(self, cap: int) -> None:
        self.cap = cap
        self._waiting: OrderedDict[int, grpc.ServicerContext] = OrderedDict()
        self._ids = itertools.count()
        self._lock = threading.Lock()

    @contextmanager
    def enter(self, context: grpc.ServicerContext) -> Iterator[None]:
        key = next(self._ids)
        with self._lock:
            oldest = None
            if len(self._waiting) >= self.cap:
                _, oldest = self._waiting.popitem(last=False)
            self._waiting[key] = context
        if oldest is not None:
            cancel(oldest, self.EVICTED)
        try:
            yield
        finally:
            with self._lock:
                self._waiting.pop(key, None)


class BoundedUnary(grpc.ServerInterceptor):
    """The same protection for unary methods the server does not register itself (health's
    ``Check``, open to anyone): converted to the stream shape, so the call gets a thread
    without waiting for its message, the message must arrive within ``bound_s``, while it
    waits the call sits in a :class:`WaitingRoom` of ``cap`` places (a silent probe gives way
    to a newer one), and it is counted (at most ``cap`` answered at once, on the threads
    PolicyService never takes) only once its message arrived. Other methods pass through
    unchanged."""

    def __init__(self, methods: tuple[str, ...], watchdog: Watchdog, bound_s: float, cap: int):
        self.methods = methods
        self.watchdog = watchdog
        self.bound_s = bound_s
        self.waiting = WaitingRoom(max(1, cap // 2))
        self.limit = Limit(max(1, cap - cap // 2), "concurrent health checks")

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None or method not in self.methods or handler.unary_unary is None:
            return handler
        unary, deserialize = handler.unary_unary, handler.request_deserializer

        def behavior(requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[Any]:
            try:
                with self.waiting.enter(context):
                    raw = first_message(requests, context, self.watchdog, self.bound_s)
                if raw is None:
                    raise RequestError(grpc.StatusCode.INVALID_ARGUMENT, "no request message")
                with self.limit.hold():
                    try:
                        request = deserialize(raw) if deserialize else raw
                    except Exception:
                        raise RequestError(
                            grpc.StatusCode.INVALID_ARGUMENT, f"{method}: undecodable request"
                        ) from None
                    return iter((unary(request, context),))
            except RequestError as err:
                context.abort(err.code, err.message)
                raise AssertionError("unreachable") from None

        return grpc.stream_stream_rpc_method_handler(
            behavior, request_deserializer=None, response_serializer=handler.response_serializer
        )


class BoundedStream(grpc.ServerInterceptor):
    """Streams the server does not register itself (reflection: grpcurl's, each one holding
    an RPC thread while open), bounded: at most ``cap`` open at once (and each one of the
    PolicyService calls' ``threads``, so the health checks' share stays free), every message
    within ``idle_s`` of the last (the first within ``idle_s`` of the call), and the whole
    stream within ``lifetime_s``. Refusals and expiries are statuses naming the bound."""

    def __init__(
        self,
        prefix: str,
        watchdog: Watchdog,
        threads: Limit,
        cap: int,
        idle_s: float,
        lifetime_s: float,
    ) -> None:
        self.prefix = prefix
        self.watchdog = watchdog
        self.threads = threads
        self.limit = Limit(cap, "open reflection streams")
        self.idle_s = idle_s
        self.lifetime_s = lifetime_s

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if (
            handler is None
            or not handler_call_details.method.startswith(self.prefix)
            or handler.stream_stream is None
        ):
            return handler
        inner, deserialize = handler.stream_stream, handler.request_deserializer
        expired: Status = (
            grpc.StatusCode.DEADLINE_EXCEEDED,
            f"a reflection stream is open at most {self.lifetime_s:g} s: open a new one",
        )

        def messages(requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[Any]:
            while True:
                raw = first_message(
                    requests, context, self.watchdog, self.idle_s, "the next reflection request"
                )
                if raw is None:
                    return
                try:
                    yield deserialize(raw) if deserialize else raw
                except Exception:
                    raise RequestError(
                        grpc.StatusCode.INVALID_ARGUMENT, "undecodable reflection request"
                    ) from None

        def behavior(requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[Any]:
            releases: list[Callable[[], None]] = []
            try:
                releases.append(self.limit.acquire())
                releases.append(self.threads.acquire())
            except RequestError as err:
                for release in releases:
                    release()
                context.abort(err.code, err.message)
            for release in releases:
                context.add_callback(release)
            try:
                with self.watchdog.bound(context, self.lifetime_s, expired):
                    yield from inner(messages(requests, context), context)
            except RequestError as err:
                context.abort(err.code, err.message)
            finally:
                for release in releases:
                    release()

        return grpc.stream_stream_rpc_method_handler(
            behavior, request_deserializer=None, response_serializer=handler.response_serializer
        )
