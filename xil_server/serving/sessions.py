"""Per-stream robot sessions: the server-side observation history of one episode."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import grpc
import numpy as np

from xil.v1 import policy_pb2 as pb
from xil_server.serving.validation import RequestError


class Session:
    """History of the last ``history`` frames; a reset clears it. One per stream, so an
    episode reset can never touch another client's session."""

    def __init__(self, history: int) -> None:
        self.frames: deque[dict[str, np.ndarray]] = deque(maxlen=history)
        self.history = history
        self.frame_index = -1
        self.instruction = ""
        self.options = pb.RequestOptions()
        self.rng = np.random.default_rng()

    def reset(self, instruction: str, options: pb.RequestOptions) -> None:
        self.frames.clear()
        self.frame_index = -1
        self.instruction = instruction
        self.options = options
        # A seeded episode draws its chunks' noise from one generator: reproducible episodes.
        self.rng = np.random.default_rng(options.seed if options.HasField("seed") else None)

    def append(self, frame: dict[str, np.ndarray]) -> None:
        self.frames.append(frame)
        self.frame_index += 1

    def window(self) -> dict[str, np.ndarray]:
        """(1, T, *frame) per key; before T frames exist, the first frame is repeated."""
        frames = list(self.frames)
        frames = [frames[0]] * (self.history - len(frames)) + frames
        return {key: np.stack([f[key] for f in frames])[None] for key in frames[0]}

    def merged_options(
        self, frame_options: pb.RequestOptions
    ) -> tuple[int | None, np.random.Generator]:
        """Steps and generator for one chunk: the frame's options override the episode's."""
        steps = None
        for opts in (self.options, frame_options):
            if opts.HasField("denoising_steps"):
                steps = opts.denoising_steps
        if frame_options.HasField("seed"):
            return steps, np.random.default_rng(frame_options.seed)
        return steps, self.rng


class SessionRegistry:
    """Open streams: a cap on their number, an idle timeout, and cleanup when a stream ends
    for any reason (client closed, disconnected or killed: the RPC's termination callback)."""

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
        context.add_callback(lambda: self.close(sid))
        self.on_change(count)
        return sid

    def touch(self, sid: int) -> None:
        with self._lock:
            if sid in self._last_seen:
                self._last_seen[sid] = time.monotonic()

    def close(self, sid: int) -> None:
        with self._lock:
            self._contexts.pop(sid, None)
            self._last_seen.pop(sid, None)
            count = len(self._contexts)
        self.on_change(count)

    def __len__(self) -> int:
        with self._lock:
            return len(self._contexts)

    def _reap(self) -> None:
        period = min(1.0, self.idle_timeout_s / 4)
        while not self._stop.wait(period):
            now = time.monotonic()
            with self._lock:
                idle = [sid for sid, t in self._last_seen.items() if now - t > self.idle_timeout_s]
                contexts = [self._contexts[sid] for sid in idle]
            for context in contexts:
                context.cancel()  # ends the stream; its callback then closes the session

    def shutdown(self) -> None:
        self._stop.set()
