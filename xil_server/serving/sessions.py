"""Per-stream robot sessions: the server-side observation history of one episode, and the
registry of open streams (a cap, an idle timeout, and cleanup that cannot be lost)."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import grpc
import numpy as np

from xil.v1 import policy_pb2 as pb
from xil_server.serving.budget import Steps, steps_of
from xil_server.serving.calls import cancel
from xil_server.serving.validation import RequestError, echo, invalid

DEADLINE_EXCEEDED = grpc.StatusCode.DEADLINE_EXCEEDED


def chunk_generator(seed: int, frame_index: int) -> np.random.Generator:
    """The noise of a seeded episode's chunk at ``frame_index``: a function of the seed and
    the index alone, so an episode that reconnects (and says where it stands) draws the same
    noise as one that never broke, whatever the server saw before."""
    return np.random.default_rng([seed, frame_index])


class Session:
    """History of the last ``history`` frames; a reset clears it. One per stream, so an
    episode reset can never touch another client's session."""

    def __init__(self, history: int, model: str) -> None:
        self.frames: deque[dict[str, np.ndarray]] = deque(maxlen=history)
        self.history = history
        self.model = model
        self.frame_index = -1
        self.instruction = ""
        self.options = pb.RequestOptions()
        self.rng = np.random.default_rng()
        # The last chunk returned (chunk_length, action_dim), robot units: what a real-time
        # chunking prefix that sends only `executed` continues. None after a reset.
        self.previous: np.ndarray | None = None

    def reset(self, instruction: str, options: pb.RequestOptions, start_frame_index: int) -> None:
        if start_frame_index < 0:
            raise invalid(f"reset start_frame_index {start_frame_index} is negative")
        self.frames.clear()
        self.frame_index = start_frame_index - 1
        self.instruction = instruction
        self.options = options
        self.rng = np.random.default_rng()  # an unseeded episode: fresh noise
        self.previous = None

    def append(self, frame: dict[str, np.ndarray]) -> None:
        self.frames.append(frame)
        self.frame_index += 1

    def window(self, frame: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """(1, T, *frame) per key, as it would be with ``frame`` appended (the history is not
        changed); before T frames exist, the first frame is repeated."""
        frames = list(self.frames) + ([frame] if frame is not None else [])
        frames = frames[-self.history :]
        frames = [frames[0]] * (self.history - len(frames)) + frames
        return {key: np.stack([f[key] for f in frames])[None] for key in frames[0]}

    def merged_options(
        self, frame_options: pb.RequestOptions, frame_index: int
    ) -> tuple[Steps, np.random.Generator]:
        """Steps and generator for the chunk at ``frame_index``: the frame's options
        override the episode's. A frame's own seed seeds that chunk alone; an episode seed
        gives each chunk :func:`chunk_generator` (seed, frame_index)."""
        if frame_options.model and frame_options.model != self.model:
            raise invalid(
                f"frame options.model {echo(frame_options.model)} differs from the session's "
                f"model {self.model!r}: a session serves one model (send a reset to change it)"
            )
        steps: Steps = None
        for opts, where in ((self.options, "reset.options"), (frame_options, "frame.options")):
            asked = steps_of(opts, where)
            if asked is not None:  # a step count or a budget: the frame's wins
                steps = asked
        if frame_options.HasField("seed"):
            return steps, np.random.default_rng(frame_options.seed)
        if self.options.HasField("seed"):
            return steps, chunk_generator(self.options.seed, frame_index)
        return steps, self.rng


class SessionRegistry:
    """Open streams: a cap on their number, an idle timeout, and cleanup.

    A session is closed by the stream handler's own ``finally`` (whatever ends the stream),
    not only by gRPC's termination callback: grpcio loses that callback for some aborted
    streams. The reaper also closes any session whose call is no longer active, and cancels
    (then closes) sessions idle longer than ``idle_timeout_s``.
    """

    def __init__(
        self, max_sessions: int, idle_timeout_s: float, on_change: Callable[[int], None]
    ) -> None:
        self.max_sessions = max_sessions
        self.idle_timeout_s = idle_timeout_s
        self.on_change = on_change
        self._lock = threading.Lock()
        self._last_seen: dict[int, float] = {}
        self._contexts: dict[int, grpc.ServicerContext] = {}
        self._next_id = 0
        self._stop = threading.Event()
        self._idle_message = (
            f"no request for {idle_timeout_s:g} s (the server's idle timeout): the session "
            "was closed"
        )
        self._reaper = threading.Thread(target=self._reap, name="session-reaper", daemon=True)
        self._reaper.start()

    def open(self, context: grpc.ServicerContext) -> int:
        with self._lock:
            if len(self._contexts) >= self.max_sessions:
                raise RequestError(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"the server's limit of {self.max_sessions} concurrent sessions is reached",
                )
            sid = self._next_id
            self._next_id += 1
            self._contexts[sid] = context
            self._last_seen[sid] = time.monotonic()
            count = len(self._contexts)
        context.add_callback(lambda: self.close(sid))  # early cleanup when gRPC does call it
        self.on_change(count)
        return sid

    def touch(self, sid: int) -> None:
        with self._lock:
            if sid in self._last_seen:
                self._last_seen[sid] = time.monotonic()

    def close(self, sid: int) -> None:
        with self._lock:
            if self._contexts.pop(sid, None) is None:
                return  # already closed (handler, callback and reaper may all try)
            self._last_seen.pop(sid, None)
            count = len(self._contexts)
        self.on_change(count)

    def __len__(self) -> int:
        with self._lock:
            return len(self._contexts)

    def cancel_all(self) -> None:
        """End every open stream (the drain's grace period is over)."""
        with self._lock:
            items = list(self._contexts.items())
        for sid, context in items:
            context.cancel()
            self.close(sid)

    def reap_once(self) -> None:
        now = time.monotonic()
        with self._lock:
            items = list(self._contexts.items())
            idle = {sid for sid, t in self._last_seen.items() if now - t > self.idle_timeout_s}
        for sid, context in items:
            if sid in idle:  # ends the stream; its handler's finally closes it too
                cancel(context, (DEADLINE_EXCEEDED, self._idle_message))
            if sid in idle or not context.is_active():
                self.close(sid)

    def _reap(self) -> None:
        period = min(1.0, self.idle_timeout_s / 4)
        while not self._stop.wait(period):
            self.reap_once()

    def shutdown(self) -> None:
        self._stop.set()
